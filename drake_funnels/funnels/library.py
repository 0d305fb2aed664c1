"""A library of funnels, one per primitive, that is sequentially composable.

``FunnelLibrary.compute`` finds a common inlet by a fixed-point iteration: compute every funnel
from the current inlet, take the smallest parallelotope (in a shape aligned with the outlets)
that holds every outlet, grown by a margin, as the next inlet, and stop when every outlet lies
inside the inlet it was computed from. Then ``outlet(F_j)`` is a subset of ``inlet(F_k)``
for every ordered pair (the paper's condition), which ``check_composable`` proves again from
the stored sets.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import multiprocessing
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from drake_funnels.checks import read_json_object
from drake_funnels.funnels.funnel import Funnel
from drake_funnels.funnels.problem import DisturbanceBox, FunnelProblem
from drake_funnels.funnels.sets import Box, Parallelotope, Zonotope, set_from_dict
from drake_funnels.primitives.base import MotionPrimitive, PrimitiveLibrary


class NotComposableError(RuntimeError):
    """No common inlet was found within the iteration budget."""


@dataclass
class FunnelLibrary:
    """Funnels indexed by primitive name, with the common inlet they were computed from.

    Outlets are expressed in the *next* primitive's frame when checked: a primitive ends at its
    nominal end, where the next one starts, so the outlet is translated by
    ``-end_displacement``.
    """

    funnels: dict[str, Funnel]
    end_displacements: dict[str, np.ndarray]
    inlet: Parallelotope
    metadata: dict = field(default_factory=dict)
    #: The disturbance box every funnel holds for (default: the funnels' common bound).
    disturbance: DisturbanceBox | None = None

    def __post_init__(self):
        bounds = {name: f.disturbance_bound for name, f in self.funnels.items()}
        if self.disturbance is None and bounds:
            self.disturbance = DisturbanceBox(next(iter(bounds.values())))
        for name, bound in bounds.items():
            if not np.array_equal(bound, self.disturbance.half_widths):
                raise ValueError(
                    f"funnel {name!r} holds for the disturbance bound {bound.tolist()}, the "
                    f"library's box is {self.disturbance.half_widths.tolist()}"
                )

    # -- access -------------------------------------------------------------------------
    @property
    def names(self) -> list[str]:
        return list(self.funnels)

    def __getitem__(self, name: str) -> Funnel:
        try:
            return self.funnels[name]
        except KeyError:
            raise KeyError(f"no funnel named {name!r}; the library has {self.names}") from None

    def __iter__(self) -> Iterator[Funnel]:
        return iter(self.funnels.values())

    def __len__(self) -> int:
        return len(self.funnels)

    @property
    def method(self) -> str:
        return next(iter(self.funnels.values())).method

    def inlet_box(self) -> Box:
        """Axis-aligned box containing the common inlet (state coordinates, t = 0)."""
        lo, hi = self.inlet.bounding_box()
        return Box(lo, hi)

    def outlet_in_next_frame(self, name: str):
        """The outlet of ``name`` in the frame of the primitive that follows it."""
        return self[name].outlet.translate(-self.end_displacements[name])

    def composable(self, j: str, k: str) -> bool:
        """Whether ``outlet(F_j)`` (in the next frame) is inside ``inlet(F_k)``."""
        return bool(self.outlet_in_next_frame(j).is_subset_of(self[k].inlet))

    def composability_matrix(self) -> np.ndarray:
        return np.array([[self.composable(j, k) for k in self.names] for j in self.names])

    def check_composable(self) -> None:
        """Raises ``NotComposableError`` naming the first ordered pair that does not compose."""
        for j in self.names:
            for k in self.names:
                if not self.composable(j, k):
                    raise NotComposableError(f"outlet of {j!r} is not inside the inlet of {k!r}")

    def hash(self) -> str:
        """sha256 over the disturbance box and every funnel's arrays and sets (identifies the
        library in a certificate)."""
        digest = hashlib.sha256()
        if self.disturbance is not None:
            digest.update(json.dumps(self.disturbance.to_dict()).encode())
        for name in self.names:
            f = self[name]
            digest.update(name.encode())
            for a in (f.times, f.interval_lo, f.interval_hi):
                digest.update(np.ascontiguousarray(a).tobytes())
            digest.update(json.dumps([f.inlet.to_dict(), f.outlet.to_dict()]).encode())
        return digest.hexdigest()

    # -- persistence --------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Writes one .npz/.json pair per funnel and ``library.json`` into directory ``path``."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        for name, funnel in self.funnels.items():
            funnel.save(path / name)
        index = {
            "names": self.names,
            "end_displacements": {k: v.tolist() for k, v in self.end_displacements.items()},
            "inlet": self.inlet.to_dict(),
            "metadata": self.metadata,
            "disturbance": None if self.disturbance is None else self.disturbance.to_dict(),
            "hash": self.hash(),
        }
        (path / "library.json").write_text(json.dumps(index, indent=2))
        return path

    @classmethod
    def load(cls, path: str | Path) -> FunnelLibrary:
        """Reads what ``save`` wrote; an error names the folder that is not a library."""
        path = Path(path)
        index_path = path / "library.json"
        if not index_path.is_file():
            raise FileNotFoundError(
                f"no funnel library at {str(path)!r} ({index_path.name} missing)"
            )
        index = read_json_object(index_path, _INDEX_KEYS, "a funnel library")
        funnels = {name: Funnel.load(path / name) for name in index["names"]}
        library = cls(
            funnels=funnels,
            end_displacements={k: np.array(v) for k, v in index["end_displacements"].items()},
            inlet=set_from_dict(index["inlet"]),
            metadata=index["metadata"],
            disturbance=None
            if index["disturbance"] is None
            else DisturbanceBox.from_dict(index["disturbance"]),
        )
        if library.hash() != index["hash"]:
            raise ValueError(f"funnel library at {path} does not match its recorded hash")
        return library

    # -- computation --------------------------------------------------------------------
    @classmethod
    def compute(
        cls,
        primitives: PrimitiveLibrary,
        compute_funnel: Callable[[MotionPrimitive, object], Funnel],
        initial_inlet,
        margin: float = 0.03,
        max_iterations: int = 12,
        progress: bool = True,
        outlet_set: Callable[[Funnel, MotionPrimitive], object] | None = None,
        enclose: Callable[[list, object, float], object] | None = None,
        compute_all: Callable[[list[MotionPrimitive], object], list[Funnel]] | None = None,
        workers: int = 1,
    ) -> FunnelLibrary:
        """Fixed-point search for a common inlet, for any set type.

        Args:
            compute_funnel: (primitive, inlet) -> Funnel.
            initial_inlet: first guess of the inlet (state coordinates at t = 0).
            margin: relative growth of the next inlet around the outlets.
            outlet_set: (funnel, primitive) -> the outlet in the next primitive's frame, as
                the set tested against the inlet. Default: the interval method's full outlet
                zonotope (``arrays["outlet_center"]``, ``arrays["outlet_generators"]``).
            enclose: (outlets, current inlet, margin) -> the next inlet. Default: the
                parallelotope aligned with the outlets' summed shape (a Box initial inlet is
                then read as a Parallelotope).
            compute_all: (primitives, inlet) -> their funnels, in order: one iteration's
                funnels at once. Default: ``compute_funnel`` on each primitive in turn, or,
                with ``workers > 1``, on that many forked processes (POSIX), which inherit
                ``compute_funnel`` and whatever it holds (e.g. a symbolic tape built once).
        """
        if not (0 <= margin < 1):
            raise ValueError(f"margin must lie in [0, 1), got {margin!r}")
        check_workers(workers)
        if workers > 1 and compute_all is None:
            with _forked_pool(compute_funnel, primitives, workers) as forked:
                return cls.compute(
                    primitives,
                    compute_funnel,
                    initial_inlet,
                    margin=margin,
                    max_iterations=max_iterations,
                    progress=progress,
                    outlet_set=outlet_set,
                    enclose=enclose,
                    compute_all=forked,
                )
        if outlet_set is None:
            outlet_set = _outlet_zonotope
        if enclose is None:
            enclose = _enclose_in_parallelotope
            if isinstance(initial_inlet, Box):
                initial_inlet = Parallelotope.from_box(initial_inlet)
        inlet = initial_inlet
        started = time.perf_counter()
        history = []
        bar = tqdm(
            range(max_iterations),
            desc="funnel library inlet",
            unit="iteration",
            disable=not progress,
        )
        for iteration in bar:
            if compute_all is None:
                funnels = {p.name: compute_funnel(p, inlet) for p in primitives}
            else:
                computed = list(compute_all(list(primitives), inlet))
                if len(computed) != len(primitives):
                    raise ValueError(
                        f"compute_all returned {len(computed)} funnels for "
                        f"{len(primitives)} primitives"
                    )
                funnels = {p.name: f for p, f in zip(primitives, computed, strict=True)}
            outlets = [outlet_set(funnels[p.name], p) for p in primitives]
            fits = all(o.is_subset_of(inlet) for o in outlets)
            history.append({"iteration": iteration, "inlet": inlet.to_dict(), "fits": fits})
            if fits:
                library = cls(
                    funnels=funnels,
                    end_displacements={p.name: np.asarray(p.end_displacement) for p in primitives},
                    inlet=inlet,
                    metadata={
                        "iterations": iteration + 1,
                        "compute_time_s": time.perf_counter() - started,
                        "margin": margin,
                        "history": history,
                    },
                )
                library.check_composable()
                return library
            inlet = enclose(outlets, inlet, margin)
            lo, hi = inlet.bounding_box()
            bar.set_postfix(half_widths=np.round(0.5 * (hi - lo), 3).tolist())
        raise NotComposableError(
            f"no common inlet within {max_iterations} iterations; last inlet {inlet.to_dict()}"
        )


def compute_funnel_library(
    problem: FunnelProblem,
    primitives: PrimitiveLibrary,
    compute_funnel: Callable[[FunnelProblem], Funnel],
    **options,
) -> FunnelLibrary:
    """The composable library of ``primitives`` on ``problem``'s closed loop and disturbance
    box, from ``problem.inlet`` as the first inlet guess: ``FunnelLibrary.compute`` with
    ``compute_funnel(problem.with_primitive(p).with_inlet(inlet))`` (e.g.
    ``compute_interval_funnel`` with a config bound by ``functools.partial``). ``options``:
    the keyword arguments of ``FunnelLibrary.compute``."""
    if not isinstance(problem, FunnelProblem):
        raise TypeError(f"problem must be a FunnelProblem, got {type(problem).__name__}")

    def compute(primitive: MotionPrimitive, inlet) -> Funnel:
        return compute_funnel(dataclasses.replace(problem, primitive=primitive, inlet=inlet))

    library = FunnelLibrary.compute(primitives, compute, problem.inlet, **options)
    library.disturbance = problem.disturbance
    library.__post_init__()
    return library


#: Keys of ``library.json``.
_INDEX_KEYS = ("names", "end_displacements", "inlet", "metadata", "disturbance", "hash")


def _outlet_zonotope(funnel: Funnel, primitive: MotionPrimitive) -> Zonotope:
    return Zonotope(
        funnel.arrays["outlet_center"] - primitive.end_displacement,
        funnel.arrays["outlet_generators"],
    )


def check_workers(workers) -> int:
    """``workers`` if it is a positive integer, else a ValueError naming it."""
    if isinstance(workers, bool) or not (isinstance(workers, int | np.integer) and workers >= 1):
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    return int(workers)


#: (funnel function, primitives) of the forked workers of :func:`_forked_pool`.
_WORKER_STATE = None


def _worker_funnel(job):
    name, inlet = job
    compute_funnel, primitives = _WORKER_STATE
    return compute_funnel(primitives[name], inlet)


@contextlib.contextmanager
def _forked_pool(compute_funnel, primitives: PrimitiveLibrary, workers: int):
    """A ``compute_all`` running ``compute_funnel`` on ``workers`` forked processes (forked
    here, so each inherits the function and its state instead of pickling it)."""
    global _WORKER_STATE
    _WORKER_STATE = (compute_funnel, primitives)
    try:
        with multiprocessing.get_context("fork").Pool(min(workers, len(primitives))) as pool:

            def compute_all(prims, inlet):
                jobs = [(p.name, inlet) for p in prims]
                return pool.map(_worker_funnel, jobs, chunksize=1)

            yield compute_all
    finally:
        _WORKER_STATE = None


def _enclose_in_parallelotope(zonotopes, inlet, margin: float) -> Parallelotope:
    return _enclosing_parallelotope(list(zonotopes), margin)


def enclose_in_inlet_shape(zonotopes, inlet: Parallelotope, margin: float) -> Parallelotope:
    """An ``enclose`` for :meth:`FunnelLibrary.compute` that keeps the inlet's matrix ``M``:
    the smallest ``{lo <= M x <= hi}`` holding every zonotope (their support bounds in M's
    rows), grown by ``margin`` about its centre. For an inlet designed in the controller's
    error coordinates (the drone's ``inlet_shape``), where the eigen-shape of the default
    would mix position with attitude and widen the funnels' position boxes."""
    if not isinstance(inlet, Parallelotope):
        raise TypeError(f"enclose_in_inlet_shape needs a Parallelotope inlet, got {inlet!r}")
    _check_margin(margin)
    zonotopes = list(zonotopes)
    if not zonotopes:
        raise ValueError("enclose_in_inlet_shape needs at least one zonotope, got none")
    dims = [z.dim for z in zonotopes]
    if any(d != inlet.dim for d in dims):
        raise ValueError(
            f"enclose_in_inlet_shape: the inlet has {inlet.dim} dimensions, the zonotopes {dims}"
        )
    bounds = [z.support_bounds(inlet.M) for z in zonotopes]
    lo = np.min([b[0] for b in bounds], axis=0)
    hi = np.max([b[1] for b in bounds], axis=0)
    mid, rad = 0.5 * (lo + hi), 0.5 * (hi - lo)
    return Parallelotope(inlet.M, mid - (1 + margin) * rad, mid + (1 + margin) * rad)


def _check_margin(margin) -> None:
    """A ValueError unless ``margin`` is a finite number >= 0 (TypeError for a non-number)."""
    if isinstance(margin, bool) or not isinstance(margin, int | float | np.integer | np.floating):
        raise TypeError(f"margin must be a real number, got {margin!r}")
    if not (np.isfinite(margin) and margin >= 0):
        raise ValueError(
            f"margin must be finite and >= 0 (a negative one shrinks the set below the "
            f"zonotopes), got {margin!r}"
        )


def _enclosing_parallelotope(zonotopes: list[Zonotope], margin: float) -> Parallelotope:
    """A parallelotope {lo <= M x <= hi} holding every zonotope, M from their summed shape."""
    shape = sum(z.generators @ z.generators.T for z in zonotopes)
    lam, V = np.linalg.eigh(shape)
    M = (V / np.sqrt(np.maximum(lam, 1e-12 * lam.max()))[None, :]).T
    M = M / np.abs(M).max(axis=1, keepdims=True)  # rows of unit infinity norm
    bounds = [z.support_bounds(M) for z in zonotopes]
    lo = np.min([b[0] for b in bounds], axis=0)
    hi = np.max([b[1] for b in bounds], axis=0)
    mid, rad = 0.5 * (lo + hi), 0.5 * (hi - lo)
    return Parallelotope(M, mid - (1 + margin) * rad, mid + (1 + margin) * rad)
