"""Receding-horizon execution of a primitive-scoring policy over a funnel library, in any
scenario (``drake_funnels.scenarios.base.Scenario``).

At each of K decisions (times ``t_m = m T``, T the primitive duration) the policy scores the
primitives from an observation and the planner executes the highest-scoring primitive among
those *composable* with the last one (paper Sec. IV-A): the library's composability matrix
says which funnels may follow which, and the first decision may use any funnel whose inlet
holds the initial state. The next primitive is anchored at the previous one's nominal end:
its local frame is the world frame translated by the anchor (a pose: x, y, theta for the car),
and the anchor advances by the executed primitive's ``end_displacement``.

Observations (``observe``), made by ``scenario.observe`` from a pose:

- ``"nominal"`` (the default): from the *planned nominal pose* at each decision time (the
  anchor). Decisions then do not depend on the disturbance, every rollout under every
  admissible disturbance follows the one stored decision sequence, and the funnel-sequence
  cost of that sequence bounds the rollout cost rigorously (Remark 1: ``c <= C``).
- ``"actual"`` (the paper's setting): from the disturbed state, simulated with the batched
  twin as the plan goes. Decisions then depend on the disturbance, one sequence per (policy,
  environment, disturbance); ``C`` of each sequence still bounds ``c`` of *that* disturbance,
  but a certificate on ``C`` computed without disturbance does not cover the sequences other
  disturbances produce: not rigorous.

Everything is vectorised over policies (P), environments (N) and disturbances (D). Frames: the
scenario's world frame (the highway's road frame: x along the road, y to the left, m; theta
rad); primitive-local frame = world frame minus the anchor.
"""

from __future__ import annotations

import numbers
from collections.abc import Callable, Sequence

import numpy as np

from drake_funnels.funnels.funnel import Funnel
from drake_funnels.funnels.sets import Box
from drake_funnels.planning.plans import Plan
from drake_funnels.planning.rollout_model import (
    RolloutModel,
    check_divides,
    end_displacements,
    pad_pose,
    start_state,
    window,
)
from drake_funnels.primitives.base import MotionPrimitive
from drake_funnels.rollouts.disturbances import PiecewiseConstantDisturbance
from drake_funnels.rollouts.twin import DEFAULT_STEP, check_positive_time
from drake_funnels.scenarios.base import EnvironmentBatch, Scenario

#: ``observe`` values accepted by :func:`plan`.
OBSERVE_MODES = ("nominal", "actual")

#: Scores for observations (N, d) shared by all policies, or (P, N, d): -> (P, N, J).
#: ``functools.partial(drake_funnels.learning.policy.scores, theta)`` is one.
PolicyScoresFn = Callable[[np.ndarray], np.ndarray]


class NominalBoxFunnels:
    """A funnel library of boxes around the nominals: on each interval of a ``step`` grid, the
    hull of the nominal state at its two ends +- ``half_width`` (local frame, every state
    component). **Not sound** unless the half widths are proven elsewhere: use it for
    stand-ins, and with zero half widths for the paper's nominal-trajectory baseline (planning
    "without funnels").

    Inlets are the boxes at t = 0 widened by ``inlet_slack`` so that every outlet (moved by
    its end displacement) composes; ``blocked`` lists (from, to) name pairs declared not
    composable. Interface as ``FunnelLibrary``: ``[name]``, ``names``, ``composable``.

    Args:
        half_width: one number for every state component, or one per component (n,).
    """

    def __init__(
        self,
        library: Sequence[MotionPrimitive],
        half_width=0.0,
        step: float = DEFAULT_STEP,
        blocked=(),
        inlet_slack: float = 1e-9,
    ):
        step = check_positive_time("NominalBoxFunnels.step", step)
        slack = _real("NominalBoxFunnels.inlet_slack", inlet_slack)
        if not (np.isfinite(slack) and slack >= 0):
            raise ValueError(
                "NominalBoxFunnels.inlet_slack must be finite and >= 0 (a negative slack "
                f"shrinks the inlets below the boxes), got {inlet_slack!r}"
            )
        n = np.asarray(library[0].nominal_state(0.0)).size
        hw = np.asarray(half_width, dtype=float)
        if hw.ndim == 0:
            hw = np.full(n, float(hw))
        if hw.shape != (n,) or not np.all(np.isfinite(hw)) or np.any(hw < 0):
            raise ValueError(
                f"half_width must be one or {n} finite numbers >= 0 (one per state component), "
                f"got {half_width!r}"
            )
        self.names = [p.name for p in library]
        self.blocked = {tuple(b) for b in blocked}
        disp = end_displacements(library)
        self._disp = {name: pad_pose(d, n) for name, d in zip(self.names, disp, strict=True)}
        self._funnels = {}
        for p in library:
            num = check_divides(step, p, "NominalBoxFunnels.step")
            t = step * np.arange(num + 1)
            nom = np.asarray(p.nominal_state(t))
            self._funnels[p.name] = Funnel(
                primitive=p.name,
                times=t,
                interval_lo=np.minimum(nom[:-1], nom[1:]) - hw,
                interval_hi=np.maximum(nom[:-1], nom[1:]) + hw,
                nominal=nom,
                inlet=Box(nom[0] - hw - slack, nom[0] + hw + slack),
                outlet=Box(nom[-1] - hw, nom[-1] + hw),
                method="nominal-box",
                soundness=f"none: nominal +- {hw.tolist()}, containment not proven",
                disturbance_bound=np.zeros(3),
            )

    def __getitem__(self, name: str) -> Funnel:
        return self._funnels[name]

    def composable(self, a: str, b: str) -> bool:
        """Whether funnel ``b`` may follow ``a``: a's outlet, moved by a's end displacement
        into b's frame, inside b's inlet."""
        if (a, b) in self.blocked:
            return False
        outlet = self._funnels[a].outlet.translate(-self._disp[a])
        return outlet.is_subset_of(self._funnels[b].inlet)


def _real(name: str, value) -> float:
    """``value`` as a float; a TypeError naming ``name`` unless it is one number."""
    if isinstance(value, str | bytes | bool | np.bool_) or np.ndim(value) != 0:
        raise TypeError(f"{name} must be a real number, got {value!r}")
    try:
        return float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a real number, got {value!r}") from None


def composability_matrix(funnels, names: Sequence[str]) -> np.ndarray:
    """(J, J) boolean M with M[j, k] = funnel k may follow funnel j (outlet of j inside the
    inlet of k), read from the library's ``composable(j, k)`` (by name; by index for a
    library that only takes indices)."""
    J = len(names)
    try:
        pairs = [[bool(funnels.composable(a, b)) for b in names] for a in names]
    except (KeyError, TypeError, IndexError):
        pairs = [[bool(funnels.composable(a, b)) for b in range(J)] for a in range(J)]
    return np.array(pairs, dtype=bool).reshape(J, J)


def initial_composability(funnels, names: Sequence[str], initial_state) -> np.ndarray:
    """(J,) whether each funnel's inlet holds ``initial_state`` (n,) (its local frame)."""
    x0 = np.asarray(initial_state, dtype=float)
    return np.array([bool(funnels[name].inlet.contains(x0)) for name in names])


def _check_scores(s, shape: tuple[int, ...], m: int) -> np.ndarray:
    s = np.asarray(s, dtype=float)
    if s.shape != shape:
        raise ValueError(
            f"policy_scores_fn returned shape {s.shape} at decision {m}, expected {shape} "
            "(policies, environments, primitives)"
        )
    if not np.all(np.isfinite(s)):
        bad = tuple(np.argwhere(~np.isfinite(s))[0])
        raise ValueError(f"policy_scores_fn returned a non-finite score {s[bad]} at index {bad}")
    return s


def _check_horizon(K, scenario: Scenario) -> int:
    """``K`` (default: the scenario's horizon) as an int; raises unless 1 <= K <= horizon."""
    if K is None:
        K = scenario.num_decisions
    if isinstance(K, bool) or not isinstance(K, numbers.Integral) or K < 1:
        raise ValueError(f"K must be an integer >= 1, got {K!r}")
    K = int(K)
    if K > scenario.num_decisions:
        raise ValueError(
            f"K = {K} decisions run past the scenario's horizon of {scenario.num_decisions} "
            "primitives"
        )
    return K


def _check_library(library: Sequence[MotionPrimitive], duration: float) -> np.ndarray:
    """The (J, 3) end displacements of ``library``; raises unless every primitive lasts
    ``duration`` [s] and ends with the heading it starts with."""
    for p in library:
        if abs(p.duration - duration) > 1e-12:
            raise ValueError(
                f"primitive {p.name!r} lasts {p.duration!r} s, the scenario's primitives "
                f"{duration!r} s"
            )
    disp = end_displacements(library)
    if np.any(disp[:, 2] != 0.0):
        raise ValueError(
            "anchoring by translation needs primitives that end with the heading they start "
            f"with; end_displacement headings are {disp[:, 2]}"
        )
    return disp


def _num_signals(observe: str, rollouts, disturbance, names: tuple[str, ...]) -> int:
    """D, the disturbance signals the plan branches over (1 for "nominal")."""
    if observe not in OBSERVE_MODES:
        raise ValueError(f"observe must be one of {OBSERVE_MODES}, got {observe!r}")
    if observe == "nominal":
        if disturbance is not None or rollouts is not None:
            raise ValueError('rollouts= and disturbance= are only used with observe="actual"')
        return 1
    if rollouts is None or disturbance is None:
        raise ValueError('observe="actual" needs rollouts= (a RolloutModel) and disturbance=')
    if rollouts.names != names:
        raise ValueError(f"rollouts are for primitives {rollouts.names}, library has {names}")
    return disturbance.num_rollouts


def _first_scores(policy_scores_fn: PolicyScoresFn, obs: np.ndarray, J: int) -> np.ndarray:
    """The scores (P, N, J) at the first decision, where every policy sees ``obs`` (N, d)."""
    num_env = obs.shape[0]
    scores = np.asarray(policy_scores_fn(obs), dtype=float)
    if scores.ndim != 3:
        raise ValueError(
            f"policy_scores_fn returned shape {scores.shape} at decision 0, expected "
            f"(P, N={num_env}, J={J})"
        )
    return _check_scores(scores, (scores.shape[0], num_env, J), 0)


def _later_scores(policy_scores_fn, scenario, batch, poses, t: float, m: int, J: int):
    """The scores (P, N, D, J) at decision m (time t [s]) from the poses (P, N, D, 3) of every
    (policy, environment, signal)."""
    P, N, D, _ = poses.shape
    if D == 1:
        obs = scenario.observe(batch, poses[:, :, 0], t)
        return _check_scores(policy_scores_fn(obs), (P, N, J), m)[:, :, None]
    obs = scenario.observe(batch, poses.transpose(0, 2, 1, 3).reshape(P * D, N, 3), t)
    flat = obs.reshape(P, D, N, -1).transpose(0, 2, 1, 3).reshape(P, N * D, -1)
    return _check_scores(policy_scores_fn(flat), (P, N * D, J), m).reshape(P, N, D, J)


def plan(
    policy_scores_fn: PolicyScoresFn,
    scenario: Scenario,
    batch: EnvironmentBatch,
    library: Sequence[MotionPrimitive],
    funnels,
    K: int | None = None,
    observe: str = "nominal",
    rollouts: RolloutModel | None = None,
    disturbance: PiecewiseConstantDisturbance | None = None,
    initial_state=None,
) -> Plan:
    """Runs the policies in every environment (module docstring).

    Args:
        policy_scores_fn: observations -> scores (``PolicyScoresFn``); it is called with
            (N, d) at the first decision (every policy sees the same) and (P, N, d) later; P
            is read from its first answer.
        scenario: observes, places the first primitive and sets the horizon.
        batch: N environments of ``scenario``.
        library: the primitives, in the policy's score order (e.g. ``car.primitive_library()``).
        funnels: a funnel library: ``funnels[name]`` (a ``Funnel``) and
            ``funnels.composable(name_j, name_k)``.
        K: number of decisions, 1 <= K <= ``scenario.num_decisions`` (default that).
        observe: "nominal" (default) or "actual".
        rollouts, disturbance: for "actual" only: the twin models and D signals on
            [0, K T] (global time).
        initial_state: (n,) state at t = 0 relative to the first anchor (default: the
            primitives' common nominal start, ``rollout_model.start_state``); must lie in the
            first funnel's inlet.
    """
    K = _check_horizon(K, scenario)
    prims = list(library)
    names = tuple(p.name for p in prims)
    J, T = len(names), scenario.decision_period
    disp = _check_library(prims, T)
    x_start = start_state(prims)
    n = x_start.size
    x_init = x_start if initial_state is None else np.asarray(initial_state, dtype=float)
    if x_init.shape != (n,) or not np.all(np.isfinite(x_init)):
        raise ValueError(
            f"initial_state must be {n} finite numbers (the robot's state), got {initial_state!r}"
        )
    D = _num_signals(observe, rollouts, disturbance, names)
    actual = observe == "actual"
    comp = composability_matrix(funnels, names)
    first = initial_composability(funnels, names, x_init)

    start = np.asarray(scenario.start_poses(batch), dtype=float)  # (N, 3)
    num_env = len(batch)
    obs = scenario.observe(batch, (start + x_init[:3] if actual else start)[None], 0.0)[0]
    s = _first_scores(policy_scores_fn, obs, J)
    P = s.shape[0]
    s = np.broadcast_to(s[:, :, None], (P, num_env, D, J))
    decisions = np.full((P, num_env, D, K), -1, dtype=np.int64)
    anchors = np.empty((P, num_env, D, K, 3))
    anchors[:, :, :, 0] = start[None, :, None]
    state = np.broadcast_to(x_init, (P, num_env, D, n)).copy() if actual else None
    decisions[..., 0] = _choose(s, np.broadcast_to(first, s.shape))
    for m in range(1, K):
        prev = decisions[..., m - 1]
        if actual:  # the state at decision m: decision m - 1 simulated
            state = _advance_actual(rollouts, prev, state, disturbance, (m - 1) * T, disp)
        step = np.where(prev[..., None] >= 0, disp[prev], 0.0)
        anchors[..., m, :] = anchors[..., m - 1, :] + step
        poses = anchors[..., m, :] + state[..., :3] if actual else anchors[..., m, :]
        s = _later_scores(policy_scores_fn, scenario, batch, poses, m * T, m, J)
        mask = np.where(prev[..., None] >= 0, comp[np.maximum(prev, 0)], False)
        decisions[..., m] = np.where(prev >= 0, _choose(s, mask), -1)

    if not actual:
        decisions, anchors = decisions[:, :, 0], anchors[:, :, 0]
    return Plan(
        decisions=decisions,
        anchors=anchors,
        names=names,
        duration=T,
        observe=observe,
        initial_state=x_init,
        disturbance=disturbance,
    )


def _choose(score: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Highest score among composable primitives (ties: lowest index); -1 if none."""
    idx = np.argmax(np.where(mask, score, -np.inf), axis=-1)
    return np.where(mask.any(axis=-1), idx, -1)


def _advance_actual(
    rollouts: RolloutModel,
    choice: np.ndarray,
    state: np.ndarray,
    disturbance: PiecewiseConstantDisturbance,
    t0: float,
    disp: np.ndarray,
) -> np.ndarray:
    """Simulates every live (p, n, d) over its chosen primitive; returns the end states in
    the next primitive's local frame (final state minus the end displacement)."""
    P, N, D = choice.shape
    n = state.shape[-1]
    flat_choice = choice.reshape(-1)
    flat_state = state.reshape(-1, n)
    d_index = np.broadcast_to(np.arange(D), (P, N, D)).reshape(-1)
    live = np.flatnonzero(flat_choice >= 0)
    out = flat_state.copy()
    if live.size:
        signal = window(disturbance, t0, rollouts.duration).select(d_index[live])
        _, states = rollouts.simulate(flat_choice[live], flat_state[live], signal)
        out[live] = states[:, -1] - pad_pose(disp[flat_choice[live]], n)
    return out.reshape(P, N, D, n)
