"""The hindsight expert on the highway's lane lattice and behaviour cloning
(drake_funnels.learning.expert).

Budget: ~1 min (the car's funnel library is cached on disk by the other test files).
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from drake_funnels.learning import expert, policy
from drake_funnels.learning.policy_costs import PolicyCostFactory
from drake_funnels.planning import planner
from drake_funnels.primitives.lane_change import lane_change_primitive
from drake_funnels.robots import car
from drake_funnels.scenarios.highway.costs import funnel_sequence_cost
from drake_funnels.scenarios.highway.scenario import HighwayScenario


@pytest.fixture(scope="module")
def evaluator():
    return PolicyCostFactory(HighwayScenario(), K=4)()


def _fixed_sequences(sequences: np.ndarray):
    """Scores that make policy p choose ``sequences[p, m]`` at decision m, whatever it sees."""
    calls = [0]

    def scores(obs):
        m = calls[0]
        calls[0] += 1
        num_env = obs.shape[-2]
        s = np.zeros((len(sequences), num_env, 3))
        s[np.arange(len(sequences)), :, sequences[:, m]] = 1.0
        return s

    return scores


def test_hindsight_optimum_equals_brute_force(evaluator):
    """The dynamic programme's best count equals the best of all 3^K sequences, each planned
    and scored by the planner and funnel_sequence_cost (K = 4, 40 environments)."""
    K = 4
    seeds = np.arange(300, 340)
    batch = evaluator.batch(seeds)
    sequences = np.array(list(itertools.product(range(3), repeat=K)))
    plan = planner.plan(
        _fixed_sequences(sequences),
        evaluator.scenario,
        batch,
        evaluator.library,
        evaluator.funnels,
        K=K,
    )
    completed = funnel_sequence_cost(plan, batch, evaluator.funnels).completed  # (81, N)
    data = expert.expert_dataset(evaluator, seeds, K)
    np.testing.assert_array_equal(1.0 - completed.max(axis=0) / K, data["oracle_cost"])
    # Not vacuous: some environments end early whatever the sequence, most do not.
    assert 0 < np.count_nonzero(data["oracle_cost"] > 0) < len(seeds)
    # Labels: one observation per (decision, lane, environment), each with an optimal choice.
    assert data["obs"].shape == (K * 5 * len(seeds), 10)
    assert data["optimal"].any(axis=1).all() and not data["optimal"].all()


def test_grid_failures_are_the_plans_failures(evaluator):
    """A sequence's first failure in the lane lattice is where funnel_sequence_cost ends it."""
    K = 4
    seeds = np.arange(400, 420)
    batch = evaluator.batch(seeds)
    rng = np.random.default_rng(0)
    sequences = rng.integers(0, 3, size=(12, K))
    plan = planner.plan(
        _fixed_sequences(sequences),
        evaluator.scenario,
        batch,
        evaluator.library,
        evaluator.funnels,
        K=K,
    )
    completed = funnel_sequence_cost(plan, batch, evaluator.funnels).completed
    lattice = evaluator.scenario.decision_lattice(batch, evaluator.library, K)
    fails = expert.lattice_failures(evaluator, batch, lattice)  # (N, K, L, J)
    steps = np.array([1, 0, -1])  # left, keep, right
    for p, seq in enumerate(sequences):
        lane = batch.ego_lane.copy()
        k = np.full(len(seeds), K)
        for m, j in enumerate(seq):
            hit = fails[np.arange(len(seeds)), m, np.clip(lane, 0, 4), j] & (k == K)
            k[hit] = m
            lane = lane + steps[j]
        np.testing.assert_array_equal(k, completed[p])


def test_clone_learns_a_rule():
    """Cloning a rule of the observation (left iff the first row's y > 8 m, else keep; right
    also optimal where y < 2 m) reproduces it on held-out observations."""
    rng = np.random.default_rng(1)

    def labels(obs):
        y = obs[:, 1]
        return np.stack([y > 8, y <= 8, y < 2], axis=1)

    obs = rng.uniform(
        [0, -2, -50, -8] * 1 + [-50, -8] * 3, [200, 18, 50, 8] + [50, 8] * 3, size=(4000, 10)
    )
    theta, stats = expert.behaviour_clone(
        obs,
        labels(obs),
        config=expert.CloneConfig(epochs=60, batch_size=500, learning_rate=1e-2),
        progress=False,
    )
    assert stats["optimal_choice_rate"] > 0.97
    held_out = rng.uniform(obs.min(axis=0), obs.max(axis=0), size=(2000, 10))
    choice = policy.scores(theta, held_out).argmax(axis=-1)
    assert labels(held_out)[np.arange(2000), choice].mean() > 0.95


def test_bad_input_raises():
    obs = np.zeros((4, 10))
    good = np.ones((4, 3), dtype=bool)
    with pytest.raises(ValueError, match=r"NaN or inf entries: obs\[\(0, 0\)\] = nan"):
        expert.behaviour_clone(np.full((4, 10), np.nan), good, progress=False)
    with pytest.raises(ValueError, match=r"optimal must have shape \(4, 3\)"):
        expert.behaviour_clone(obs, np.ones((4, 2), dtype=bool), progress=False)
    with pytest.raises(ValueError, match="at least one optimal primitive; row 0 has none"):
        expert.behaviour_clone(obs, np.zeros((4, 3), dtype=bool), progress=False)
    with pytest.raises(ValueError, match=r"obs must have shape \(M, 10\)"):
        expert.behaviour_clone(np.zeros((4, 8)), good, progress=False)
    with pytest.raises(ValueError, match="CloneConfig.epochs"):
        expert.CloneConfig(epochs=0)
    with pytest.raises(ValueError, match="CloneConfig.learning_rate"):
        expert.CloneConfig(learning_rate=-1.0)
    library = car.primitive_library()
    params = car.CarParams()
    half = lane_change_primitive("half", 2.0, params.primitives, params.bicycle.length)
    scenario = HighwayScenario()
    with pytest.raises(ValueError, match="whole lanes"):
        scenario.decision_lattice(scenario.environments([0]), [half, *library[1:]], 4)
