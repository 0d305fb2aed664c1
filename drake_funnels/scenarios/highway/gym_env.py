"""``drake_funnels/HighwayFunnels-v0``: the highway scenario as a gymnasium environment.

A thin view over a one-environment ``HighwayBatch``; registered by ``import drake_funnels``.

    env = gymnasium.make("drake_funnels/HighwayFunnels-v0", config={"num_vehicles": 6})
    env.unwrapped.configure({"num_primitives": 5})  # from the next reset() on

- Configuration, as highway-env's: ``config`` is a dict of ``HighwayScenarioConfig`` fields
  merged into the defaults (``default_config()``), or a ``HighwayScenarioConfig``;
  ``configure(config)`` merges into the current one, effective at the next ``reset()``. The
  primitive library must agree with the scenario: each primitive lasts
  ``primitive_duration`` and ends ``ego_speed * primitive_duration`` ahead and
  (+lane_width, 0, -lane_width) across; anything else is refused.
- Action: ``Discrete(3)``, a primitive of the car library: 0 "left" (+lane_width in y),
  1 "keep", 2 "right" (-lane_width in y).
- One step executes the chosen primitive along its nominal trajectory (no disturbance),
  placed by translating its local frame to the ego's current nominal end.
- Observation: ``nearest_vehicle_observation`` at the step's end time, shape
  (2 num_observed,) = (10,): the (num_observed, 2) table of ``Kinematics`` below, flattened
  row-major (``obs.reshape(-1, len(env.observation_features))``).
- Reward: 1/K per primitive that ends without collision, so the return is k/K and the
  paper's cost is 1 - return.
- Terminated on collision (ego footprint overlapping another vehicle's, or leaving the road,
  checked at ``collision_check_dt`` samples along the primitive, endpoints included) or
  after K primitives. ``info``: "time" [s], "ego_pose" (x, y, theta), "crashed",
  "primitives_completed", "seed".
- Rendering (``render_mode="rgb_array"``): highway-env's road and vehicle graphics of the
  bridge's road, offscreen; image (screen_height, screen_width, 3) following the ego in x,
  centred on the road in y, flipped so that +y (left) is up. Over the road, the funnel of the
  last executed primitive at its anchor (``show_funnel``): its intervals' footprints
  (``footprints.interval_footprints``), green where the funnel-sequence cost's test passes
  it, red where it fails it. pygame is imported on the first render only.

The observation next to highway-env's ``KinematicObservation`` (``"type": "Kinematics"``
with its defaults). Its numbers are exactly those the certificate's policy sees
(``nearest_vehicle_observation``, the paper's sensor); only what leaves them unchanged follows
``Kinematics``:

==================  ================================  ======================================
Kinematics          here                              why it differs
==================  ================================  ======================================
vehicles_count=5    ``num_observed`` = 5 rows, the    same
                    ego's included
features            ("x", "y"), not presence, x, y,   the paper's policy sees positions only
                    vx, vy (``observation_features``)
ego row first       same; ``ego_in_observation=       same (False: an option; the policy
                    False`` drops it                  then cannot tell its lane)
absolute=False      same: ego row in the road frame,  same
                    others relative to the ego
order="sorted"      nearest first by centre           highway-env sorts by longitudinal lane
                    distance, ties by vehicle index   distance; the paper's sensor
see_behind=False    vehicles behind are seen          the paper's sensor (a car just behind
                                                      matters for a lane change)
200 m range, <      ``sensor_range`` 50 m, <=         the paper's sensor
missing rows: 0     ``far_away_sentinel`` (100, 0)    no presence column; zeros read as a
                                                      vehicle on the ego, a crash
normalize, clip     raw metres                        the policy scales by its architecture's
                                                      ``position_scale`` itself
Box (5, F) float32  Box (10,) float64, finite bounds  the policy's input vector; bounds
                                                      follow the config
==================  ================================  ======================================
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from drake_funnels.scenarios.highway.costs import HighwayFunnelTest
from drake_funnels.scenarios.highway.footprints import interval_footprints
from drake_funnels.scenarios.highway.observations import nearest_vehicle_observation
from drake_funnels.scenarios.highway.scenario import HighwayScenario
from drake_funnels.scenarios.highway.traffic import (
    HighwayBatch,
    HighwayScenarioConfig,
    footprints_overlap,
    leaves_road,
)

ACTIONS = ("left", "keep", "right")
#: Lateral end displacement of each action's primitive, in lane widths.
_LANE_CHANGES = (1.0, 0.0, -1.0)
#: highway-env configuration keys -> this environment's.
_HIGHWAY_ENV_KEYS = {
    "vehicles_count": "num_vehicles",
    "lanes_count": "num_lanes",
    "observation": "num_observed, ego_in_observation",
}


class HighwayFunnelsEnv(gym.Env):
    """The paper's highway task, one environment per ``reset(seed=)``.

    Args:
        config: the scenario: a ``HighwayScenarioConfig``, or a dict of its fields merged into
            ``default_config()`` (highway-env's ``config={...}``).
        library: primitives indexable by "left", "keep", "right" (``MotionPrimitive``s with
            ``duration``, ``end_displacement`` and ``nominal_state(t)`` -> (x, y, theta, ...));
            default the car's (``HighwayScenario().robot.primitive_library()``).
        render_mode: None or "rgb_array".
        collision_check_dt: spacing of the collision samples along a primitive [s].
        screen_width, screen_height: image size [px]; scaling [px/m]; centering_position:
            where the ego sits in the image (fractions of width, height).
        funnels: the funnel library drawn by ``render`` (``[name]`` for "left", "keep",
            "right"); default the car's (``robot.funnel_library()``, loaded at the first
            render).
        show_funnel: draw the last primitive's funnel.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    #: Columns of the observation's (num_observed, 2) table (``Kinematics``'s ``features``).
    observation_features = ("x", "y")

    def __init__(
        self,
        config: HighwayScenarioConfig | dict | None = None,
        library=None,
        render_mode: str | None = None,
        collision_check_dt: float = 0.05,
        screen_width: int = 600,
        screen_height: int = 150,
        scaling: float = 5.5,
        centering_position: tuple[float, float] = (0.3, 0.5),
        funnels=None,
        show_funnel: bool = True,
    ):
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        if not collision_check_dt > 0:
            raise ValueError(f"collision_check_dt must be positive, got {collision_check_dt!r}")
        self.collision_check_dt = float(collision_check_dt)
        if library is None:
            library = HighwayScenario().robot.primitive_library()
        self.primitives = [library[name] for name in ACTIONS]
        self._end = np.stack(
            [np.asarray(p.end_displacement, dtype=float)[:3] for p in self.primitives]
        )
        self.render_size = (int(screen_width), int(screen_height))
        self.scaling = float(scaling)
        self.centering_position = tuple(centering_position)
        self._funnels = funnels
        self.show_funnel = bool(show_funnel)
        self._last_primitive = None  # (action, anchor, start time) of the last step

        self.action_space = spaces.Discrete(len(ACTIONS))
        self.batch: HighwayBatch | None = None
        self._surface = None
        self._next_config: HighwayScenarioConfig | None = None
        self._set_config(_merge_config(HighwayScenarioConfig(), config))

    # -- highway-env API -------------------------------------------------------------------

    @classmethod
    def default_config(cls) -> dict:
        """The scenario's defaults, ``HighwayScenarioConfig()`` as a dict."""
        return dataclasses.asdict(HighwayScenarioConfig())

    def configure(self, config: dict | HighwayScenarioConfig | None) -> None:
        """Merges ``config`` (a dict of ``HighwayScenarioConfig`` fields, or a whole one) into
        the current scenario, as highway-env's ``AbstractEnv.configure``.

        Effective at the next ``reset()`` (at once before the first), which also updates
        ``observation_space``; until then ``self.config`` stays the running episode's. The
        merged scenario is checked here: an unknown key, an invalid value or a value the
        primitive library disagrees with raises and changes nothing."""
        if not config:
            return
        base = self._next_config if self._next_config is not None else self.config
        new = _merge_config(base, config)
        self._check_library(new)
        if self.batch is None:
            self._set_config(new)
        else:
            self._next_config = new

    # -- gymnasium API ---------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """``seed`` is the environment seed; without one it is drawn from ``self.np_random``.
        A scenario given to ``configure()`` since the last reset takes effect here."""
        super().reset(seed=seed)
        if self._next_config is not None:
            self._set_config(self._next_config)
        env_seed = seed if seed is not None else int(self.np_random.integers(2**31 - 1))
        self.batch = HighwayBatch.from_seeds([env_seed], self.config)
        self.time = 0.0
        self.pose = np.array([0.0, float(self.batch.ego_start_xy[0, 1]), 0.0])
        self.primitives_completed = 0
        self.crashed = False
        self._last_primitive = None
        return self._observation(), self._info()

    def step(self, action):
        if self.batch is None:
            raise RuntimeError("call reset() before step()")
        if self.crashed or self.primitives_completed >= self.config.num_primitives:
            raise RuntimeError("the episode has terminated; call reset()")
        if not self.action_space.contains(action):
            raise ValueError(f"action must be one of 0, 1, 2 ({ACTIONS}), got {action!r}")
        a = int(action)
        # Ego along the primitive, placed by translation (x, y) and heading offset.
        path = self._nominal[a] + self.pose  # (T, 3)
        vehicles = self.batch.vehicle_xy(self.time + self._tau)[:, 0]  # (T, V, 2)
        hit = footprints_overlap(path[:, None, :2], path[:, None, 2], vehicles, self.config)
        off_road = leaves_road(path[:, :2], path[:, 2], self.config)
        self.crashed = bool(hit.any() or off_road.any())
        self._last_primitive = (a, self.pose.copy(), self.time)
        self.time = self.time + self.config.primitive_duration
        self.pose = self.pose + self._end[a]
        reward = 0.0
        if not self.crashed:
            self.primitives_completed += 1
            reward = 1.0 / self.config.num_primitives
        terminated = self.crashed or self.primitives_completed >= self.config.num_primitives
        return self._observation(), reward, terminated, False, self._info()

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called with render_mode=None; pass render_mode='rgb_array'")
            return None
        if self.batch is None:
            raise RuntimeError("call reset() before render()")
        # Rendering only: the bridge imports highway-env's graphics and pygame on first use.
        from drake_funnels.scenarios.highway import highway_env_bridge

        if self._surface is None:
            self._surface = highway_env_bridge.make_surface(self.render_size)
        return highway_env_bridge.draw(
            self._surface,
            self.batch,
            0,
            self.time,
            self.pose,
            self.config.ego_speed,
            (255, 100, 100) if self.crashed else (50, 200, 0),  # red / green
            self.scaling,
            self.centering_position,
            self._funnel_boxes() if self.show_funnel else (),
        )

    @property
    def funnels(self):
        """The funnel library ``render`` draws (the car's unless one was given)."""
        if self._funnels is None:
            self._funnels = HighwayScenario().robot.funnel_library()
        return self._funnels

    def _funnel_boxes(self) -> list:
        """The last primitive's funnel footprints, coloured by the funnel test (``render``)."""
        if self._last_primitive is None:
            return []
        a, anchor, t0 = self._last_primitive
        funnel = self.funnels[ACTIONS[a]]
        offset = np.zeros(funnel.num_states)
        offset[:3] = anchor
        bounds = interval_footprints(
            funnel.interval_lo + offset, funnel.interval_hi + offset, self.config
        )
        test = HighwayFunnelTest(self.batch, self.funnels, ACTIONS)
        failed = bool(test(np.array([0]), np.array([a]), anchor[None], t0)[0])
        rgba = (230, 40, 40, 90) if failed else (40, 180, 70, 90)
        return [(*bounds, rgba)]

    def close(self):
        self._surface = None

    # -- helpers ---------------------------------------------------------------------------

    def _check_library(self, config: HighwayScenarioConfig) -> None:
        """Raises unless every primitive lasts ``primitive_duration`` and ends
        ``ego_speed * primitive_duration`` ahead and its lane change across."""
        for p, lanes, end in zip(self.primitives, _LANE_CHANGES, self._end, strict=True):
            if abs(p.duration - config.primitive_duration) > 1e-12:
                raise ValueError(
                    f"primitive {p.name!r} lasts {p.duration!r} s, the scenario's primitives "
                    f"{config.primitive_duration!r} s; pass a library that matches"
                )
            expected = (config.ego_speed * config.primitive_duration, lanes * config.lane_width)
            if not np.allclose(end[:2], expected, rtol=1e-9, atol=1e-9):
                raise ValueError(
                    f"primitive {p.name!r} ends at (dx, dy) = {tuple(end[:2].tolist())} m, the "
                    f"scenario's ego_speed * primitive_duration and lane_width give {expected} m; "
                    "pass a library that matches"
                )

    def _set_config(self, config: HighwayScenarioConfig) -> None:
        """Makes ``config`` the scenario, with everything derived from it."""
        self._check_library(config)
        duration = config.primitive_duration
        samples = int(np.ceil(duration / self.collision_check_dt - 1e-9)) + 1
        self._tau = np.linspace(0.0, duration, samples)
        # Nominal (x, y, theta) of each primitive at the collision samples, local frame.
        self._nominal = np.stack(
            [np.asarray(p.nominal_state(self._tau))[:, :3] for p in self.primitives]
        )
        self.config = config
        self.observation_space = _observation_space(config)
        self._next_config = None

    def _observation(self) -> np.ndarray:
        vehicles = self.batch.vehicle_xy(min(self.time, self.config.horizon))  # (1, V, 2)
        obs = nearest_vehicle_observation(self.pose[None, :2], vehicles, self.config)[0]
        return obs.astype(self.observation_space.dtype)

    def _info(self) -> dict:
        return {
            "time": self.time,
            "ego_pose": self.pose.copy(),
            "crashed": self.crashed,
            "primitives_completed": self.primitives_completed,
            "seed": int(self.batch.seeds[0]),
        }


def _observation_space(config: HighwayScenarioConfig) -> spaces.Box:
    """Bounds of ``nearest_vehicle_observation``: relative positions within the sensor range
    or the sentinel; the ego's own row (if any) anywhere on the road it can reach in the
    horizon, widened by the sensor range."""
    rel = max(config.sensor_range, *np.abs(config.far_away_sentinel))
    low = np.full(config.observation_size, -rel)
    high = np.full(config.observation_size, rel)
    if config.ego_in_observation:
        y_lo, y_hi = config.road_y_limits
        low[:2] = (-config.sensor_range, y_lo - config.sensor_range)
        high[:2] = (
            config.ego_speed * config.horizon + config.sensor_range,
            y_hi + config.sensor_range,
        )
    return spaces.Box(low, high, dtype=np.float64)


def _merge_config(
    base: HighwayScenarioConfig, config: dict | HighwayScenarioConfig | None
) -> HighwayScenarioConfig:
    """``base`` with the fields in ``config`` replaced (lists become tuples); a whole
    ``HighwayScenarioConfig`` replaces it."""
    if config is None:
        return base
    if isinstance(config, HighwayScenarioConfig):
        return config
    if not isinstance(config, Mapping):
        raise TypeError(
            f"config must be a dict or a HighwayScenarioConfig, got {type(config).__name__}"
        )
    valid = [f.name for f in dataclasses.fields(HighwayScenarioConfig)]
    unknown = [key for key in config if key not in valid]
    if unknown:
        raise ValueError(
            f"unknown HighwayFunnelsEnv config key{'s' if len(unknown) > 1 else ''} "
            f"{', '.join(_describe_key(key) for key in unknown)}; valid keys: {', '.join(valid)}"
        )
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in config.items()}
    return dataclasses.replace(base, **values)


def _describe_key(key) -> str:
    here = _HIGHWAY_ENV_KEYS.get(key)
    return f"{key!r} (highway-env's; here {here})" if here else repr(key)
