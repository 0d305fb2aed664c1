"""The ``Funnel`` type shared by every funnel method.

A funnel over a time grid ``t_0 = 0 < t_1 < ... < t_K = T`` stores, for every interval
``[t_k, t_{k+1}]``, an axis-aligned box containing every state the closed loop can reach at
*any* time in that interval (not only at grid points), for every initial state in the inlet
and every admissible disturbance. Boxes are in primitive-local state coordinates (origin at
the primitive's nominal start, x along the road). ``inlet`` and ``outlet`` are sets (boxes or
ellipsoids); ``F_j`` composes into ``F_k`` when ``outlet(F_j)`` is a subset of
``inlet(F_k)``.

What a funnel guarantees depends on its method: ``method`` and ``soundness`` say it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drake_funnels.checks import check_finite, first_index, index_text, read_json_object
from drake_funnels.funnels.sets import (
    Box,
    Ellipsoid,
    Parallelotope,
    Zonotope,
    set_from_dict,
)

_SETS = (Box, Ellipsoid, Zonotope, Parallelotope)


@dataclass
class Funnel:
    """A funnel around one primitive.

    Attributes:
        primitive: name of the primitive.
        times: grid (K+1,) [s].
        interval_lo, interval_hi: (K, n) box over each interval [t_k, t_{k+1}].
        nominal: (K+1, n) nominal state at the grid times (for plots and widths).
        inlet: set of initial states the funnel was computed from.
        outlet: set containing every state reachable at the final time.
        method: "interval", "sos", ...
        soundness: plain statement of what is rigorous and what is not.
        disturbance_bound: half widths of the admissible disturbance box.
        metadata: anything else (timings, settings); JSON-serialisable.
        arrays: extra method-specific arrays (e.g. ellipsoid shapes), saved with the funnel.
    """

    primitive: str
    times: np.ndarray
    interval_lo: np.ndarray
    interval_hi: np.ndarray
    nominal: np.ndarray
    inlet: Box | Ellipsoid | Parallelotope | Zonotope
    outlet: Box | Ellipsoid | Parallelotope | Zonotope
    method: str
    soundness: str
    disturbance_bound: np.ndarray
    metadata: dict = field(default_factory=dict)
    arrays: dict = field(default_factory=dict)

    def __post_init__(self):
        self.times = np.asarray(self.times, dtype=float)
        self.interval_lo = np.asarray(self.interval_lo, dtype=float)
        self.interval_hi = np.asarray(self.interval_hi, dtype=float)
        self.nominal = np.asarray(self.nominal, dtype=float)
        self.disturbance_bound = np.asarray(self.disturbance_bound, dtype=float)
        t, lo, hi = self.times, self.interval_lo, self.interval_hi
        if t.ndim != 1 or len(t) < 2:
            raise ValueError(
                f"funnel times must be an increasing grid with at least 2 points, got shape "
                f"{t.shape}"
            )
        check_finite(t, "times", "Funnel.times")
        step = np.diff(t)
        if np.any(step <= 0):
            (k,) = first_index(step <= 0)
            raise ValueError(
                f"funnel times must be strictly increasing, got times[{k + 1}] = "
                f"{float(t[k + 1])!r} after times[{k}] = {float(t[k])!r}"
            )
        k = len(t) - 1
        if lo.shape != hi.shape or lo.ndim != 2 or lo.shape[0] != k or lo.shape[1] < 1:
            raise ValueError(
                f"interval boxes must have shape ({k}, n) for {k + 1} times, got "
                f"{lo.shape} and {hi.shape}"
            )
        for name, value in (("interval_lo", lo), ("interval_hi", hi)):
            if np.any(np.isnan(value)):
                i = first_index(np.isnan(value))
                raise ValueError(f"Funnel.{name} has a NaN: {index_text(name, i)} = nan")
        if np.any(lo > hi):
            i = first_index(lo > hi)
            raise ValueError(
                f"funnel interval boxes are inverted: {index_text('interval_lo', i)} = "
                f"{float(lo[i])!r} > {index_text('interval_hi', i)} = {float(hi[i])!r}"
            )
        n = lo.shape[1]
        if self.nominal.shape != (k + 1, n):
            raise ValueError(
                f"Funnel.nominal must have shape ({k + 1}, {n}) (times x states), got "
                f"{self.nominal.shape}"
            )
        check_finite(self.nominal, "nominal", "Funnel.nominal")
        for name in ("inlet", "outlet"):
            value = getattr(self, name)
            if not isinstance(value, _SETS):
                raise TypeError(
                    f"Funnel.{name} must be a Box, Ellipsoid, Zonotope or Parallelotope, got "
                    f"{type(value).__name__}"
                )
            if value.dim != n:
                raise ValueError(
                    f"Funnel.{name} has {value.dim} dimensions, the funnel's states {n}"
                )
        w = self.disturbance_bound
        if w.ndim != 1:
            raise ValueError(f"Funnel.disturbance_bound must be a vector, got shape {w.shape}")
        check_finite(w, "disturbance_bound", "Funnel.disturbance_bound")
        if np.any(w < 0):
            i = first_index(w < 0)
            raise ValueError(
                f"Funnel.disturbance_bound must be non-negative, got "
                f"{index_text('disturbance_bound', i)} = {float(w[i])!r}"
            )

    @property
    def num_states(self) -> int:
        return self.interval_lo.shape[1]

    @property
    def duration(self) -> float:
        return float(self.times[-1])

    def interval_index(self, t) -> np.ndarray:
        """Index k of the interval [t_k, t_{k+1}] holding t (the last one for t = T)."""
        t = np.asarray(t, dtype=float)
        if np.any(np.isnan(t)):
            raise ValueError(f"time must not be NaN, got t = {t}")
        if np.any(t < self.times[0]) or np.any(t > self.times[-1]):
            raise ValueError(
                f"time outside the funnel's horizon [{self.times[0]}, {self.times[-1]}]: {t}"
            )
        k = np.searchsorted(self.times, t, side="right") - 1
        return np.clip(k, 0, len(self.times) - 2)

    def bounding_box(self, t) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of the funnel at time(s) t, state coordinates. At a grid time t_k
        (0 < k < K) both adjacent interval boxes are valid; their intersection is returned."""
        t = np.asarray(t, dtype=float)
        k = self.interval_index(t)
        lo, hi = self.interval_lo[k], self.interval_hi[k]
        on_grid = np.isin(t, self.times[1:-1])
        if np.any(on_grid):
            prev = np.maximum(k - 1, 0)
            lo = np.where(on_grid[..., None], np.maximum(lo, self.interval_lo[prev]), lo)
            hi = np.where(on_grid[..., None], np.minimum(hi, self.interval_hi[prev]), hi)
        return lo, hi

    def contains(self, t, x) -> np.ndarray:
        """Whether states x (..., n) at times t (broadcast to x's leading shape) lie inside."""
        x = np.asarray(x, dtype=float)
        if x.shape[-1] != self.num_states:
            raise ValueError(f"states must have {self.num_states} components, got {x.shape}")
        lo, hi = self.bounding_box(np.broadcast_to(t, x.shape[:-1]))
        return np.all((x >= lo) & (x <= hi), axis=-1)

    def half_widths(self) -> np.ndarray:
        """(K, n) half widths of the interval boxes."""
        return 0.5 * (self.interval_hi - self.interval_lo)

    def deviation_bounds(self) -> np.ndarray:
        """(K, n) largest |x - nominal| the interval boxes allow, taking the nominal at both
        ends of each interval (what the lane-fit check and tightness use)."""
        a = np.maximum(
            np.abs(self.interval_hi - self.nominal[:-1]),
            np.abs(self.interval_lo - self.nominal[:-1]),
        )
        b = np.maximum(
            np.abs(self.interval_hi - self.nominal[1:]), np.abs(self.interval_lo - self.nominal[1:])
        )
        return np.minimum(a, b)

    # -- persistence ---------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Writes ``path.npz`` (arrays) and ``path.json`` (everything else). A dot in the name
        is kept (``"x+0.6"`` writes ``x+0.6.npz``); only a ``.npz``/``.json`` suffix is
        dropped."""
        path = _stem(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(
            _with(path, ".npz"),
            times=self.times,
            interval_lo=self.interval_lo,
            interval_hi=self.interval_hi,
            nominal=self.nominal,
            disturbance_bound=self.disturbance_bound,
            **{f"extra_{k}": v for k, v in self.arrays.items()},
        )
        sidecar = {
            "primitive": self.primitive,
            "method": self.method,
            "soundness": self.soundness,
            "inlet": self.inlet.to_dict(),
            "outlet": self.outlet.to_dict(),
            "metadata": self.metadata,
        }
        _with(path, ".json").write_text(json.dumps(sidecar, indent=2, default=_jsonable))
        return path

    @classmethod
    def load(cls, path: str | Path) -> Funnel:
        """Reads what ``save`` wrote; a ValueError names the file that is not a funnel."""
        path = _stem(path)
        sidecar_path, arrays_path = _with(path, ".json"), _with(path, ".npz")
        for p in (sidecar_path, arrays_path):
            if not p.is_file():
                raise FileNotFoundError(f"no saved funnel at {str(path)!r}: {str(p)!r} is missing")
        sidecar = read_json_object(sidecar_path, _SIDECAR_KEYS, "a saved funnel")
        try:
            data = np.load(arrays_path)
        except (OSError, ValueError, EOFError) as err:
            raise ValueError(f"{str(arrays_path)!r} is not a saved funnel: {err}") from err
        if not isinstance(data, np.lib.npyio.NpzFile):
            raise ValueError(f"{str(arrays_path)!r} is not a saved funnel: not an .npz archive")
        with data:
            missing = [k for k in _ARRAY_KEYS if k not in data.files]
            if missing:
                raise ValueError(f"{str(arrays_path)!r} is not a saved funnel: it lacks {missing}")
            arrays = {k[len("extra_") :]: data[k] for k in data.files if k.startswith("extra_")}
            return cls(
                primitive=sidecar["primitive"],
                times=data["times"],
                interval_lo=data["interval_lo"],
                interval_hi=data["interval_hi"],
                nominal=data["nominal"],
                inlet=set_from_dict(sidecar["inlet"]),
                outlet=set_from_dict(sidecar["outlet"]),
                method=sidecar["method"],
                soundness=sidecar["soundness"],
                disturbance_bound=data["disturbance_bound"],
                metadata=sidecar["metadata"],
                arrays=arrays,
            )


_SIDECAR_KEYS = ("primitive", "method", "soundness", "inlet", "outlet", "metadata")
_ARRAY_KEYS = ("times", "interval_lo", "interval_hi", "nominal", "disturbance_bound")


def _stem(path: str | Path) -> Path:
    path = Path(path)
    return path.with_suffix("") if path.suffix in (".npz", ".json") else path


def _with(path: Path, suffix: str) -> Path:
    return path.with_name(path.name + suffix)


def _jsonable(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")
