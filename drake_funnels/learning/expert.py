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
from drake_funnels.scenarios.base import DecisionLattice, EnvironmentBatch


def lattice_failures(
    evaluator: PolicyCostEvaluator, batch: EnvironmentBatch, lattice: DecisionLattice
) -> np.ndarray:
    """(N, K, L, J) whether primitive j, anchored in slot l at decision m, fails in each
    environment (its funnel, exactly as ``scenario.funnel_sequence_cost`` scores it)."""
    K, L = lattice.num_decisions, lattice.num_slots
    J, N = len(evaluator.names), len(batch)
    decisions = np.broadcast_to(np.arange(J)[None, :, None, None], (L, J, N, K)).reshape(
        L * J, N, K
    )
    anchors = np.broadcast_to(lattice.anchors.transpose(1, 0, 2)[:, None, None], (L, J, N, K, 3))
    plan = Plan(
        decisions=np.ascontiguousarray(decisions),
        anchors=anchors.reshape(L * J, N, K, 3),
        names=evaluator.names,
        duration=evaluator.scenario.decision_period,
    )
    cost = evaluator.scenario.funnel_sequence_cost(plan, batch, evaluator.funnels, prune=False)
    return cost.failed.reshape(L, J, N, K).transpose(2, 3, 0, 1)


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


def expert_dataset(evaluator: PolicyCostEvaluator, env_seeds, K: int) -> dict[str, np.ndarray]:
    """Observations of every decision state of ``env_seeds`` with their optimal primitives.

    Returns a dict: ``obs`` (M, d), ``optimal`` (M, J) bool (every primitive whose hindsight
    value is the best, given full composability of what came before: the union over previous
    primitives), ``oracle_cost`` (N,) the hindsight optimum ``1 - k/K`` from each environment's
    start slot.
    """
    scenario = evaluator.scenario
    batch = evaluator.batch(env_seeds)
    lattice = scenario.decision_lattice(batch, evaluator.library, K)
    names = evaluator.names
    comp = planner.composability_matrix(evaluator.funnels, names)
    first = planner.initial_composability(evaluator.funnels, names, np.zeros(3))
    best, q = hindsight_values(
        lattice_failures(evaluator, batch, lattice), lattice.shifts, comp, first
    )
    N = len(batch)
    obs, optimal = [], []
    for m in range(K):
        for slot in range(lattice.num_slots):
            poses = np.broadcast_to(lattice.anchors[m, slot], (1, N, 3))
            obs.append(scenario.observe(batch, poses, m * scenario.decision_period)[0])
            qm = q[:, m, slot].max(axis=1)  # (N, J): best over the previous primitive
            optimal.append(qm >= qm.max(axis=-1, keepdims=True))
    start = best[np.arange(N), lattice.start_slots]
    return {
        "obs": np.concatenate(obs),
        "optimal": np.concatenate(optimal),
        "oracle_cost": 1.0 - start / K,
    }


@dataclass(frozen=True)
class CloneConfig:
    """Behaviour cloning settings.

    Attributes:
        epochs: passes over the dataset.
        batch_size: minibatch size.
        learning_rate: Adam step size.
        seed: torch seed of the initial weights and the minibatch order.
    """

    epochs: int = 60
    batch_size: int = 1024
    learning_rate: float = 3e-3
    seed: int = 0

    def __post_init__(self) -> None:
        for name, minimum in (("epochs", 1), ("batch_size", 1), ("seed", 0)):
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


def behaviour_clone(
    obs: np.ndarray,
    optimal: np.ndarray,
    arch: policy.PolicyArchitecture = policy.DEFAULT_ARCHITECTURE,
    config: CloneConfig | None = None,
    progress: bool = True,
) -> tuple[np.ndarray, dict]:
    """Fits the policy network to the expert: minimises ``-log sum_{j optimal} softmax(s)_j``.

    Returns the flat weights ``theta`` (q,) (``policy.scores`` layout) and a dict with the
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
    xs = torch.as_tensor(x / arch.input_scale())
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
