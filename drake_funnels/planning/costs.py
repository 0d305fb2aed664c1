"""The two costs of planned primitive sequences (paper Sec. IV-A, Remark 1), given a
scenario's failure tests.

Both are ``1 - k/K``: k counts the primitives executed before the first one that fails, K the
decisions. What *failing* means is the scenario's (``drake_funnels.scenarios.base``): a
:data:`FunnelTest` says whether a funnel placed at an anchor may fail in an environment, a
:data:`RolloutTest` whether a simulated motion fails. The drivers here run those tests along
the plan's decisions:

- :func:`cost_from_funnel_tests`: the funnel-sequence cost ``C(pi, E)``;
- :func:`cost_from_rollouts`: the rollout cost ``c(pi, E, w)`` of the batched twin along the
  stored decisions, chained (each primitive starts from the previous one's final state,
  expressed in the new primitive's local frame: minus the end displacement);
- :func:`cost_from_simulator`: the same rollout cost for one (policy, environment, signal)
  through Drake's ``Simulator`` (the reference for the twin).

A scenario whose rollout test fails only where its funnel test does (a rollout inside its
funnels) gets ``c <= C`` (Remark 1).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from drake_funnels.planning.plans import Plan
from drake_funnels.planning.rollout_model import RolloutModel, pad_pose, window
from drake_funnels.primitives.base import MotionPrimitive
from drake_funnels.rollouts.disturbances import PiecewiseConstantDisturbance
from drake_funnels.rollouts.simulator import ClosedLoopSimulator, IntegratorSettings

#: ``fails(env (R,), primitive (R,), anchor (R, 3), t0) -> (R,) bool``: whether funnel
#: ``primitive[r]`` placed at ``anchor[r]`` at time ``t0`` [s] may fail in environment
#: ``env[r]`` (the batch's index).
FunnelTest = Callable[[np.ndarray, np.ndarray, np.ndarray, float], np.ndarray]

#: ``fails(states (R, S+1, n), env (R,), t (S+1,)) -> (R,) bool``: whether each rollout's
#: world-frame states, sampled at the global times ``t`` [s], fail in environment ``env[r]``.
RolloutTest = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True, eq=False)
class CostResult:
    """Costs of planned sequences.

    Attributes:
        cost: ``1 - completed / K``, (P, N) for C, (P, N, D) for c.
        completed: k, primitives executed before the first failure (K if none fails).
        num_decisions: K.
        failed: completed.shape + (K,) whether each primitive fails on its own (whatever
            happened before it), from ``cost_from_funnel_tests(..., prune=False)``; else None.
    """

    cost: np.ndarray
    completed: np.ndarray
    num_decisions: int
    failed: np.ndarray | None = None


def check_plan(plan: Plan, num_environments: int, duration: float, max_decisions: int) -> None:
    """Raises unless ``plan`` is a ``Plan`` for ``num_environments`` environments, of
    primitives lasting ``duration`` [s], with at most ``max_decisions`` decisions."""
    if not isinstance(plan, Plan):
        raise ValueError(f"plan must be a Plan, got {type(plan).__name__}")
    if plan.num_environments != num_environments:
        raise ValueError(
            f"plan is for {plan.num_environments} environments, batch has {num_environments}"
        )
    if abs(plan.duration - duration) > 1e-12:
        raise ValueError(f"plan primitives last {plan.duration!r} s, the scenario's {duration!r} s")
    if plan.num_decisions > max_decisions:
        raise ValueError(
            f"plan has K = {plan.num_decisions} decisions, the scenario only {max_decisions}"
        )


def cost_from_funnel_tests(plan: Plan, fails: FunnelTest, prune: bool = True) -> CostResult:
    """``C(pi, E)`` for every sequence of ``plan`` (P x N, or P x N x D for an "actual" plan).

    Args:
        plan: the sequences.
        fails: the scenario's funnel test (:data:`FunnelTest`), for the plan's environments.
        prune: skip the primitives after a sequence's first failure (they cannot change C);
            with False every primitive is tested and ``failed`` is returned.

    Returns:
        cost and completed of shape ``plan.decisions.shape[:-1]``.
    """
    T, K, N = plan.duration, plan.num_decisions, plan.num_environments
    dec = plan.decisions
    lead = dec.shape[:-1]
    env = np.broadcast_to(np.arange(N).reshape((1, N) + (1,) * (dec.ndim - 3)), lead).reshape(-1)
    dec = dec.reshape(-1, K)
    anc = plan.anchors.reshape(-1, K, 3)
    completed = np.full(dec.shape[0], K, dtype=np.int64)
    failed = np.zeros(dec.shape, dtype=bool)
    for m in range(K):
        rows = np.flatnonzero(completed == K) if prune else np.arange(dec.shape[0])
        if rows.size == 0:
            break
        j = dec[rows, m]
        failed[rows[j < 0], m] = True  # nothing was composable: the sequence ends here
        live = rows[j >= 0]
        if live.size:
            failed[live, m] = fails(env[live], dec[live, m], anc[live, m], m * T)
        completed = np.where((completed == K) & failed[:, m], m, completed)
    completed = completed.reshape(lead)
    return CostResult(
        cost=1.0 - completed / K,
        completed=completed,
        num_decisions=K,
        failed=None if prune else failed.reshape(lead + (K,)),
    )


def _rows(plan: Plan, disturbance: PiecewiseConstantDisturbance, per_sequence: bool = False):
    """Flattened (p, n, d) rollouts: decisions (R, K), anchors (R, K, 3), env, signal index."""
    P, N, K = plan.num_policies, plan.num_environments, plan.num_decisions
    D = disturbance.num_rollouts
    if per_sequence:
        if plan.observe != "nominal":
            raise ValueError("per_sequence signals are for nominal plans")
        if D != P * N:
            raise ValueError(
                f"per_sequence needs one signal per (policy, environment) sequence, P * N = "
                f"{P * N}, got {D}"
            )
        dec = plan.decisions.reshape(-1, K)
        anc = plan.anchors.reshape(-1, K, 3)
        env = np.broadcast_to(np.arange(N)[None, :], (P, N)).reshape(-1)
        return dec, anc, env, np.arange(P * N)
    if plan.observe == "actual":
        ref = plan.disturbance
        same = (
            ref is not None
            and ref.breaks.shape == disturbance.breaks.shape
            and ref.values.shape == disturbance.values.shape
            and np.array_equal(ref.breaks, disturbance.breaks)
            and np.array_equal(ref.values, disturbance.values)
        )
        if not same:
            raise ValueError(
                'an observe="actual" plan can only be rolled out under the disturbance it was '
                "planned with"
            )
    dec = np.broadcast_to(plan.decisions_4d(), (P, N, D, K)).reshape(-1, K)
    anc = np.broadcast_to(plan.anchors_4d(), (P, N, D, K, 3)).reshape(-1, K, 3)
    env = np.broadcast_to(np.arange(N)[None, :, None], (P, N, D)).reshape(-1)
    sig = np.broadcast_to(np.arange(D), (P, N, D)).reshape(-1)
    return dec, anc, env, sig


def cost_from_rollouts(
    plan: Plan,
    rollouts: RolloutModel,
    disturbance: PiecewiseConstantDisturbance,
    fails: RolloutTest,
    chunk: int = 2048,
    per_sequence: bool = False,
) -> CostResult:
    """``c(pi, E, w)`` for every (policy, environment, signal): (P, N, D) (module docstring).

    Args:
        plan: the decisions (a nominal plan is rolled out under every signal; an "actual" plan
            only under the signals it was made with).
        rollouts: twin models of the plan's primitives.
        disturbance: D zero-order-hold signals on [0, K T] (global time), inside the box.
        fails: the scenario's rollout test (:data:`RolloutTest`).
        chunk: rollouts simulated at once (bounds memory: ``chunk * (T/step + 1) * n``
            floats).
        per_sequence: the signals are one per (policy, environment) sequence of a nominal plan
            (P * N of them, row ``p N + n``: e.g. adversarial signals made from each plan);
            the result is (P, N, 1).
    """
    if rollouts.names != plan.names:
        raise ValueError(f"rollouts are for primitives {rollouts.names}, plan for {plan.names}")
    dec, anc, env, sig = _rows(plan, disturbance, per_sequence)
    K, T = plan.num_decisions, plan.duration
    n = np.asarray(plan.initial_state).size
    disp = pad_pose(rollouts.end_displacements(), n)
    completed = np.full(len(dec), K, dtype=np.int64)
    for s in range(0, len(dec), chunk):
        rows = np.arange(s, min(s + chunk, len(dec)))
        x = np.broadcast_to(plan.initial_state, (len(rows), n)).copy()
        for m in range(K):
            live = completed[rows] == K
            j = dec[rows, m]
            completed[rows[live & (j < 0)]] = m
            live &= j >= 0
            if not np.any(live):
                break
            r = rows[live]
            signal = window(disturbance, m * T, T).select(sig[r])
            times, states = rollouts.simulate(j[live], x[live], signal)
            glob = states + pad_pose(anc[r, m], n)[:, None, :]
            fail = fails(glob, env[r], m * T + times)
            completed[r[fail]] = m
            x[live] = states[:, -1] - disp[j[live]]
    completed = completed.reshape(plan.num_policies, plan.num_environments, -1)
    return CostResult(cost=1.0 - completed / K, completed=completed, num_decisions=K)


def cost_from_simulator(
    plan: Plan,
    library: Sequence[MotionPrimitive],
    closed_loop: Callable[..., object],
    disturbance: PiecewiseConstantDisturbance,
    fails: RolloutTest,
    policy: int,
    environment: int,
    signal: int = 0,
    settings: IntegratorSettings | None = None,
    step: float = 1.0 / 256.0,
) -> tuple[int, np.ndarray]:
    """Reference for :func:`cost_from_rollouts` on one (policy, environment, signal): Drake's
    ``Simulator`` on each primitive's closed-loop Diagram ``closed_loop(primitive)``
    (reference from a ``TrajectorySource``), chained like the twin, sampled every ``step``,
    checked by the same rollout test.

    Returns:
        (completed k, world-frame states (K', S+1, n) of the K' primitives simulated).
    """
    dec4 = plan.decisions_4d()
    d_index = signal if dec4.shape[2] > 1 else 0
    decisions = dec4[policy, environment, d_index]
    anchors = plan.anchors_4d()[policy, environment, d_index]
    prims = {p.name: p for p in library}
    settings = settings if settings is not None else IntegratorSettings("runge_kutta3", step)
    sims: dict[int, ClosedLoopSimulator] = {}
    T, K = plan.duration, plan.num_decisions
    times = step * np.arange(int(round(T / step)) + 1)
    x = np.asarray(plan.initial_state, dtype=float).copy()
    one = disturbance.select([signal])
    out = []
    for m in range(K):
        j = int(decisions[m])
        if j < 0:
            return m, np.array(out)
        prim = prims[plan.names[j]]
        if j not in sims:
            sims[j] = ClosedLoopSimulator(closed_loop(prim), settings)
        states = sims[j].rollout(x, window(one, m * T, T), times, index=0)
        glob = states + pad_pose(anchors[m], states.shape[1])
        out.append(glob)
        if fails(glob[None], np.array([environment]), m * T + times)[0]:
            return m, np.array(out)
        x = states[-1].copy()
        x[:3] -= np.asarray(prim.end_displacement, dtype=float)[:3]
    return K, np.array(out)
