"""``drake_funnels/ForestFunnels-v0``: the forest scenario as a gymnasium environment.

A thin view over a one-field ``ForestBatch`` and ``ForestScenario``; registered by ``import
drake_funnels``::

    env = gymnasium.make("drake_funnels/ForestFunnels-v0", render_mode="rgb_array")
    obs, info = env.reset(seed=3)          # field 3: scenario.environments([3])
    obs, reward, terminated, truncated, info = env.step(3)   # "x+0.0", straight ahead

Frames and units are the forest's (``field``): x [m] across (the drone's right), y [m] along
the flight, z [m] up.

- Action: ``Discrete(J)`` (J = 7), a primitive of ``scenario.robot.primitive_library()`` in
  library order (``env.unwrapped.names``: "x-0.24" ... "x+0.24", the lateral end offset [m]).
- One step executes primitive a from the current *anchor* (the nominal pose where it starts,
  the previous primitive's nominal end) and moves the anchor by its end displacement (1 m
  along +y), as ``planner.plan(observe="nominal")`` does.
- Observation: the depth image at the current anchor (``scenario.observe``: level camera,
  ``Box(0, 1, (H, W), float32)``, (50, 50) by default; row 0 the image's top, column 0 its
  left, the drone's -x side; 1 is far).
- Failure: a primitive *fails* where its funnel, placed at its anchor, may meet a cylinder, a
  wall, the ground or the ceiling (``costs.ForestFunnelTest``: exactly the test of
  ``scenario.funnel_sequence_cost``), or where it may not follow the previous primitive (not
  composable in the funnel library: no funnel then holds; the planner never chooses such a
  primitive).
- Reward 1/K per primitive completed (K = ``scenario.num_decisions``, 14), so the return is
  k/K and the funnel-sequence cost ``C = 1 - return``. Terminated on the first failing
  primitive (its reward is 0); truncated after K primitives without a failure.
- ``info``: "anchor" (3,) the current anchor [m], "k" primitives completed, "funnel_failed"
  whether the last primitive failed, "composable" whether it could follow the one before,
  "primitive" its name, "time" [s] the current decision time, "seed" the field's seed (-1 for
  a hand-built one); with ``rollout=True`` also "rollout_failed" (the last primitive's
  simulated motion met an obstacle: ``costs.step_hits``), "rollout_k" (primitives the rollout
  completed before its first failure) and "state" (12,) the simulated world-frame state.
- ``rollout=True``: every primitive is also simulated by the batched twin
  (``learning.policy_costs.load_rollout_model``: ~20 s to build, once per process) from the
  previous simulated state under one signal per episode of kind ``disturbance`` ("none",
  "uniform", "bang_bang"; drawn from the env's ``np_random`` on [0, K T], switching every
  ``switch_period``) in the funnels' disturbance box. Decisions stay at the nominal anchors,
  so a rollout inside its funnels fails no earlier than they do (``c <= C``, Remark 1).
- Rendering (``render_mode="rgb_array"``): a matplotlib top view (:func:`plot_field`, x across,
  y up the image) of the field, the funnels executed so far as translucent boxes grown by the
  disc's horizontal reach (the failing one red), the nominal path, the rollout and the anchor;
  an (H, W, 3) uint8 image of ``render_size`` = (width, height) pixels.
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from drake_funnels.checks import is_int
from drake_funnels.planning import planner
from drake_funnels.planning.plans import Plan
from drake_funnels.planning.rollout_model import end_displacements, pad_pose, start_state, window
from drake_funnels.rollouts import disturbances
from drake_funnels.scenarios.forest import costs
from drake_funnels.scenarios.forest.field import ForestBatch
from drake_funnels.scenarios.forest.scenario import ForestScenario

#: Disturbance kinds of ``rollout=True``.
ROLLOUT_DISTURBANCES = ("none", "uniform", "bang_bang")

#: The cylinders' colour, 8-bit RGB: drawn opaque, so their inside has exactly this colour in
#: the rendered image.
CYLINDER_RGB = (46, 125, 50)
#: Colours of :func:`plot_field` (RGB in [0, 1]).
CYLINDER_COLOUR = tuple(c / 255 for c in CYLINDER_RGB)
WALL_COLOUR = (0.38, 0.38, 0.38)
FUNNEL_COLOUR = (1.0, 0.55, 0.0)
FAILED_COLOUR = (0.85, 0.1, 0.1)
NOMINAL_COLOUR = (0.12, 0.35, 0.75)
ROLLOUT_COLOUR = (0.6, 0.0, 0.6)


class ForestFunnelsEnv(gym.Env):
    """The paper's forest task, one field per ``reset(seed=)`` (module docstring).

    Args:
        scenario: the task (default ``ForestScenario()``).
        funnels: the funnel library the primitives are tested with: ``funnels[name]`` and
            ``funnels.composable(a, b)`` (default ``scenario.robot.funnel_library()``, cached
            on disk; ~5 min on two cores when it is not).
        field: a one-field ``ForestBatch`` of the scenario's ``ForestConfig`` flown at every
            reset instead of the seed's (e.g. ``ForestBatch.from_obstacles``).
        render_mode: None or "rgb_array".
        rollout: also simulate every primitive with the batched twin (module docstring).
        disturbance: the rollout's signal kind, one of :data:`ROLLOUT_DISTURBANCES`.
        switch_period: the rollout signal's switch period [s].
        render_size: (width, height) of the rendered image [px].
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(
        self,
        scenario: ForestScenario | None = None,
        funnels=None,
        field: ForestBatch | None = None,
        render_mode: str | None = None,
        rollout: bool = False,
        disturbance: str = "bang_bang",
        switch_period: float = 0.5,
        render_size: tuple[int, int] = (420, 600),
    ):
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.scenario = ForestScenario() if scenario is None else scenario
        if not isinstance(self.scenario, ForestScenario):
            raise TypeError(f"scenario must be a ForestScenario, got {type(scenario).__name__}")
        if field is not None:
            _check_field(field, self.scenario)
        self.field = field
        self.library = list(self.scenario.robot.primitive_library())
        self.names = tuple(p.name for p in self.library)
        self.funnels = self.scenario.robot.funnel_library() if funnels is None else funnels
        self._composable = planner.composability_matrix(self.funnels, self.names)
        self._first = planner.initial_composability(
            self.funnels, self.names, start_state(self.library)
        )
        self._disp = end_displacements(self.library)
        self.num_decisions = self.scenario.num_decisions
        self.period = self.scenario.decision_period
        if disturbance not in ROLLOUT_DISTURBANCES:
            raise ValueError(
                f"disturbance must be one of {ROLLOUT_DISTURBANCES}, got {disturbance!r}"
            )
        if not (np.isfinite(switch_period) and switch_period > 0):
            raise ValueError(f"switch_period must be positive and finite, got {switch_period!r}")
        self.rollout = bool(rollout)
        self.disturbance = disturbance
        self.switch_period = float(switch_period)
        self._rollouts = None
        if self.rollout:  # here, not at the top: the twin takes ~20 s to build
            from drake_funnels.learning.policy_costs import load_rollout_model

            self._rollouts = load_rollout_model(self.scenario.robot)
        width, height = (int(v) for v in render_size)
        if width < 50 or height < 50:
            raise ValueError(f"render_size must be at least (50, 50) px, got {render_size!r}")
        self.render_size = (width, height)

        camera = self.scenario.camera
        self.action_space = spaces.Discrete(len(self.names))
        self.observation_space = spaces.Box(
            0.0, 1.0, (camera.height, camera.width), dtype=np.float32
        )
        self.batch: ForestBatch | None = None

    # -- gymnasium API ---------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """``seed`` is the field's seed (``scenario.environments([seed])``; ignored for the
        field given to the constructor, but it still seeds ``np_random``); without one it is
        drawn from ``self.np_random``."""
        super().reset(seed=seed)
        if self.field is not None:
            self.batch = self.field
        else:
            env_seed = seed if seed is not None else int(self.np_random.integers(2**31 - 1))
            self.batch = self.scenario.environments([env_seed])
        self._test = costs.ForestFunnelTest(self.batch, self.funnels, self.names)
        self.anchor = np.asarray(self.scenario.start_poses(self.batch)[0], dtype=float)
        self.decisions: list[int] = []
        self.anchors: list[np.ndarray] = []
        self.k = 0
        self.failed = False
        self._last = {"funnel_failed": False, "composable": True, "primitive": None}
        if self.rollout:
            self._reset_rollout()
        return self._observation(), self._info()

    def step(self, action):
        if self.batch is None:
            raise RuntimeError("call reset() before step()")
        if self.failed or len(self.decisions) >= self.num_decisions:
            raise RuntimeError("the episode has ended; call reset()")
        a = self._check_action(action)
        m = len(self.decisions)
        allowed = self._first if m == 0 else self._composable[self.decisions[-1]]
        composable = bool(allowed[a])
        hit = self._test(np.array([0]), np.array([a]), self.anchor[None], m * self.period)
        funnel_failed = bool(hit[0]) or not composable
        if self.rollout:
            self._step_rollout(a, m)
        self.decisions.append(a)
        self.anchors.append(self.anchor.copy())
        self.anchor = self.anchor + self._disp[a]
        self.failed = funnel_failed
        self._last = {
            "funnel_failed": funnel_failed,
            "composable": composable,
            "primitive": self.names[a],
        }
        reward = 0.0
        if not funnel_failed:
            self.k += 1
            reward = 1.0 / self.num_decisions
        terminated = funnel_failed
        truncated = not terminated and len(self.decisions) >= self.num_decisions
        return self._observation(), reward, terminated, truncated, self._info()

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called with render_mode=None; pass render_mode='rgb_array'")
            return None
        if self.batch is None:
            raise RuntimeError("call reset() before render()")
        # plotting only, imported when drawing
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        dpi = 100
        width, height = self.render_size
        fig = Figure(figsize=(width / dpi, height / dpi), dpi=dpi, layout="constrained")
        canvas = FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        paths = [self._rollout_path()] if self.rollout and self._path else ()
        plot_field(
            ax,
            self.batch,
            0,
            plan=self.plan() if self.decisions else None,
            funnels=self.funnels,
            completed=self.k,
            anchor=self.anchor,
            paths=paths,
        )
        seed = int(self.batch.seeds[0])
        field = f"field {seed}" if seed >= 0 else "hand-built field"
        ax.set_title(f"{field}: {self.k} of {self.num_decisions} primitives", fontsize=9)
        canvas.draw()
        image = np.asarray(canvas.buffer_rgba())[..., :3].copy()
        return image

    # -- views -----------------------------------------------------------------------------

    def plan(self) -> Plan:
        """The primitives executed so far as a one-policy, one-field nominal ``Plan``."""
        return Plan(
            decisions=np.array(self.decisions, dtype=np.int64).reshape(1, 1, -1),
            anchors=np.array(self.anchors, dtype=float).reshape(1, 1, -1, 3),
            names=self.names,
            duration=self.period,
            initial_state=start_state(self.library),
        )

    # -- helpers ---------------------------------------------------------------------------

    def _check_action(self, action) -> int:
        if not is_int(action):
            raise TypeError(
                f"action must be an integer in 0..{len(self.names) - 1} (a primitive of "
                f"{self.names}), got {action!r}"
            )
        if not 0 <= int(action) < len(self.names):
            raise ValueError(
                f"action must lie in 0..{len(self.names) - 1} (a primitive of {self.names}), "
                f"got {action!r}"
            )
        return int(action)

    def _observation(self) -> np.ndarray:
        t = len(self.decisions) * self.period
        image = self.scenario.observe(self.batch, self.anchor[None, None], t)[0, 0]
        return image.reshape(self.observation_space.shape).astype(np.float32)

    def _info(self) -> dict:
        info = {
            "anchor": self.anchor.copy(),
            "k": self.k,
            "time": len(self.decisions) * self.period,
            "seed": int(self.batch.seeds[0]),
            **self._last,
        }
        if self.rollout:
            info["rollout_failed"] = self._rollout_failed
            info["rollout_k"] = self._rollout_k
            info["state"] = self._state + pad_pose(self.anchor, self._state.size)
        return info

    def _reset_rollout(self) -> None:
        box = getattr(self.funnels, "disturbance", None)
        bound = (box if box is not None else self.scenario.disturbance_box).half_widths
        horizon = self.num_decisions * self.period
        if self.disturbance == "none":
            self._signal = disturbances.zero(1, bound.size, horizon)
        elif self.disturbance == "uniform":
            self._signal = disturbances.uniform_random(
                1, bound, horizon, self.switch_period, self.np_random
            )
        else:
            self._signal = disturbances.bang_bang(
                1, bound, horizon, self.switch_period, self.np_random
            )
        self._state = start_state(self.library).copy()  # local frame of the next primitive
        self._path: list[np.ndarray] = []
        self._rollout_failed = False
        self._rollout_k = 0
        self._rollout_ended = False

    def _step_rollout(self, a: int, m: int) -> None:
        signal = window(self._signal, m * self.period, self.period)
        times, states = self._rollouts.simulate(np.array([a]), self._state[None], signal)
        world = states + pad_pose(self.anchor, states.shape[-1])
        hit = costs.step_hits(world, np.array([0]), m * self.period + times, self.batch)
        self._rollout_failed = bool(hit[0])
        if self._rollout_failed:
            self._rollout_ended = True
        elif not self._rollout_ended:
            self._rollout_k += 1
        self._path.append(world[0])
        self._state = states[0, -1] - pad_pose(self._disp[a], states.shape[-1])

    def _rollout_path(self) -> np.ndarray:
        return np.concatenate(self._path)


def _check_field(field, scenario: ForestScenario) -> None:
    if not isinstance(field, ForestBatch):
        raise TypeError(f"field must be a ForestBatch, got {type(field).__name__}")
    if len(field) != 1:
        raise ValueError(f"field must hold exactly one field, got {len(field)}")
    if field.config != scenario.config:
        raise ValueError(
            "field was made for another ForestConfig than the scenario's: pass "
            "scenario=ForestScenario(field.config)"
        )


# -- drawing ---------------------------------------------------------------------------------


def plot_field(
    ax,
    batch: ForestBatch,
    i: int = 0,
    *,
    plan: Plan | None = None,
    funnels=None,
    policy: int = 0,
    completed: int | None = None,
    anchor=None,
    paths: Sequence[np.ndarray] = (),
    group_size: int = 64,
    y_limits: tuple[float, float] | None = None,
):
    """Draws field ``i`` of ``batch`` from above on the matplotlib axes ``ax``: x [m] across,
    y [m] up; the cylinders as discs (drawn over the funnels, so that an overlap shows), the
    walls and the start.

    Args:
        plan: with ``funnels``, the sequence of ``policy`` in field ``i`` is drawn: each
            funnel placed at its anchor as translucent boxes, each the hull of ``group_size``
            consecutive interval boxes of centre positions grown by the disc's horizontal
            reach at their tilt bound (a rounded box: the region the disc may sweep, as
            ``costs.ForestFunnelTest`` tests it), and the nominal path.
        completed: the primitives completed (k); decision k, the first that fails, is drawn
            red and later ones are not drawn (default: every decision is drawn).
        anchor: (3,) a pose [m] to mark (the current anchor).
        paths: world-frame state arrays (S, >= 2) to draw as rollouts.
        y_limits: the view along y [m] (default: the field with a 1 m margin).

    Returns:
        ``ax``.
    """
    # plotting only, imported when drawing
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Circle, FancyBboxPatch, Rectangle

    config = batch.config
    inner = config.wall_inner_x
    y_lo, y_hi = y_limits or (config.start[1] - 1.0, config.centre_y_range[1] + 1.0)
    ax.add_collection(
        PatchCollection(
            [Circle(c, r) for c, r in zip(batch.centres[i], batch.radii[i], strict=True)],
            facecolor=CYLINDER_COLOUR,
            edgecolor="none",
            zorder=3.5,
        )
    )
    for side in (-1.0, 1.0):
        x = inner if side > 0 else -inner - config.wall_thickness
        ax.add_patch(
            Rectangle(
                (x, y_lo), config.wall_thickness, y_hi - y_lo, color=WALL_COLOUR, lw=0, zorder=2
            )
        )
    if plan is not None:
        if funnels is None:
            raise ValueError("plot_field draws a plan with its funnels: pass funnels=")
        dec = plan.decisions_4d()[policy, i, 0]
        anc = plan.anchors_4d()[policy, i, 0]
        live = np.flatnonzero(dec >= 0)
        last = live.size if completed is None else min(int(completed) + 1, live.size)
        live = live[:last]
        if live.size:
            bodies = costs.FunnelBodies.from_library(funnels, plan.names, config, group_size)
            boxes, colours = [], []
            for m in live:
                j = int(dec[m])
                fail = completed is not None and m == completed
                for s, e in zip(bodies.bounds[:-1], bodies.bounds[1:], strict=True):
                    xa, xb = bodies.x_lo[j, s:e].min(), bodies.x_hi[j, s:e].max()
                    ya, yb = bodies.y_lo[j, s:e].min(), bodies.y_hi[j, s:e].max()
                    pad = float(bodies.reach_h[j, s:e].max())
                    boxes.append(
                        FancyBboxPatch(
                            (xa + anc[m, 0], ya + anc[m, 1]),
                            xb - xa,
                            yb - ya,
                            boxstyle=f"round,pad={pad}",
                        )
                    )
                    colours.append(FAILED_COLOUR if fail else FUNNEL_COLOUR)
            ax.add_collection(
                PatchCollection(boxes, facecolor=colours, edgecolor="none", alpha=0.25, zorder=3)
            )
            for m in live:
                nominal = funnels[plan.names[int(dec[m])]].nominal[:, :2] + anc[m, :2]
                ax.plot(*nominal.T, color=NOMINAL_COLOUR, lw=1.2, zorder=4)
    for path in paths:
        path = np.asarray(path, dtype=float)
        ax.plot(path[:, 0], path[:, 1], color=ROLLOUT_COLOUR, lw=0.9, zorder=5)
    ax.plot(*config.start[:2], marker="s", ms=4, color="k", zorder=6)
    if anchor is not None:
        ax.plot(anchor[0], anchor[1], marker="o", ms=5, color="k", mfc="none", zorder=6)
    ax.set_xlim(-inner - config.wall_thickness, inner + config.wall_thickness)
    ax.set_ylim(y_lo, y_hi)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m] (flight)")
    return ax


__all__ = ["CYLINDER_RGB", "ROLLOUT_DISTURBANCES", "ForestFunnelsEnv", "plot_field"]
