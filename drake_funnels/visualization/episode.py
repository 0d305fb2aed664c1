"""One planned primitive sequence in one environment, gathered in the world frame for drawing:
the funnels the certificate is about, the nominal path, and rollouts under disturbances.

    plan = planner.plan(scores, scenario, batch, library, funnels)
    w = {"uniform": disturbances.uniform_random(1, box, K * T, 0.5, rng)}
    ep = make_episode(scenario, batch, plan, funnels, w, environment=3)
    ep.funnel_failed          # (K',) which funnels the funnel-sequence cost C counts as failed
    ep.rollouts["uniform"]    # the Simulator's world-frame states under that signal, and k

Rollouts go through Drake's ``Simulator`` on the robot's closed-loop Diagrams
(``planning.costs.cost_from_simulator``, every planned primitive, chained, not stopped at a
failure); each rollout's completed count ``k`` (primitives before its first failure) is the
scenario's rollout cost on the batched twin, the ``c`` the evaluation measures.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from drake_funnels.learning.policy_costs import load_rollout_model
from drake_funnels.planning.costs import cost_from_simulator
from drake_funnels.planning.plans import Plan
from drake_funnels.planning.rollout_model import pad_pose
from drake_funnels.rollouts.disturbances import PiecewiseConstantDisturbance
from drake_funnels.rollouts.twin import DEFAULT_STEP
from drake_funnels.scenarios.base import EnvironmentBatch, Scenario


@dataclass(frozen=True, eq=False)
class Rollout:
    """A disturbed run of an episode's primitives (world frame).

    Attributes:
        states: (K', S+1, n) the Simulator's states, primitive by primitive.
        completed: k, primitives before the first failing one (the twin's rollout cost).
        disturbance: the signal (global time).
    """

    states: np.ndarray
    completed: int
    disturbance: PiecewiseConstantDisturbance


@dataclass(frozen=True, eq=False)
class Episode:
    """One (policy, environment) sequence of a nominal plan (module docstring).

    Attributes:
        scenario_name: the scenario (``Scenario.name``).
        environment: the environment's index in its batch; seed: its seed.
        names: (K',) the executed primitives (the plan's sequence up to its first -1).
        anchors: (K', 3) their anchors (world frame).
        duration: T, each primitive's duration [s]; primitive m starts at ``m T``.
        num_decisions: K (the cost's denominator).
        times: (S+1,) sample times within a primitive [s].
        nominal: (K', S+1, n) the nominal states (world frame).
        funnel_times: (I+1,) the funnels' grid within a primitive [s].
        funnel_lo, funnel_hi: (K', I, n_f) each interval's box (world frame).
        funnel_failed: (K',) whether C's test fails each funnel on its own.
        funnel_completed: C's k (primitives before the first failed funnel).
        rollouts: label -> :class:`Rollout`.
    """

    scenario_name: str
    environment: int
    seed: int
    names: tuple[str, ...]
    anchors: np.ndarray
    duration: float
    num_decisions: int
    times: np.ndarray
    nominal: np.ndarray
    funnel_times: np.ndarray
    funnel_lo: np.ndarray
    funnel_hi: np.ndarray
    funnel_failed: np.ndarray
    funnel_completed: int
    rollouts: dict[str, Rollout] = field(default_factory=dict)

    @property
    def num_primitives(self) -> int:
        """K', the primitives executed."""
        return len(self.names)

    @property
    def funnel_cost(self) -> float:
        """C = 1 - k / K."""
        return 1.0 - self.funnel_completed / self.num_decisions

    def rollout_cost(self, label: str) -> float:
        """c = 1 - k / K of rollout ``label``."""
        return 1.0 - self.rollouts[label].completed / self.num_decisions

    def drawing_rollout(self, scenario_name: str, batch: EnvironmentBatch, rollout: str | None):
        """What a drawing of ``scenario_name`` draws the body along: ``rollout``, default the
        first rollout, else None (the nominal); raises unless this episode is of that
        scenario, of ``batch`` (:meth:`check_batch`), and has ``rollout``."""
        if self.scenario_name != scenario_name:
            raise ValueError(
                f"a {scenario_name} drawing needs a {scenario_name} episode, got "
                f"{self.scenario_name!r}"
            )
        self.check_batch(batch)
        if rollout is None:
            return next(iter(self.rollouts), None)
        if rollout not in self.rollouts:
            raise ValueError(f"no rollout {rollout!r}; the episode has {sorted(self.rollouts)}")
        return rollout

    def check_batch(self, batch: EnvironmentBatch) -> None:
        """Raises unless ``batch``'s environment ``environment`` is this episode's (its seed)."""
        env = self.environment
        if env >= len(batch) or int(batch.seeds[env]) != self.seed:
            held = int(batch.seeds[env]) if env < len(batch) else "none"
            raise ValueError(
                f"the episode is of seed {self.seed} at batch index {env}; the batch has seed "
                f"{held} there: draw it with the batch it was made from"
            )

    def global_times(self) -> np.ndarray:
        """(K' S + 1,) the global times [s] of :meth:`path`'s samples."""
        t = self.duration * np.arange(self.num_primitives)[:, None] + self.times
        return np.concatenate([t[:1, 0], t[:, 1:].reshape(-1)])

    def path(self, label: str | None = None) -> np.ndarray:
        """(K' S + 1, n) the nominal's (``label`` None) or a rollout's states, primitive after
        primitive (each primitive's first sample is the previous one's last: kept once)."""
        states = self.nominal if label is None else self.rollouts[label].states
        return np.concatenate([states[:1, 0], states[:, 1:].reshape(-1, states.shape[-1])])


def _one_sequence(plan: Plan, policy: int, environment: int) -> Plan:
    """The plan of one policy in every environment (P = 1)."""
    return Plan(
        decisions=plan.decisions[policy : policy + 1],
        anchors=plan.anchors[policy : policy + 1],
        names=plan.names,
        duration=plan.duration,
        observe=plan.observe,
        initial_state=plan.initial_state,
    )


def make_episode(
    scenario: Scenario,
    batch: EnvironmentBatch,
    plan: Plan,
    funnels,
    disturbances: Mapping[str, PiecewiseConstantDisturbance] | None = None,
    *,
    policy: int = 0,
    environment: int = 0,
) -> Episode:
    """The episode of ``plan``'s policy ``policy`` in ``batch``'s environment ``environment``.

    Args:
        scenario, batch, plan, funnels: as planned (``planner.plan``; a nominal plan).
        disturbances: label -> one signal on [0, K T] (global time) to roll out under.
    """
    if plan.observe != "nominal":
        raise ValueError('an episode is drawn from an observe="nominal" plan (one sequence)')
    for name, value, size in (
        ("policy", policy, plan.num_policies),
        ("environment", environment, plan.num_environments),
    ):
        if not (isinstance(value, int | np.integer) and 0 <= value < size):
            raise ValueError(f"{name} must be an index in [0, {size}), got {value!r}")
    disturbances = dict(disturbances or {})
    for label, w in disturbances.items():
        if w.num_rollouts != 1:
            raise ValueError(f"disturbance {label!r} must be one signal, got {w.num_rollouts}")
    one = _one_sequence(plan, policy, environment)
    decisions = one.decisions[0, environment]
    executed = int(np.argmax(decisions < 0)) if np.any(decisions < 0) else len(decisions)
    if executed == 0:
        raise ValueError(
            f"environment {environment}: no primitive was composable at the first decision "
            "(the plan executes none); there is nothing to draw"
        )
    names = tuple(plan.names[j] for j in decisions[:executed])
    anchors = one.anchors[0, environment, :executed]
    funnel = scenario.funnel_sequence_cost(one, batch, funnels, prune=False)

    robot = scenario.robot
    library = {p.name: p for p in robot.primitive_library()}
    step = getattr(robot, "TWIN_STEP", DEFAULT_STEP)
    times = step * np.arange(int(round(plan.duration / step)) + 1)
    n = np.asarray(plan.initial_state).size
    nominal = np.stack(
        [
            np.asarray(library[name].nominal_state(times), dtype=float) + pad_pose(a, n)
            for name, a in zip(names, anchors, strict=True)
        ]
    )
    first = funnels[plan.names[0]]
    offsets = [pad_pose(a, first.num_states) for a in anchors]
    lo = [funnels[nm].interval_lo + o for nm, o in zip(names, offsets, strict=True)]
    hi = [funnels[nm].interval_hi + o for nm, o in zip(names, offsets, strict=True)]

    rollouts = {}
    if disturbances:
        model = load_rollout_model(robot)
        for label, w in disturbances.items():
            never = lambda states, env, t: np.zeros(len(states), dtype=bool)  # noqa: E731
            _, states = cost_from_simulator(
                one, list(library.values()), robot.closed_loop, w, never, 0, environment, 0,
                step=step,
            )  # fmt: skip
            c = scenario.rollout_cost(one, batch, model, w)
            rollouts[label] = Rollout(
                states=states, completed=int(c.completed[0, environment, 0]), disturbance=w
            )
    return Episode(
        scenario_name=scenario.name,
        environment=int(environment),
        seed=int(batch.seeds[environment]),
        names=names,
        anchors=anchors,
        duration=float(plan.duration),
        num_decisions=plan.num_decisions,
        times=times,
        nominal=nominal,
        funnel_times=np.asarray(first.times, dtype=float),
        funnel_lo=np.stack(lo),
        funnel_hi=np.stack(hi),
        funnel_failed=funnel.failed[0, environment, :executed].copy(),
        funnel_completed=int(funnel.completed[0, environment]),
        rollouts=rollouts,
    )
