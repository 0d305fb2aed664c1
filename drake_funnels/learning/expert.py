"""A hindsight expert for the highway, and behaviour cloning of it into a policy.

Why: ES from Veer et al.'s initialisation (``mu = 0``, ``sigma = 2``) finds the "always keep
the lane" policy within a few dozen iterations and stays there (measured: docs/results.md,
'How the prior is trained'): keep is a wide plateau of the cost (once its score dominates, no
perturbation changes a decision, so the ES gradient vanishes), while a policy that changes
lanes when blocked lies behind random lane changes that are worse than keeping. The prior may
be trained by any method that sees only the prior's environments S_hat, so the pipeline starts
ES from a policy cloned from an expert that knows the future traffic of each S_hat environment:

- :func:`lane_grid_failures`: with ``observe="nominal"`` every decision is made at a lane
  centre at a fixed station (each primitive advances the same ``dx`` and moves by a whole
  number of lanes), so the planner can only ever reach ``K x L`` decision states. For each of
  them and each primitive, whether the primitive's *funnel* fails there (hits a vehicle's swept
  footprint or the road edge) is one call of ``costs.funnel_sequence_cost``.
- :func:`hindsight_values`: dynamic programming over those states gives, per environment, the
  most primitives any composable sequence completes (the hindsight optimum of ``1 - k/K``) and
  the set of optimal primitives in every state.
- :func:`expert_dataset` + :func:`behaviour_clone`: the observation of every decision state
  labelled with its optimal set; the policy network is fitted by maximising the probability its
  softmax puts on the optimal set (torch, Adam). Since the planner visits only these states, the
  clone never leaves the training distribution; what it cannot learn is the traffic's future.

The expert and the clone use S_hat only (the caller passes the prior's seeds); the bound's
environments S are never touched, so the PAC-Bayes bound stays valid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tqdm.auto import tqdm

from drake_funnels.learning import policy
from drake_funnels.planning import planner
from drake_funnels.planning.costs import funnel_sequence_cost
from drake_funnels.scenarios.highway import HighwayBatch


@dataclass(frozen=True)
class LaneGrid:
    """The decision states of nominal plans on the highway.

    Attributes:
        station_step: x advance of every primitive [m].
        lane_steps: (J,) lanes each primitive moves to the left (+1 left, -1 right).
        num_lanes: L.
        lane_width: [m].
    """

    station_step: float
    lane_steps: np.ndarray
    num_lanes: int
    lane_width: float

    @classmethod
    def from_library(cls, library, config) -> LaneGrid:
        """Reads the end displacements; raises unless every primitive advances the same
        distance, keeps its heading and moves by a whole number of lanes."""
        disp = np.stack([np.asarray(p.end_displacement, dtype=float)[:3] for p in library])
        steps = disp[:, 1] / config.lane_width
        if (
            np.ptp(disp[:, 0]) > 1e-9
            or np.any(np.abs(disp[:, 2]) > 0)
            or np.any(np.abs(steps - np.round(steps)) > 1e-9)
        ):
            raise ValueError(
                "the hindsight expert needs primitives that advance equally, keep their heading "
                f"and move by whole lanes; end displacements are {disp.tolist()}"
            )
        return cls(
            float(disp[0, 0]), np.round(steps).astype(int), config.num_lanes, config.lane_width
        )


def lane_grid_failures(evaluator, batch: HighwayBatch, K: int) -> np.ndarray:
    """(N, K, L, J) whether primitive j, anchored at the centre of lane l at decision m
    (station ``m * station_step``), fails in each environment (funnel against traffic and road
    edges, exactly as ``funnel_sequence_cost`` scores it)."""
    grid = LaneGrid.from_library(evaluator.library, batch.config)
    L, J, N = grid.num_lanes, len(evaluator.names), len(batch)
    decisions = np.broadcast_to(np.arange(J)[None, :, None, None], (L, J, N, K)).reshape(
        L * J, N, K
    )
    anchors = np.zeros((L, J, N, K, 3))
    anchors[..., 0] = grid.station_step * np.arange(K)
    anchors[..., 1] = grid.lane_width * np.arange(L)[:, None, None, None]
    plan = planner.Plan(
        decisions=np.ascontiguousarray(decisions),
        anchors=anchors.reshape(L * J, N, K, 3),
        names=evaluator.names,
        duration=batch.config.primitive_duration,
    )
    failed = funnel_sequence_cost(plan, batch, evaluator.funnels, prune=False).failed
    return failed.reshape(L, J, N, K).transpose(2, 3, 0, 1)


def hindsight_values(
    failures: np.ndarray, lane_steps: np.ndarray, composable: np.ndarray, first: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Dynamic programming over decision states.

    Args:
        failures: (N, K, L, J) from :func:`lane_grid_failures`.
        lane_steps: (J,) lane change of each primitive.
        composable: (J, J) ``composable[i, j]``: j may follow i.
        first: (J,) primitives allowed at the first decision.

    Returns:
        ``best`` (N, L): most primitives completed from each start lane, and ``q`` (N, K, L, J,
        J): primitives completed by choosing j (last index) in state (m, l) after primitive i
        (second to last; at m = 0 only ``first`` matters), -1 where j may not be chosen.
    """
    N, K, L, J = failures.shape
    value = np.zeros((N, L, J))  # value[n, l, i]: from the next state, having just run i
    q = np.empty((N, K, L, J, J))
    for m in range(K - 1, -1, -1):
        cont = np.zeros((N, L, J))
        for j, dl in enumerate(lane_steps):
            target = np.arange(L) + dl
            inside = (target >= 0) & (target < L)
            cont[:, inside, j] = value[:, target[inside], j]
        gain = np.where(failures[:, m], 0.0, 1.0 + cont)  # (N, L, J)
        allowed = composable if m else np.broadcast_to(first, (J, J))
        q[:, m] = np.where(allowed, gain[:, :, None, :], -1.0)
        value = q[:, m].max(axis=-1)
    best = q[:, 0, :, 0, :].max(axis=-1)
    return best, q


def expert_dataset(evaluator, env_seeds, K: int) -> dict[str, np.ndarray]:
    """Observations of every decision state of ``env_seeds`` with their optimal primitives.

    Returns a dict: ``obs`` (M, d), ``optimal`` (M, J) bool (every primitive whose hindsight
    value is the best, given full composability of what came before: the union over previous
    primitives), ``oracle_cost`` (N,) the hindsight optimum ``1 - k/K`` from each environment's
    start lane.
    """
    batch = evaluator.batch(env_seeds)
    config = batch.config
    grid = LaneGrid.from_library(evaluator.library, config)
    names = evaluator.names
    comp = planner.composability_matrix(evaluator.funnels, names)
    first = planner.initial_composability(evaluator.funnels, names, np.zeros(3))
    best, q = hindsight_values(
        lane_grid_failures(evaluator, batch, K), grid.lane_steps, comp, first
    )
    N, L = len(batch), grid.num_lanes
    obs, optimal = [], []
    for m in range(K):
        for lane in range(L):
            ego = np.stack(
                [np.full(N, grid.station_step * m), np.full(N, grid.lane_width * lane)], -1
            )
            obs.append(planner.observe_vehicles(batch, ego[None], m * config.primitive_duration)[0])
            qm = q[:, m, lane].max(axis=1)  # (N, J): best over the previous primitive
            optimal.append(qm >= qm.max(axis=-1, keepdims=True))
    start = best[np.arange(N), batch.ego_lane]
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
