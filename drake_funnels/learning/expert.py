"""A hindsight expert over a scenario's decision lattice, and behaviour cloning of it into a
policy.

Why: ES from Veer et al.'s initialisation (``mu = 0``, ``sigma = 2``) finds the "always keep
the lane" policy within a few dozen iterations and stays there (measured: docs/results.md,
'How the prior is trained'): keep is a wide plateau of the cost (once its score dominates, no
perturbation changes a decision, so the ES gradient vanishes), while a policy that changes
lanes when blocked lies behind random lane changes that are worse than keeping. The prior may
be trained by any method that sees only the prior's environments S_hat, so the pipeline starts
ES from a policy cloned from an expert that knows the future of each S_hat environment:

- :func:`lattice_failures`: with ``observe="nominal"`` every decision is made at an anchor of
  the scenario's ``DecisionLattice`` (the highway: a lane centre at a fixed station), so the
  planner can only ever reach its ``K x L`` decision states. For each of them and each
  primitive, whether the primitive's *funnel* fails there is one call of
  ``scenario.funnel_sequence_cost``.
- :func:`hindsight_values`: dynamic programming over those states gives, per environment, the
  most primitives any composable sequence completes (the hindsight optimum of ``1 - k/K``) and
  the set of optimal primitives in every state.
- :func:`expert_dataset` + :func:`behaviour_clone`: the observation of every decision state
  labelled with its optimal set; the policy network is fitted by maximising the probability its
  softmax puts on the optimal set (torch, Adam). Since the planner visits only these states, the
  clone never leaves the training distribution; what it cannot learn is the environment's
  future.

The expert and the clone use S_hat only (the caller passes the prior's seeds); the bound's
environments S are never touched, so the PAC-Bayes bound stays valid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tqdm.auto import tqdm

from drake_funnels.learning import policy
from drake_funnels.learning.policy_costs import PolicyCostEvaluator
from drake_funnels.planning import planner
from drake_funnels.planning.plans import Plan
from drake_funnels.planning.rollout_model import start_state
from drake_funnels.scenarios.base import DecisionLattice, EnvironmentBatch


def reachable_states(lattice: DecisionLattice) -> np.ndarray:
    """(N, K, L) whether decision state (m, l) can be reached from each environment's start
    slot by some sequence of shifts (composability not considered: a superset)."""
    K, L = lattice.num_decisions, lattice.num_slots
    N = lattice.start_slots.size
    out = np.zeros((N, K, L), dtype=bool)
    out[np.arange(N), 0, lattice.start_slots] = True
    for m in range(1, K):
        for dl in np.unique(lattice.shifts):
            src = slice(max(0, -dl), min(L, L - dl))
            dst = slice(max(0, dl), min(L, L + dl))
            out[:, m, dst] |= out[:, m - 1, src]
    return out


def lattice_failures(
    evaluator: PolicyCostEvaluator,
    batch: EnvironmentBatch,
    lattice: DecisionLattice,
    states: np.ndarray | None = None,
) -> np.ndarray:
    """(N, K, L, J) whether primitive j, anchored in slot l at decision m, fails in each
    environment (its funnel, exactly as ``scenario.funnel_sequence_cost`` scores it).

    ``states`` (N, K, L): test only these decision states (e.g. :func:`reachable_states`);
    every primitive counts as failing in the others."""
    K, L = lattice.num_decisions, lattice.num_slots
    J, N = len(evaluator.names), len(batch)
    decisions = np.broadcast_to(np.arange(J)[None, :, None, None], (L, J, N, K))
    if states is not None:
        keep = np.asarray(states, dtype=bool).transpose(2, 0, 1)[:, None]  # (L, 1, N, K)
        decisions = np.where(keep, decisions, -1)
    plan = Plan(
        decisions=np.ascontiguousarray(decisions.reshape(L * J, N, K)),
        anchors=np.broadcast_to(
            lattice.anchors.transpose(1, 0, 2)[:, None, None], (L, J, N, K, 3)
        ).reshape(L * J, N, K, 3),
        names=evaluator.names,
        duration=evaluator.scenario.decision_period,
    )
    cost = evaluator.scenario.funnel_sequence_cost(plan, batch, evaluator.funnels, prune=False)
    return cost.failed.reshape(L, J, N, K).transpose(2, 3, 0, 1)


def optimal_path_states(q: np.ndarray, shifts: np.ndarray, start_slots: np.ndarray) -> np.ndarray:
    """(N, K, L) the decision states some optimal sequence passes through (from the start slot,
    choosing at each state a primitive of the best value)."""
    N, K, L, J, _ = q.shape
    on = np.zeros((N, K, L), dtype=bool)
    on[np.arange(N), 0, start_slots] = True
    for m in range(K - 1):
        qm = q[:, m].max(axis=2)  # (N, L, J): best over the previous primitive
        best = qm >= np.maximum(qm.max(axis=-1, keepdims=True), 0.0)
        go = best & (qm > 0) & on[:, m, :, None]
        for j, dl in enumerate(shifts):
            src = slice(max(0, -dl), min(L, L - dl))
            dst = slice(max(0, dl), min(L, L + dl))
            on[:, m + 1, dst] |= go[:, src, j]
    return on


def hindsight_values(
    failures: np.ndarray, shifts: np.ndarray, composable: np.ndarray, first: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Dynamic programming over decision states.

    Args:
        failures: (N, K, L, J) from :func:`lattice_failures`.
        shifts: (J,) slots each primitive moves (``DecisionLattice.shifts``).
        composable: (J, J) ``composable[i, j]``: j may follow i.
        first: (J,) primitives allowed at the first decision.

    Returns:
        ``best`` (N, L): most primitives completed from each start slot, and ``q`` (N, K, L, J,
        J): primitives completed by choosing j (last index) in state (m, l) after primitive i
        (second to last; at m = 0 only ``first`` matters), -1 where j may not be chosen.
    """
    N, K, L, J = failures.shape
    value = np.zeros((N, L, J))  # value[n, l, i]: from the next state, having just run i
    q = np.empty((N, K, L, J, J))
    for m in range(K - 1, -1, -1):
        cont = np.zeros((N, L, J))
        for j, dl in enumerate(shifts):
            target = np.arange(L) + dl
            inside = (target >= 0) & (target < L)
            cont[:, inside, j] = value[:, target[inside], j]
        gain = np.where(failures[:, m], 0.0, 1.0 + cont)  # (N, L, J)
        allowed = composable if m else np.broadcast_to(first, (J, J))
        q[:, m] = np.where(allowed, gain[:, :, None, :], -1.0)
        value = q[:, m].max(axis=-1)
    best = q[:, 0, :, 0, :].max(axis=-1)
    return best, q


def expert_dataset(
    evaluator: PolicyCostEvaluator,
    env_seeds,
    K: int,
    lattice_states: str = "all",
    max_states_per_decision: int | None = None,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """Observations of decision states of ``env_seeds`` with their optimal primitives.

    Args:
        lattice_states: ``"all"``: every state of the lattice (the highway's five lanes);
            ``"reachable"``: only those :func:`reachable_states` from the start slot (the
            forest's ~115 lateral slots, of which a few dozen are reachable).
        max_states_per_decision: at most this many states per environment and decision (None:
            no cap): those on an optimal sequence (:func:`optimal_path_states`) first, the
            others reachable after them, each drawn at random (``seed``).

    Returns a dict: ``obs`` (M, d), ``optimal`` (M, J) bool (every primitive whose hindsight
    value is the best, given full composability of what came before: the union over previous
    primitives), ``oracle_cost`` (N,) the hindsight optimum ``1 - k/K`` from each environment's
    start slot, ``values`` (N, K, L, J) the primitives completed by choosing j in state
    (m, l), best over the previous primitive (-1 where j may not be chosen; what
    :func:`dagger_dataset` labels new states with).
    """
    if lattice_states not in ("all", "reachable"):
        raise ValueError(f"lattice_states must be 'all' or 'reachable', got {lattice_states!r}")
    scenario = evaluator.scenario
    batch = evaluator.batch(env_seeds)
    lattice = scenario.decision_lattice(batch, evaluator.library, K)
    names = evaluator.names
    comp = planner.composability_matrix(evaluator.funnels, names)
    first = planner.initial_composability(evaluator.funnels, names, start_state(evaluator.library))
    states = reachable_states(lattice) if lattice_states == "reachable" else None
    best, q = hindsight_values(
        lattice_failures(evaluator, batch, lattice, states), lattice.shifts, comp, first
    )
    N = len(batch)
    if states is None:
        states = np.ones((N, K, lattice.num_slots), dtype=bool)
    if max_states_per_decision is not None:
        on_path = optimal_path_states(q, lattice.shifts, lattice.start_slots)
        states = _cap_states(states, on_path, max_states_per_decision, seed)
    values = q.max(axis=3)  # (N, K, L, J): best over the previous primitive
    obs, optimal = _labelled(scenario, batch, lattice, states, values)
    start = best[np.arange(N), lattice.start_slots]
    return {"obs": obs, "optimal": optimal, "oracle_cost": 1.0 - start / K, "values": values}


def _labelled(scenario, batch, lattice: DecisionLattice, states, values):
    """The observations of ``states`` (N, K, L) and their optimal primitives (by ``values``)."""
    N, K = len(batch), lattice.num_decisions
    obs, optimal = [], []
    for m in range(K):
        for slot in range(lattice.num_slots):
            rows = np.flatnonzero(states[:, m, slot])
            if rows.size == 0:
                continue
            poses = np.broadcast_to(lattice.anchors[m, slot], (1, N, 3))
            obs.append(scenario.observe(batch, poses, m * scenario.decision_period)[0][rows])
            qm = values[rows, m, slot]
            optimal.append(qm >= qm.max(axis=-1, keepdims=True))
    return np.concatenate(obs), np.concatenate(optimal)


def visited_states(plan: Plan, lattice: DecisionLattice, tolerance: float = 1e-6) -> np.ndarray:
    """(N, K, L) the decision states the sequences of the nominal ``plan`` (P, N, K) pass
    through: each live decision's anchor matched to the lattice slot within ``tolerance`` [m]
    of it (anchors off the lattice are left out)."""
    P, N, K = plan.decisions.shape
    out = np.zeros((N, lattice.num_decisions, lattice.num_slots), dtype=bool)
    env = np.broadcast_to(np.arange(N), (P, N))
    for m in range(min(K, lattice.num_decisions)):
        gap = np.linalg.norm(plan.anchors[:, :, m, None] - lattice.anchors[m], axis=-1)
        slot = gap.argmin(axis=-1)
        keep = (plan.decisions[:, :, m] >= 0) & (gap.min(axis=-1) <= tolerance)
        out[env[keep], m, slot[keep]] = True
    return out


def dagger_dataset(
    evaluator: PolicyCostEvaluator, env_seeds, K: int, theta: np.ndarray, values: np.ndarray
) -> dict[str, np.ndarray]:
    """The decision states the policies ``theta`` (P, q) visit in ``env_seeds`` (their nominal
    plans), labelled by the hindsight ``values`` of :func:`expert_dataset` on the same seeds
    (DAgger on the lattice: the states a clone reaches by its own mistakes, with the expert's
    answer there). Returns ``obs`` (M, d) and ``optimal`` (M, J)."""
    batch = evaluator.batch(env_seeds)
    lattice = evaluator.scenario.decision_lattice(batch, evaluator.library, K)
    if values.shape[:3] != (len(batch), K, lattice.num_slots):
        raise ValueError(
            f"values must be ({len(batch)}, {K}, {lattice.num_slots}, J) for these seeds, got "
            f"{values.shape}"
        )
    plan = evaluator.plan(np.atleast_2d(theta), batch)
    states = visited_states(plan, lattice) & (values.max(axis=-1) > 0)
    obs, optimal = _labelled(evaluator.scenario, batch, lattice, states, values)
    return {"obs": obs, "optimal": optimal}


def _cap_states(states: np.ndarray, first: np.ndarray, cap: int, seed: int) -> np.ndarray:
    """At most ``cap`` of ``states`` (N, K, L) per (environment, decision): those in ``first``
    before the others, at random within each group."""
    if isinstance(cap, bool) or not isinstance(cap, int | np.integer) or cap < 1:
        raise ValueError(f"max_states_per_decision must be an integer >= 1, got {cap!r}")
    rng = np.random.default_rng([int(seed), 7])
    key = rng.random(states.shape) + np.where(first & states, 0.0, 1.0)
    key = np.where(states, key, np.inf)
    rank = np.argsort(np.argsort(key, axis=-1, kind="stable"), axis=-1, kind="stable")
    return states & (rank < cap)


@dataclass(frozen=True)
class CloneConfig:
    """Behaviour cloning settings.

    Attributes:
        epochs: passes over the dataset.
        batch_size: minibatch size.
        learning_rate: Adam step size.
        seed: torch seed of the initial weights and the minibatch order (and of the states
            drawn under ``max_states_per_decision``).
        lattice_states, max_states_per_decision: which decision states the dataset holds
            (:func:`expert_dataset`).
        dagger_rounds: after cloning, this many times add the states the clone visits on the
            same seeds, labelled by the expert (:func:`dagger_dataset`), and clone again.
    """

    epochs: int = 60
    batch_size: int = 1024
    learning_rate: float = 3e-3
    seed: int = 0
    lattice_states: str = "all"
    max_states_per_decision: int | None = None
    dagger_rounds: int = 0

    def __post_init__(self) -> None:
        for name, minimum in (("epochs", 1), ("batch_size", 1), ("seed", 0), ("dagger_rounds", 0)):
            value = getattr(self, name)
            if (
                isinstance(value, bool)
                or not isinstance(value, int | np.integer)
                or value < minimum
            ):
                raise ValueError(f"CloneConfig.{name} must be an int >= {minimum}, got {value!r}")
            object.__setattr__(self, name, int(value))
        lr = self.learning_rate
        if isinstance(lr, bool) or not isinstance(lr, int | float | np.integer | np.floating):
            raise TypeError(f"CloneConfig.learning_rate must be a real number, got {lr!r}")
        if not (np.isfinite(lr) and lr > 0):
            raise ValueError(f"CloneConfig.learning_rate must be positive and finite, got {lr!r}")
        if self.lattice_states not in ("all", "reachable"):
            raise ValueError(
                f"CloneConfig.lattice_states must be 'all' or 'reachable', got "
                f"{self.lattice_states!r}"
            )
        cap = self.max_states_per_decision
        if cap is not None and (
            isinstance(cap, bool) or not isinstance(cap, int | np.integer) or cap < 1
        ):
            raise ValueError(
                f"CloneConfig.max_states_per_decision must be None or an int >= 1, got {cap!r}"
            )


def behaviour_clone(
    obs: np.ndarray,
    optimal: np.ndarray,
    arch: policy.Architecture = policy.DEFAULT_ARCHITECTURE,
    config: CloneConfig | None = None,
    progress: bool = True,
) -> tuple[np.ndarray, dict]:
    """Fits the policy network to the expert: minimises ``-log sum_{j optimal} softmax(s)_j``.

    ``arch`` is any ``policy.Architecture``: the network is ``arch.to_module()`` (in float64)
    applied to the raw observations ``obs`` (M, arch.obs_dim), initialised by torch from
    ``config.seed``.

    Returns the flat weights ``theta`` (q,) (``arch.scores`` layout) and a dict with the
    final loss and the fraction of states where the policy's choice is optimal.
    """
    config = CloneConfig() if config is None else config
    x = np.asarray(obs, dtype=float)
    mask = np.asarray(optimal, dtype=bool)
    if x.ndim != 2 or x.shape[1] != arch.obs_dim:
        raise ValueError(f"obs must have shape (M, {arch.obs_dim}), got {x.shape}")
    if mask.shape != (x.shape[0], arch.num_scores):
        raise ValueError(
            f"optimal must have shape ({x.shape[0]}, {arch.num_scores}), got {mask.shape}"
        )
    if not np.all(np.isfinite(x)):
        bad = tuple(int(i) for i in np.argwhere(~np.isfinite(x))[0])
        raise ValueError(f"obs contains NaN or inf entries: obs[{bad}] = {x[bad]}")
    if not np.all(mask.any(axis=1)):
        row = int(np.flatnonzero(~mask.any(axis=1))[0])
        raise ValueError(f"every state needs at least one optimal primitive; row {row} has none")
    gen = torch.Generator().manual_seed(config.seed)
    torch.manual_seed(config.seed)
    net = arch.to_module().double()
    xs = torch.as_tensor(x)
    ms = torch.as_tensor(mask)
    opt = torch.optim.Adam(net.parameters(), lr=config.learning_rate)

    def loss_of(xb, mb):
        logp = torch.log_softmax(net(xb), dim=-1)
        return -torch.logsumexp(torch.where(mb, logp, -torch.inf), dim=-1).mean()

    for _ in tqdm(
        range(config.epochs), desc="behaviour cloning", unit="epoch", disable=not progress
    ):
        order = torch.randperm(len(xs), generator=gen)
        for s in range(0, len(xs), config.batch_size):
            idx = order[s : s + config.batch_size]
            opt.zero_grad()
            loss_of(xs[idx], ms[idx]).backward()
            opt.step()
    with torch.no_grad():
        loss = float(loss_of(xs, ms))
        choice = net(xs).argmax(dim=-1)
        agree = float(ms[torch.arange(len(ms)), choice].double().mean())
    theta = torch.nn.utils.parameters_to_vector(net.parameters()).detach().numpy().copy()
    return theta, {"loss": loss, "optimal_choice_rate": agree, "num_states": int(len(xs))}
