"""The paper's obstacle field (Sec. VI-B) as batched, exactly-known geometry.

Frame (the world frame of the forest, shared with ``drake_funnels.robots.drone``'s primitives
placed at their anchors): x [m] across the field (to the drone's right), y [m] along it (the
direction of flight), z [m] up; the ground is the plane z = 0.

An *environment* is ``num_obstacles`` vertical cylinders, each of radius ``U[radius_range]``
centred at ``U(centre_x_range x centre_y_range)``, infinitely tall (they reach through the
ceiling: nothing flies over them), drawn from one integer seed with
``numpy.random.default_rng([FIELD_STREAM, seed])``. The base paper's code (Veer et al. 2020,
``irom-lab/PAC-Vision-Planning``, ``envs/Quad_Env.py``) tilts its cylinders at random; the
paper says nothing, so they stand vertical here. Side walls ``wall_thickness`` thick are
centred at ``x = +-wall_x`` (inner faces at ``+-(wall_x - wall_thickness / 2)``, +-4.9 m), a
ceiling's lower face is at ``z = ceiling_z`` and the ground at z = 0; all three are fixed.

**A field is redrawn** (all its cylinders, from the same random stream, so deterministically
from the seed) while any cylinder lies within ``safe_distance`` of the drone's collision body
at the start, as the base code's ``generate_safe_initial_env(1.25)``: the closest-point
distance between the level start disc (radius ``body_radius`` about ``start``) and a cylinder
is ``|c_xy - start_xy| - r - body_radius`` (the cylinders are vertical and reach through the
disc's height). This redraw is part of the environment distribution: a field close to the
start is never drawn. ``ForestBatch.redraws`` counts the redraws of each seed.

The drone's collision body (the base code's URDF) is a disc of radius ``body_radius`` and
half height ``body_half_height`` about its centre, fixed to the body
(``drake_funnels.scenarios.forest.body``).

These settings are frozen: nothing downstream is tuned by changing the field.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from drake_funnels.checks import check_finite, check_int, first_index, index_text

#: First entry of every field's random stream (``default_rng([FIELD_STREAM, seed])``).
FIELD_STREAM = 24

_POSITIVE_FIELDS = ("wall_x", "wall_thickness", "ceiling_z", "body_radius", "body_half_height")


@dataclass(frozen=True)
class ForestConfig:
    """The frozen obstacle field (module docstring). Lengths in m, world frame.

    Attributes:
        num_obstacles: cylinders per field (the paper's 50).
        radius_range: (min, max) cylinder radius.
        centre_x_range, centre_y_range: cylinder centres are uniform in this rectangle.
        wall_x: the side walls' centre planes are at x = +-wall_x.
        wall_thickness: thickness of each side wall (inner faces at +-(wall_x - t/2)).
        ceiling_z: height of the ceiling's lower face.
        start: the drone's start position (x, y, z).
        body_radius, body_half_height: the drone's collision disc.
        safe_distance: a field is redrawn while a cylinder is closer than this to the start
            disc (closest-point distance).
        max_redraws: a seed whose field is still unsafe after this many redraws is refused.
    """

    num_obstacles: int = 50
    radius_range: tuple[float, float] = (0.05, 0.30)
    centre_x_range: tuple[float, float] = (-5.0, 5.0)
    centre_y_range: tuple[float, float] = (0.0, 14.0)
    wall_x: float = 5.0
    wall_thickness: float = 0.2
    ceiling_z: float = 4.0
    start: tuple[float, float, float] = (0.0, 0.0, 2.0)
    body_radius: float = 0.3
    body_half_height: float = 0.05
    safe_distance: float = 1.25
    max_redraws: int = 10_000

    def __post_init__(self):
        check_int("ForestConfig.num_obstacles", self.num_obstacles, 0)
        check_int("ForestConfig.max_redraws", self.max_redraws, 0)
        for name in _POSITIVE_FIELDS:
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"ForestConfig.{name} must be positive and finite, got {value!r}")
        for name in ("radius_range", "centre_x_range", "centre_y_range"):
            lo, hi = (float(v) for v in getattr(self, name))
            if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
                raise ValueError(f"ForestConfig.{name} must be finite (lo, hi), lo <= hi")
            object.__setattr__(self, name, (lo, hi))
        if self.radius_range[0] < 0:
            raise ValueError(
                f"ForestConfig.radius_range must be >= 0, got {self.radius_range[0]!r}"
            )
        start = tuple(float(v) for v in self.start)
        if len(start) != 3 or not all(np.isfinite(start)):
            raise ValueError(f"ForestConfig.start must be 3 finite numbers, got {self.start!r}")
        object.__setattr__(self, "start", start)
        if not (np.isfinite(self.safe_distance) and self.safe_distance >= 0):
            raise ValueError(
                f"ForestConfig.safe_distance must be finite and >= 0, got {self.safe_distance!r}"
            )
        if not (0 < start[2] < self.ceiling_z):
            raise ValueError(
                f"ForestConfig.start z = {start[2]!r} must lie between the ground and the "
                f"ceiling (0, {self.ceiling_z!r})"
            )

    @property
    def wall_inner_x(self) -> float:
        """x of the walls' inner faces (+- this) [m]."""
        return self.wall_x - 0.5 * self.wall_thickness


def start_clearance(centres: np.ndarray, radii: np.ndarray, config: ForestConfig) -> np.ndarray:
    """(..., M) closest-point distance [m] from the level start disc to each cylinder
    (negative where they overlap)."""
    d = np.hypot(centres[..., 0] - config.start[0], centres[..., 1] - config.start[1])
    return d - radii - config.body_radius


def _draw_field(seed: int, config: ForestConfig) -> tuple[np.ndarray, np.ndarray, int]:
    """(centres (M, 2), radii (M,), redraws) of the field of ``seed``."""
    rng = np.random.default_rng([FIELD_STREAM, seed])
    M = config.num_obstacles
    for redraws in range(config.max_redraws + 1):
        x = rng.uniform(*config.centre_x_range, M)
        y = rng.uniform(*config.centre_y_range, M)
        r = rng.uniform(*config.radius_range, M)
        centres = np.stack([x, y], -1)
        if np.all(start_clearance(centres, r, config) >= config.safe_distance):
            return centres, r, redraws
    raise ValueError(
        f"seed {seed}: no field with every cylinder {config.safe_distance} m from the start in "
        f"{config.max_redraws + 1} draws; loosen ForestConfig.safe_distance"
    )


def _check_seeds(seeds) -> np.ndarray:
    arr = np.asarray(seeds)
    if arr.ndim != 1:
        raise ValueError(f"seeds must be a 1-d sequence of integers, got shape {arr.shape}")
    if arr.size and (not np.issubdtype(arr.dtype, np.integer) or arr.min() < 0):
        bad = [s for s in arr.tolist() if not (isinstance(s, int) and s >= 0)]
        raise ValueError(f"seeds must be non-negative integers, got {bad[:3]}")
    return arr.astype(np.int64)


@dataclass(frozen=True, eq=False)
class ForestBatch:
    """N obstacle fields (module docstring).

    Attributes:
        seeds: (N,) the seed of each field (-1 for a hand-built one).
        centres: (N, M, 2) cylinder centres (x, y) [m].
        radii: (N, M) cylinder radii [m].
        config: the walls, ceiling, start and collision body the fields were drawn with.
        redraws: (N,) redraws of each seed's field (0 for a hand-built one).
    """

    seeds: np.ndarray
    centres: np.ndarray
    radii: np.ndarray
    config: ForestConfig
    redraws: np.ndarray

    def __post_init__(self):
        centres = np.asarray(self.centres, dtype=float)
        radii = np.asarray(self.radii, dtype=float)
        seeds = np.asarray(self.seeds, dtype=np.int64)
        if centres.ndim != 3 or centres.shape[-1] != 2:
            raise ValueError(f"ForestBatch.centres must be (N, M, 2), got {centres.shape}")
        if radii.shape != centres.shape[:2]:
            raise ValueError(
                f"ForestBatch.radii must be (N, M) = {centres.shape[:2]}, got {radii.shape}"
            )
        if seeds.shape != (centres.shape[0],):
            raise ValueError(f"ForestBatch.seeds must be ({centres.shape[0]},), got {seeds.shape}")
        check_finite(centres, "centres", "ForestBatch.centres")
        check_finite(radii, "radii", "ForestBatch.radii")
        if np.any(radii < 0):
            index = first_index(radii < 0)
            raise ValueError(
                "cylinder radii must be >= 0, got "
                f"{index_text('radii', index)} = {float(radii[index])!r} m"
            )
        for name, value in (("centres", centres), ("radii", radii), ("seeds", seeds)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "redraws", np.asarray(self.redraws, dtype=np.int64))

    @classmethod
    def from_seeds(cls, seeds: Sequence[int], config: ForestConfig | None = None) -> ForestBatch:
        """One field per seed (a deterministic function of the seed and ``config``)."""
        config = ForestConfig() if config is None else config
        seeds = _check_seeds(seeds)
        M = config.num_obstacles
        centres = np.empty((seeds.size, M, 2))
        radii = np.empty((seeds.size, M))
        redraws = np.empty(seeds.size, dtype=np.int64)
        for i, seed in enumerate(seeds.tolist()):
            centres[i], radii[i], redraws[i] = _draw_field(seed, config)
        return cls(seeds, centres, radii, config, redraws)

    @classmethod
    def from_obstacles(cls, centres, radii, config: ForestConfig | None = None) -> ForestBatch:
        """Hand-built fields: ``centres`` (N, M, 2) or (M, 2), ``radii`` (N, M) or (M,)
        [m]; seeds -1. The start is not checked for clearance."""
        config = ForestConfig() if config is None else config
        centres = np.asarray(centres, dtype=float)
        radii = np.asarray(radii, dtype=float)
        if centres.ndim == 2:
            centres, radii = centres[None], radii[None]
        n = centres.shape[0] if centres.ndim == 3 else 0
        return cls(np.full(n, -1), centres, radii, config, np.zeros(n, dtype=np.int64))

    def __len__(self) -> int:
        return self.centres.shape[0]

    @property
    def num_obstacles(self) -> int:
        return self.centres.shape[1]

    def subset(self, index) -> ForestBatch:
        """The fields ``index`` (an index array or slice) of this batch."""
        return ForestBatch(
            self.seeds[index],
            self.centres[index],
            self.radii[index],
            self.config,
            self.redraws[index],
        )
