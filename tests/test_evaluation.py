"""The posterior's evaluation on test environments: expected costs and their intervals.

Budget: < 5 s (no rollouts: a backend that returns given costs).
"""

from __future__ import annotations

import numpy as np
import pytest

from drake_funnels.learning.evaluation import EvaluationConfig, evaluate_posterior
from drake_funnels.learning.pac_bayes import clip_rounding_to_unit, expected_cost
from drake_funnels.learning.policy_costs import PolicyCostFactory
from drake_funnels.scenarios.highway.scenario import HighwayScenario


class GivenCosts:
    """An evaluation backend that answers every request with the same (m, n) costs."""

    def __init__(self, costs):
        self.costs = np.asarray(costs, dtype=float)

    def evaluate(self, factory, theta, seeds):
        assert self.costs.shape == (len(theta), len(seeds))
        return self.costs


def posterior_whose_sum_rounds_above_one(m: int, n: int) -> np.ndarray:
    """A p with ``p.sum() == 1.0`` exactly for which ``p @ ones((m, n))`` rounds above 1 in
    some column (1 + 2.2e-16, as the demo's nominal posterior did)."""
    for seed in range(10_000):
        p = np.random.default_rng(seed).random(m)
        p /= p.sum()
        if p.sum() == 1.0 and (p @ np.ones((m, n)) > 1.0).any():
            return p
    raise AssertionError("no such posterior in the first 10,000 seeds")


def test_expected_cost_of_a_sure_failure_is_one():
    m, n = 20, 7
    p = posterior_whose_sum_rounds_above_one(m, n)
    assert (p @ np.ones((m, n)) > 1.0).any()
    result = evaluate_posterior(
        PolicyCostFactory(HighwayScenario()),
        np.zeros((m, 3)),
        p,
        np.arange(n),
        backend=GivenCosts(np.ones((m, n))),
        config=EvaluationConfig(kinds=("funnel_expected",)),
        progress=False,
    )
    np.testing.assert_array_equal(result.costs["funnel_expected"], np.ones(n))
    summary = result.summary["funnel_expected"]
    assert summary["mean"] == 1.0 and summary["ci_hi"] == 1.0


def test_expected_cost_is_the_exact_sum():
    rng = np.random.default_rng(4)
    p = rng.random(40)
    p /= p.sum()
    costs = rng.integers(0, 11, size=(40, 30)) / 10.0
    np.testing.assert_array_equal(expected_cost(p, costs), p @ costs)


def test_values_beyond_rounding_are_refused_by_name():
    with pytest.raises(ValueError, match=r"p @ costs.*1\.0000001"):
        clip_rounding_to_unit(np.array([0.5, 1.0000001]), 1e-14, "p @ costs")
    with pytest.raises(ValueError, match="nan"):
        clip_rounding_to_unit(np.array([np.nan]), 1e-14)
    with pytest.raises(ValueError, match=r"-1e-10"):
        clip_rounding_to_unit(-1e-10, 1e-14)
    np.testing.assert_array_equal(clip_rounding_to_unit([-1e-16, 1 + 2e-16], 1e-15), [0.0, 1.0])
    with pytest.raises(ValueError, match=r"costs must lie in \[0, 1\]; got costs\[1, 0\] = 1\.5"):
        expected_cost([0.5, 0.5], [[0.1], [1.5]])
    with pytest.raises(ValueError, match=r"p must lie in \[0, 1\]; got p\[0\] = -0\.5"):
        expected_cost([-0.5, 1.5], [[0.1], [0.2]])
    with pytest.raises(ValueError, match=r"need p \(m,\) and costs \(m, \.\.\.\)"):
        expected_cost([0.5, 0.5], [[0.1, 0.2, 0.3]])


def test_each_environment_under_its_own_policy_equals_one_policy_at_a_time():
    """``AssignedCostFactory`` (one plan, one batch of rollouts for every environment under its
    own policy) gives each environment the cost its policy gets alone (highway, twin)."""
    from drake_funnels.learning import policy
    from drake_funnels.learning.backends import InProcessBackend
    from drake_funnels.learning.evaluation import AssignedCostFactory, RolloutCostFactory

    base = PolicyCostFactory(HighwayScenario(), K=3)
    theta = np.random.default_rng(0).normal(0.0, 1.0, (3, policy.num_parameters()))
    seeds = np.arange(40, 52)
    index = np.array([0, 1, 2, 2, 1, 0, 0, 0, 2, 1, 1, 2])
    backend = InProcessBackend()
    for factory in (base, RolloutCostFactory(base, "bang_bang", num_signals=2)):
        alone = backend.evaluate(factory, theta, seeds)[index, np.arange(seeds.size)]
        together = backend.evaluate(
            AssignedCostFactory(factory, theta, seeds, index), np.zeros((1, 1)), seeds
        )[0]
        np.testing.assert_array_equal(together, alone)
    with pytest.raises(ValueError, match="no policy for"):
        backend.evaluate(
            AssignedCostFactory(base, theta, seeds, index), np.zeros((1, 1)), np.array([7])
        )
