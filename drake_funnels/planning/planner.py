"""Receding-horizon execution of a primitive-scoring policy over a funnel library.

At each of K decisions (times ``t_m = m T``, T the primitive duration) the policy scores the
primitives from an observation and the planner executes the highest-scoring primitive among
those *composable* with the last one (paper Sec. IV-A): the library's composability matrix
says which funnels may follow which, and the first decision may use any funnel whose inlet
holds the initial state. The next primitive is anchored at the previous one's nominal end:
its local frame is the road frame translated by the anchor (x, y, theta), and the anchor
advances by the executed primitive's ``end_displacement``.

Observations (``observe``):

- ``"nominal"`` (the default): the sensed vehicle positions relative to the ego's *planned
  nominal pose* at each decision time (the anchor). Decisions then do not depend on the
  disturbance, every rollout under every admissible disturbance follows the one stored
  decision sequence, and the funnel-sequence cost of that sequence bounds the rollout cost
  rigorously (Remark 1: ``c <= C``).
- ``"actual"`` (the paper's setting): relative to the ego's disturbed state, simulated with
  the batched twin as the plan goes. Decisions then depend on the disturbance, one sequence
  per (policy, environment, disturbance); ``C`` of each sequence still bounds ``c`` of *that*
  disturbance, but a certificate on ``C`` computed without disturbance does not cover the
  sequences other disturbances produce: not rigorous.

Everything is vectorised over policies (P), environments (N) and disturbances (D). Frames:
road frame of ``drake_funnels.scenarios.highway`` (x along the road, y to the left, m; theta
rad); primitive-local frame = road frame minus the anchor.
"""

from __future__ import annotations

import numbers
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from drake_funnels.funnels.funnel import Funnel
from drake_funnels.funnels.sets import Box
from drake_funnels.primitives.base import MotionPrimitive
from drake_funnels.rollouts.disturbances import PiecewiseConstantDisturbance
from drake_funnels.rollouts.twin import DEFAULT_STEP, check_positive_time, simulate_batch
from drake_funnels.scenarios.highway import HighwayBatch
from drake_funnels.scenarios.observations import nearest_vehicle_observation
from drake_funnels.systems.symbolic_dynamics import ClosedLoopDynamics

#: ``observe`` values accepted by :func:`plan`.
OBSERVE_MODES = ("nominal", "actual")

#: Scores for observations (N, d) shared by all policies, or (P, N, d): -> (P, N, J).
#: ``functools.partial(drake_funnels.learning.policy.scores, theta)`` is one.
PolicyScoresFn = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True, eq=False)
class Plan:
    """Primitive sequences chosen by P policies in N environments.

    Attributes:
        decisions: (P, N, K) primitive index per decision (library order), or
            (P, N, D, K) for ``observe="actual"`` (one sequence per disturbance signal).
            -1 where no primitive was composable (then also at every later decision).
        anchors: decisions.shape + (3,): road-frame pose (x [m], y [m], theta [rad]) of the
            local frame of each executed primitive (its nominal start). After a -1 the anchor
            stays put.
        names: primitive names, index j of ``decisions`` is ``names[j]``.
        duration: T, duration of every primitive [s]; decision m happens at ``m T``.
        observe: "nominal" or "actual".
        initial_state: (3,) state at t = 0 in the first primitive's local frame.
        disturbance: the signals an "actual" plan was made under (None for "nominal").
    """

    decisions: np.ndarray
    anchors: np.ndarray
    names: tuple[str, ...]
    duration: float
    observe: str = "nominal"
    initial_state: np.ndarray = field(default_factory=lambda: np.zeros(3))
    disturbance: PiecewiseConstantDisturbance | None = None

    @property
    def num_policies(self) -> int:
        return self.decisions.shape[0]

    @property
    def num_environments(self) -> int:
        return self.decisions.shape[1]

    @property
    def num_decisions(self) -> int:
        """K."""
        return self.decisions.shape[-1]

    @property
    def decision_times(self) -> np.ndarray:
        """(K,) times of the decisions [s]."""
        return self.duration * np.arange(self.num_decisions)

    def decisions_4d(self) -> np.ndarray:
        """decisions as (P, N, D', K), D' = 1 for a nominal plan."""
        return self.decisions if self.decisions.ndim == 4 else self.decisions[:, :, None]

    def anchors_4d(self) -> np.ndarray:
        """anchors as (P, N, D', K, 3)."""
        return self.anchors if self.anchors.ndim == 5 else self.anchors[:, :, None]


@dataclass(frozen=True, eq=False)
class RolloutModel:
    """What simulating a primitive sequence needs: per primitive (library order) its
    ``MotionPrimitive`` (reference, duration, end displacement) and the symbolic closed loop
    in reference-as-input form (ports "w", "x", "r") for the batched twin.

    Attributes:
        primitives: J primitives.
        dynamics: J ``ClosedLoopDynamics``.
        step: twin step [s] (fixed-step RK3, as Drake's ``runge_kutta3``).
    """

    primitives: tuple[MotionPrimitive, ...]
    dynamics: tuple[ClosedLoopDynamics, ...]
    step: float = DEFAULT_STEP

    def __post_init__(self):
        if len(self.primitives) != len(self.dynamics) or not self.primitives:
            raise ValueError(
                f"RolloutModel needs one dynamics per primitive, got {len(self.primitives)} "
                f"primitives and {len(self.dynamics)} dynamics"
            )
        durations = {p.duration for p in self.primitives}
        if len(durations) != 1:
            raise ValueError(f"all primitives must last equally long, got {sorted(durations)}")
        step = check_positive_time("RolloutModel.step", self.step)
        _check_divides(step, self.primitives[0], "RolloutModel.step")
        object.__setattr__(self, "step", step)

    @classmethod
    def build(
        cls, library: Sequence[MotionPrimitive], closed_loop=None, step: float = DEFAULT_STEP
    ) -> RolloutModel:
        """From a primitive library and ``closed_loop(primitive, reference_as_input=True)``
        (default ``drake_funnels.robots.car.closed_loop``). Extracting the symbolic form takes ~1 s
        per primitive (symbolic form and lambdify): build once."""
        if closed_loop is None:
            from drake_funnels.robots import car

            closed_loop = car.closed_loop
        prims = tuple(library)
        dyn = tuple(
            ClosedLoopDynamics.from_diagram(closed_loop(p, reference_as_input=True)) for p in prims
        )
        for d in dyn:
            d.numpy_function()  # lambdify now (~1 s each), not inside the first rollout
        return cls(prims, dyn, step)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.primitives)

    @property
    def duration(self) -> float:
        return self.primitives[0].duration

    def end_displacements(self) -> np.ndarray:
        """(J, 3) nominal end minus nominal start of each primitive, local frame."""
        return _end_displacements(self.primitives)

    def simulate(
        self,
        decision: np.ndarray,
        x0: np.ndarray,
        disturbance: PiecewiseConstantDisturbance,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Simulates R rollouts of one primitive each, grouped by primitive.

        Args:
            decision: (R,) primitive index of each rollout (>= 0).
            x0: (R, n) initial states, each in its primitive's local frame.
            disturbance: R signals on [0, duration] (local time).

        Returns:
            (times (T+1,) local [s], states (R, T+1, n) local frame).
        """
        decision = np.asarray(decision)
        x0 = np.asarray(x0, dtype=float)
        if disturbance.num_rollouts != len(decision):
            raise ValueError(
                f"need one disturbance signal per rollout ({len(decision)}), got "
                f"{disturbance.num_rollouts}"
            )
        num_steps = int(round(self.duration / self.step))
        states = np.empty((len(decision), num_steps + 1, x0.shape[1]))
        times = None
        for j, (prim, dyn) in enumerate(zip(self.primitives, self.dynamics, strict=True)):
            rows = np.flatnonzero(decision == j)
            if rows.size == 0:
                continue
            out = simulate_batch(
                dyn, prim.reference, x0[rows], disturbance.select(rows), prim.duration, self.step
            )
            states[rows] = out.states
            times = out.times
        if times is None:
            times = self.step * np.arange(num_steps + 1)
        return times, states


class NominalBoxFunnels:
    """A funnel library of boxes around the nominals: on each interval of a ``step`` grid, the
    hull of the nominal state at its two ends +- ``half_width`` (local frame). **Not sound**
    unless the half widths are proven elsewhere: use it for stand-ins, and with zero half
    widths for the paper's nominal-trajectory baseline (planning "without funnels").

    Inlets are the boxes at t = 0 widened by ``inlet_slack`` so that every outlet (moved by
    its end displacement) composes; ``blocked`` lists (from, to) name pairs declared not
    composable. Interface as ``FunnelLibrary``: ``[name]``, ``names``, ``composable``.
    """

    def __init__(
        self,
        library: Sequence[MotionPrimitive],
        half_width=(0.0, 0.0, 0.0),
        step: float = DEFAULT_STEP,
        blocked=(),
        inlet_slack: float = 1e-9,
    ):
        hw = np.asarray(half_width, dtype=float)
        if hw.shape != (3,) or not np.all(np.isfinite(hw)) or np.any(hw < 0):
            raise ValueError(f"half_width must be 3 finite numbers >= 0, got {half_width!r}")
        step = check_positive_time("NominalBoxFunnels.step", step)
        slack = _real("NominalBoxFunnels.inlet_slack", inlet_slack)
        if not (np.isfinite(slack) and slack >= 0):
            raise ValueError(
                "NominalBoxFunnels.inlet_slack must be finite and >= 0 (a negative slack "
                f"shrinks the inlets below the boxes), got {inlet_slack!r}"
            )
        self.names = [p.name for p in library]
        self.blocked = {tuple(b) for b in blocked}
        self._disp = dict(zip(self.names, _end_displacements(library), strict=True))
        self._funnels = {}
        for p in library:
            num = _check_divides(step, p, "NominalBoxFunnels.step")
            t = step * np.arange(num + 1)
            nom = np.asarray(p.nominal_state(t))[:, :3]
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


def _check_divides(step: float, primitive: MotionPrimitive, name: str) -> int:
    """The number of steps in ``primitive``'s duration; a ValueError unless it is whole."""
    num = int(round(primitive.duration / step))
    if num < 1 or abs(num * step - primitive.duration) > 1e-12:
        raise ValueError(
            f"{name} = {step!r} s must divide the duration {primitive.duration!r} s of "
            f"primitive {primitive.name!r}"
        )
    return num


def _end_displacements(primitives) -> np.ndarray:
    out = []
    for p in primitives:
        d = np.asarray(p.end_displacement, dtype=float).reshape(-1)
        if d.size < 3 or not np.all(np.isfinite(d)):
            raise ValueError(f"primitive {p.name!r} end_displacement must be finite (x, y, theta)")
        out.append(d[:3])
    return np.stack(out)


def window(
    disturbance: PiecewiseConstantDisturbance, t0: float, duration: float
) -> PiecewiseConstantDisturbance:
    """The signals on [t0, t0 + duration], shifted to start at local time 0 (values and
    switch times unchanged; past the last break the last value holds, as in ``disturbance``)."""
    b = disturbance.breaks
    first = disturbance.segment(t0)
    inner = b[(b > t0) & (b < t0 + duration)]
    breaks = np.concatenate([[0.0], inner - t0, [duration]])
    values = disturbance.values[:, first : first + len(breaks) - 1]
    if values.shape[1] < len(breaks) - 1:  # the signal ended: hold its last value
        pad = len(breaks) - 1 - values.shape[1]
        values = np.concatenate([values, np.repeat(values[:, -1:], pad, axis=1)], axis=1)
    return PiecewiseConstantDisturbance(breaks, values)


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
    """(J,) whether each funnel's inlet holds ``initial_state`` (its local frame)."""
    x0 = np.asarray(initial_state, dtype=float)
    return np.array([bool(funnels[name].inlet.contains(x0)) for name in names])


def observe_vehicles(batch: HighwayBatch, ego_xy: np.ndarray, t: float) -> np.ndarray:
    """Observations (P, N, 2 m) of the vehicles at time t [s] from ego centres (P, N, 2) [m]
    (road frame); see ``nearest_vehicle_observation``."""
    ego_xy = np.asarray(ego_xy, dtype=float)
    if ego_xy.ndim != 3 or ego_xy.shape[1] != len(batch) or ego_xy.shape[2] != 2:
        raise ValueError(f"ego_xy must have shape (P, N={len(batch)}, 2), got {ego_xy.shape}")
    if not np.all(np.isfinite(ego_xy)):
        bad = np.argwhere(~np.isfinite(ego_xy))[0]
        raise ValueError(
            f"non-finite ego position {ego_xy[tuple(bad[:2])]} (policy {bad[0]}, environment "
            f"{bad[1]}) at t = {t} s: cannot observe"
        )
    obs = nearest_vehicle_observation(np.swapaxes(ego_xy, 0, 1), batch.vehicle_xy(t), batch.config)
    return np.swapaxes(obs, 0, 1)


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


def plan(
    policy_scores_fn: PolicyScoresFn,
    batch: HighwayBatch,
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
        batch: N environments.
        library: the primitives, in the policy's score order (e.g. ``car.primitive_library()``).
        funnels: a funnel library: ``funnels[name]`` (a ``Funnel``) and
            ``funnels.composable(name_j, name_k)``.
        K: number of decisions, 1 <= K <= ``batch.config.num_primitives`` (default that).
        observe: "nominal" (default) or "actual".
        rollouts, disturbance: for "actual" only: the twin models and D signals on
            [0, K T] (global time).
        initial_state: (3,) ego state at t = 0 relative to its start pose (default zeros:
            the nominal start); must lie in the first funnel's inlet.
    """
    config = batch.config
    if K is None:
        K = config.num_primitives
    if isinstance(K, bool) or not isinstance(K, numbers.Integral) or K < 1:
        raise ValueError(f"K must be an integer >= 1, got {K!r}")
    K = int(K)
    if K > config.num_primitives:
        raise ValueError(
            f"K = {K} decisions run past the scenario's horizon of {config.num_primitives} "
            "primitives"
        )
    if observe not in OBSERVE_MODES:
        raise ValueError(f"observe must be one of {OBSERVE_MODES}, got {observe!r}")
    prims = list(library)
    names = tuple(p.name for p in prims)
    for p in prims:
        if abs(p.duration - config.primitive_duration) > 1e-12:
            raise ValueError(
                f"primitive {p.name!r} lasts {p.duration!r} s, the scenario's primitives "
                f"{config.primitive_duration!r} s"
            )
    T = config.primitive_duration
    disp = _end_displacements(prims)
    if np.any(disp[:, 2] != 0.0):
        raise ValueError(
            "anchoring by translation needs primitives that end with the heading they start "
            f"with; end_displacement headings are {disp[:, 2]}"
        )
    x_init = np.zeros(3) if initial_state is None else np.asarray(initial_state, dtype=float)
    if x_init.shape != (3,) or not np.all(np.isfinite(x_init)):
        raise ValueError(f"initial_state must be 3 finite numbers, got {initial_state!r}")
    comp = composability_matrix(funnels, names)
    first = initial_composability(funnels, names, x_init)

    num_env = len(batch)
    if observe == "actual":
        if rollouts is None or disturbance is None:
            raise ValueError('observe="actual" needs rollouts= (a RolloutModel) and disturbance=')
        if rollouts.names != names:
            raise ValueError(f"rollouts are for primitives {rollouts.names}, library has {names}")
        D = disturbance.num_rollouts
    else:
        if disturbance is not None or rollouts is not None:
            raise ValueError('rollouts= and disturbance= are only used with observe="actual"')
        D = 1

    start = np.stack([np.zeros(num_env), batch.ego_start_xy[:, 1], np.zeros(num_env)], -1)
    P = None
    decisions = anchors = None
    state = None  # actual mode: (P, N, D, 3) local state in the current primitive's frame
    for m in range(K):
        t = m * T
        if m == 0:
            pose_xy = start[:, :2] + x_init[:2] if observe == "actual" else start[:, :2]
            obs = observe_vehicles(batch, pose_xy[None], t)[0]
            scores0 = np.asarray(policy_scores_fn(obs), dtype=float)
            if scores0.ndim != 3:
                raise ValueError(
                    f"policy_scores_fn returned shape {scores0.shape} at decision 0, expected "
                    f"(P, N={num_env}, J={len(names)})"
                )
            P = scores0.shape[0]
            s = _check_scores(scores0, (P, num_env, len(names)), 0)
            s = np.broadcast_to(s[:, :, None], (P, num_env, D, len(names)))
            decisions = np.full((P, num_env, D, K), -1, dtype=np.int64)
            anchors = np.empty((P, num_env, D, K, 3))
            anchors[:, :, :, 0] = start[None, :, None]
            mask = np.broadcast_to(first, s.shape)
            if observe == "actual":
                state = np.broadcast_to(x_init, (P, num_env, D, 3)).copy()
        else:
            anchors[..., m, :] = anchors[..., m - 1, :] + np.where(
                decisions[..., m - 1, None] >= 0, disp[decisions[..., m - 1]], 0.0
            )
            if observe == "actual":
                ego_xy = (anchors[..., m, :2] + state[..., :2]).transpose(0, 2, 1, 3)
                obs = observe_vehicles(batch, ego_xy.reshape(P * D, num_env, 2), t)
                obs = obs.reshape(P, D, num_env, -1).transpose(0, 2, 1, 3)
                flat = obs.reshape(P, num_env * D, -1)
                s = _check_scores(policy_scores_fn(flat), (P, num_env * D, len(names)), m)
                s = s.reshape(P, num_env, D, len(names))
            else:
                obs = observe_vehicles(batch, anchors[:, :, 0, m, :2], t)
                s = _check_scores(policy_scores_fn(obs), (P, num_env, len(names)), m)[:, :, None]
            prev = decisions[..., m - 1]
            mask = np.where(prev[..., None] >= 0, comp[np.maximum(prev, 0)], False)
        choice = _choose(s, mask)
        if m > 0:
            choice = np.where(decisions[..., m - 1] >= 0, choice, -1)
        decisions[..., m] = choice
        if observe == "actual":
            state = _advance_actual(rollouts, choice, state, disturbance, t, disp)

    if observe == "nominal":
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
    flat_choice = choice.reshape(-1)
    flat_state = state.reshape(-1, 3)
    d_index = np.broadcast_to(np.arange(D), (P, N, D)).reshape(-1)
    live = np.flatnonzero(flat_choice >= 0)
    out = flat_state.copy()
    if live.size:
        signal = window(disturbance, t0, rollouts.duration).select(d_index[live])
        _, states = rollouts.simulate(flat_choice[live], flat_state[live], signal)
        out[live] = states[:, -1] - disp[flat_choice[live]]
    return out.reshape(P, N, D, 3)
