"""The paper's highway scenario (Sec. VI-A) as batched, exactly-known traffic.

Frame (the road frame, shared with ``drake_funnels.robots.car``): x [m] along the road in the
direction of travel, y [m] across it, to the *left*. Lane ``i`` (0..num_lanes-1) has its centre
line at ``y = i * lane_width``; the road's edges are at ``y = -lane_width / 2`` and
``y = (num_lanes - 1/2) * lane_width`` ([-2, 18] m for 5 lanes of 4 m). This is highway-env's
``RoadNetwork.straight_road_network`` geometry with the same coordinates (highway-env draws +y
downwards; ``gym_env`` flips its images so that left is up). The ego vehicle starts at time
t = 0 at ``x = 0`` on the centre of its start lane, heading along +x.

An *environment* is everything but the disturbance: the ego's start lane and the other
vehicles' lanes, initial positions and speed schedules, all drawn from one integer seed with
``numpy.random.default_rng(seed)``. Other vehicles keep their lane, heading 0, and follow
their speed schedule regardless of the ego and of each other (same-lane vehicles may pass
through each other). Their x-positions are piecewise linear in time and known exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from drake_funnels.checks import check_int, check_real

#: ``HighwayScenarioConfig`` fields that must be finite and > 0, and finite and >= 0.
_POSITIVE_FIELDS = (
    "lane_width",
    "primitive_duration",
    "ego_speed",
    "speed_switch_period",
    "vehicle_length",
    "vehicle_width",
    "sensor_range",
    "max_step_turn",
)
_NON_NEGATIVE_FIELDS = ("first_vehicle_x", "vehicle_spacing", "spacing_jitter")


@dataclass(frozen=True)
class HighwayScenarioConfig:
    """The frozen scenario. Lengths in m, times in s, speeds in m/s, road frame (module doc).

    Attributes:
        num_lanes: lanes of the straight road (the paper's five).
        lane_width: lane width; highway-env's ``StraightLane.DEFAULT_WIDTH``.
        num_primitives: K, primitives executed per episode (the paper's 10).
        primitive_duration: duration of one primitive (the car library's 2 s).
        ego_speed: the ego's constant forward velocity component (the paper's 10 m/s).
        num_vehicles: V, other vehicles per environment.
        first_vehicle_x: nominal x of the nearest other vehicle at t = 0.
        vehicle_spacing: nominal x-gap between consecutive other vehicles at t = 0.
        spacing_jitter: vehicle ``j`` starts at ``first_vehicle_x + j * vehicle_spacing + u``,
            ``u ~ U[-spacing_jitter, spacing_jitter]``; its lane is uniform over all lanes.
        speed_range: others' speeds are drawn from ``U[speed_range]`` (the paper's [0, 9]).
        speed_switch_period: every vehicle redraws its speed at t = 0, T, 2T, ... (a vehicle's
            speed is constant on ``[s T, (s+1) T)``), independently of the others.
        vehicle_length, vehicle_width: footprint of every vehicle, ego included (highway-env's
            ``Vehicle.LENGTH`` x ``Vehicle.WIDTH``), centred on the vehicle's position.
        sensor_range: the ego observes vehicles whose centre is within this distance.
        num_observed: how many vehicles the observation holds (the paper's five).
        ego_in_observation: highway-env's ``Kinematics`` layout (``vehicles_count = 5``,
            ``absolute = False``): the first of the ``num_observed`` rows is the ego itself, at
            its road-frame position (x, y), the others are the ``num_observed - 1`` nearest
            vehicles relative to it. Without the ego row the policy cannot tell its lane, so
            it cannot see the road edges (measured: a hand-written rule that changes lanes
            when blocked goes off the road in 36 % of environments). False: all
            ``num_observed`` rows are other vehicles.
        far_away_sentinel: (dx, dy) written for every missing observed vehicle: a notional
            vehicle straight ahead, beyond sensor range (never zeros, which read as a crash).
        max_step_turn: the largest heading change of one rollout step [rad] the funnel test
            allows for (its own-axes check, ``footprints.ego_axes_separated``); the rollout
            test refuses a step that turns more (the car's twin turns at most 0.007 rad a
            1/256 s step under the paper's box: 7x below the default).
        heading_pieces: the funnel test splits each interval's heading range into this many
            pieces for its own-axes check.

    Why these traffic numbers: in K * 2 s = 20 s the ego covers 200 m while the others,
    at 4.5 m/s on average, cover about 90 m, so the ego gains about 110 m (20 m if a car holds
    9 m/s, 200 m if it stops) on the traffic. The 12 vehicles start on a 20..152 m grid
    (12 m apart, +-2 m), one per 12 m slot on a random lane: the first ones are reached within
    the first primitives, about 2.4 vehicles share the ego's lane, and most are caught up
    during the episode, so keeping the lane usually fails and overtaking is needed. Since at
    t = 0 only one of five lanes is blocked in each 12 m slot, a gap to overtake through is
    usually open: "always keep" rarely survives all 10 primitives, while a collision-free
    sequence of primitives almost always exists (the rates: docs/results.md, 'The highway's
    traffic'; ``tests/test_highway_scenario.py`` checks it on 200 seeds).
    """

    num_lanes: int = 5
    lane_width: float = 4.0
    num_primitives: int = 10
    primitive_duration: float = 2.0
    ego_speed: float = 10.0
    num_vehicles: int = 12
    first_vehicle_x: float = 20.0
    vehicle_spacing: float = 12.0
    spacing_jitter: float = 2.0
    speed_range: tuple[float, float] = (0.0, 9.0)
    speed_switch_period: float = 1.0
    vehicle_length: float = 5.0
    vehicle_width: float = 2.0
    sensor_range: float = 50.0
    num_observed: int = 5
    ego_in_observation: bool = True
    far_away_sentinel: tuple[float, float] = (100.0, 0.0)
    max_step_turn: float = 0.05
    heading_pieces: int = 4

    def __post_init__(self):
        for name in ("num_lanes", "num_primitives", "num_observed", "heading_pieces"):
            check_int(f"HighwayScenarioConfig.{name}", getattr(self, name), 1)
        if not isinstance(self.ego_in_observation, bool):
            raise ValueError(
                "HighwayScenarioConfig.ego_in_observation must be a bool, got "
                f"{self.ego_in_observation!r}"
            )
        check_int("HighwayScenarioConfig.num_vehicles", self.num_vehicles, 0)
        for name in _POSITIVE_FIELDS + _NON_NEGATIVE_FIELDS:
            check_real(f"HighwayScenarioConfig.{name}", getattr(self, name))
        for name in ("speed_range", "far_away_sentinel"):
            pair = getattr(self, name)
            if isinstance(pair, str | bytes) or np.size(pair) != 2 or np.ndim(pair) != 1:
                raise ValueError(
                    f"HighwayScenarioConfig.{name} must be a pair of numbers, got {pair!r}"
                )
            for value in pair:
                check_real(f"HighwayScenarioConfig.{name}", value)
            if not all(np.isfinite(pair)):
                raise ValueError(f"HighwayScenarioConfig.{name} must be finite, got {pair!r}")
        for name in _POSITIVE_FIELDS:
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"HighwayScenarioConfig.{name} must be positive, got {value!r}")
        for name in _NON_NEGATIVE_FIELDS:
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(
                    f"HighwayScenarioConfig.{name} must be non-negative, got {value!r}"
                )
        if not self.max_step_turn < 0.5 * np.pi:
            raise ValueError(
                "HighwayScenarioConfig.max_step_turn must be below pi/2, got "
                f"{self.max_step_turn!r}"
            )
        lo, hi = self.speed_range
        if not (np.isfinite(lo) and np.isfinite(hi) and 0 <= lo <= hi):
            raise ValueError(
                "HighwayScenarioConfig.speed_range must satisfy 0 <= low <= high (speeds >= 0 "
                f"make swept intervals exact), got {self.speed_range!r}"
            )
        ratio = self.horizon / self.speed_switch_period
        if abs(ratio - round(ratio)) > 1e-9 * ratio:
            raise ValueError(
                f"the horizon {self.horizon!r} s must be a whole number of speed_switch_period "
                f"{self.speed_switch_period!r} s"
            )
        if self.first_vehicle_x - self.spacing_jitter < self.vehicle_length:
            raise ValueError(
                f"first_vehicle_x - spacing_jitter = {self.first_vehicle_x - self.spacing_jitter!r}"
                f" m must be >= vehicle_length {self.vehicle_length!r} m (no overlap at t = 0)"
            )
        if np.hypot(*self.far_away_sentinel) <= self.sensor_range:
            raise ValueError(
                f"far_away_sentinel {self.far_away_sentinel!r} must lie beyond sensor_range "
                f"{self.sensor_range!r} m"
            )

    @property
    def horizon(self) -> float:
        """Episode length K * primitive_duration [s]."""
        return self.num_primitives * self.primitive_duration

    @property
    def num_speed_segments(self) -> int:
        """S, constant-speed segments per vehicle over the horizon."""
        return round(self.horizon / self.speed_switch_period)

    @property
    def lane_centers(self) -> np.ndarray:
        """y of each lane's centre line [m], shape (num_lanes,)."""
        return np.arange(self.num_lanes) * self.lane_width

    @property
    def road_y_limits(self) -> tuple[float, float]:
        """y of the right and left road edges [m]."""
        return (-0.5 * self.lane_width, (self.num_lanes - 0.5) * self.lane_width)

    @property
    def observation_size(self) -> int:
        return 2 * self.num_observed


def _as_seeds(seeds) -> np.ndarray:
    arr = np.asarray(seeds)
    if arr.ndim != 1:
        raise ValueError(f"seeds must be a 1-d sequence of integers, got shape {arr.shape}")
    if arr.size and (arr.dtype == bool or not np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"seeds must be integers, got {seeds!r} (dtype {arr.dtype})")
    if arr.size and arr.min() < 0:
        raise ValueError(f"seeds must be non-negative, got {int(arr.min())}")
    return arr.astype(np.int64)


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class HighwayBatch:
    """N environments as arrays (V = config.num_vehicles, S = config.num_speed_segments).

    Attributes:
        config: the scenario.
        seeds: (N,) the integer seed of each environment.
        ego_lane: (N,) the ego's start lane.
        lanes: (N, V) each other vehicle's lane (fixed for the episode).
        initial_x: (N, V) each other vehicle's x at t = 0 [m].
        speeds: (N, V, S) speed of each vehicle on ``[s T, (s+1) T)``, T the switch period.
    """

    config: HighwayScenarioConfig
    seeds: np.ndarray
    ego_lane: np.ndarray
    lanes: np.ndarray
    initial_x: np.ndarray
    speeds: np.ndarray
    _knots: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        c = self.config
        n, v, s = len(self.seeds), c.num_vehicles, c.num_speed_segments
        shapes = {
            "seeds": (n,),
            "ego_lane": (n,),
            "lanes": (n, v),
            "initial_x": (n, v),
            "speeds": (n, v, s),
        }
        for name, shape in shapes.items():
            value = _frozen(getattr(self, name))
            if value.shape != shape:
                raise ValueError(f"HighwayBatch.{name} must have shape {shape}, got {value.shape}")
            object.__setattr__(self, name, value)
        for name in ("ego_lane", "lanes"):
            value = getattr(self, name)
            if value.size and (value.min() < 0 or value.max() >= c.num_lanes):
                raise ValueError(f"HighwayBatch.{name} must lie in [0, {c.num_lanes}), got {value}")
        if not np.all(np.isfinite(self.initial_x)):
            raise ValueError("HighwayBatch.initial_x must be finite")
        # Speeds >= 0 make every x(t) non-decreasing, which swept_x_interval relies on.
        if not (np.all(np.isfinite(self.speeds)) and np.all(self.speeds >= 0)):
            raise ValueError("HighwayBatch.speeds must be finite and non-negative")
        # x at the switch times s T, s = 0..S: (N, V, S + 1).
        steps = np.cumsum(self.speeds * c.speed_switch_period, axis=-1)
        knots = np.concatenate([self.initial_x[..., None], self.initial_x[..., None] + steps], -1)
        object.__setattr__(self, "_knots", _frozen(knots))

    @classmethod
    def from_seeds(cls, seeds, config: HighwayScenarioConfig | None = None) -> HighwayBatch:
        """Draws one environment per seed. Per seed, in this order, from ``default_rng(seed)``:
        ego lane (integers), V lanes (integers), V position jitters (uniform), V x S speeds
        (uniform, vehicle-major)."""
        config = config if config is not None else HighwayScenarioConfig()
        seeds = _as_seeds(seeds)
        n, v, s = len(seeds), config.num_vehicles, config.num_speed_segments
        ego_lane = np.empty(n, dtype=np.int64)
        lanes = np.empty((n, v), dtype=np.int64)
        jitter = np.empty((n, v))
        speeds = np.empty((n, v, s))
        lo, hi = config.speed_range
        for i, seed in enumerate(seeds):  # one generator per environment, vectorised inside
            rng = np.random.default_rng(int(seed))
            ego_lane[i] = rng.integers(config.num_lanes)
            lanes[i] = rng.integers(config.num_lanes, size=v)
            jitter[i] = rng.uniform(-config.spacing_jitter, config.spacing_jitter, size=v)
            speeds[i] = rng.uniform(lo, hi, size=(v, s))
        initial_x = config.first_vehicle_x + np.arange(v) * config.vehicle_spacing + jitter
        return cls(config, seeds, ego_lane, lanes, initial_x, speeds)

    def __len__(self) -> int:
        return len(self.seeds)

    @property
    def ego_start_xy(self) -> np.ndarray:
        """(N, 2) the ego's centre at t = 0 [m]."""
        return np.stack([np.zeros(len(self)), self.ego_lane * self.config.lane_width], -1)

    @property
    def vehicle_y(self) -> np.ndarray:
        """(N, V) each other vehicle's y (its lane centre) [m], constant in time."""
        return self.lanes * self.config.lane_width

    def positions(self, t) -> np.ndarray:
        """Others' x [m] at time(s) t in [0, horizon]: (N, V) for a scalar t, else
        ``t.shape + (N, V)``. Exact: x is piecewise linear with knots at the switch times."""
        c = self.config
        ts = np.asarray(t, dtype=float)
        if not np.all(np.isfinite(ts)) or (ts.size and (ts.min() < 0 or ts.max() > c.horizon)):
            raise ValueError(f"t must lie in [0, {c.horizon}] s, got {t!r}")
        seg = np.clip(
            np.floor(ts / c.speed_switch_period).astype(np.int64), 0, c.num_speed_segments - 1
        )
        tau = ts - seg * c.speed_switch_period  # time into the segment, (...,)
        flat_seg = seg.reshape(-1)
        x0 = self._knots[..., flat_seg]  # (N, V, M)
        v = self.speeds[..., flat_seg]
        x = x0 + v * tau.reshape(-1)
        return np.moveaxis(x, -1, 0).reshape(ts.shape + x.shape[:2])

    def vehicle_xy(self, t) -> np.ndarray:
        """Others' centres [m] at time(s) t: ``t.shape + (N, V, 2)``."""
        x = self.positions(t)
        return np.stack([x, np.broadcast_to(self.vehicle_y, x.shape)], -1)

    def swept_x_interval(self, t0, t1) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) bounds of each vehicle's centre x over [t0, t1], shapes as ``positions``.

        Exact: every x(t) is non-decreasing (speeds >= 0, checked on construction), so
        lo = x(t0) and hi = x(t1)."""
        t0a, t1a = np.asarray(t0, dtype=float), np.asarray(t1, dtype=float)
        if np.any(t1a < t0a):
            raise ValueError(f"swept_x_interval needs t0 <= t1, got t0={t0!r}, t1={t1!r}")
        assert np.all(self.speeds >= 0), "swept intervals need non-negative speeds"
        return self.positions(t0a), self.positions(t1a)


def footprint_corners(xy, heading, config: HighwayScenarioConfig) -> np.ndarray:
    """Corners of the length x width footprint centred at ``xy`` (..., 2) with ``heading``
    (...,) [rad]: (..., 4, 2), counter-clockwise from rear-right."""
    xy, heading = np.asarray(xy, dtype=float), np.asarray(heading, dtype=float)
    half = 0.5 * np.array([config.vehicle_length, config.vehicle_width])
    local = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]) * half
    c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]
    x = xy[..., None, 0] + c * local[:, 0] - s * local[:, 1]
    y = xy[..., None, 1] + s * local[:, 0] + c * local[:, 1]
    return np.stack([x, y], -1)


def footprints_overlap(ego_xy, ego_heading, vehicle_xy, config: HighwayScenarioConfig):
    """Whether the ego's footprint (centre ``ego_xy`` (..., 2), ``ego_heading`` (...,) [rad])
    overlaps with positive area the heading-0 footprint of another vehicle centred at
    ``vehicle_xy`` (..., 2); arguments broadcast. Exact, by the separating-axis theorem."""
    ego_xy, vehicle_xy = np.asarray(ego_xy, dtype=float), np.asarray(vehicle_xy, dtype=float)
    h = np.asarray(ego_heading, dtype=float)
    a, b = 0.5 * config.vehicle_length, 0.5 * config.vehicle_width
    d = vehicle_xy - ego_xy
    c, s = np.abs(np.cos(h)), np.abs(np.sin(h))
    # Axes: the road's x and y (the other car's), and the ego's forward and lateral ones.
    sep_x = np.abs(d[..., 0]) >= a * c + b * s + a
    sep_y = np.abs(d[..., 1]) >= a * s + b * c + b
    along = np.abs(np.cos(h) * d[..., 0] + np.sin(h) * d[..., 1])
    across = np.abs(-np.sin(h) * d[..., 0] + np.cos(h) * d[..., 1])
    sep_u = along >= a + a * c + b * s
    sep_n = across >= b + a * s + b * c
    return ~(sep_x | sep_y | sep_u | sep_n)


def leaves_road(ego_xy, ego_heading, config: HighwayScenarioConfig) -> np.ndarray:
    """Whether any part of the ego's footprint lies outside the road's edges in y."""
    y = footprint_corners(ego_xy, ego_heading, config)[..., 1]
    lo, hi = config.road_y_limits
    return (y.min(-1) < lo) | (y.max(-1) > hi)
