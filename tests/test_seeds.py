"""Tests of the environment seed ranges in drake_funnels.learning.seeds."""

from __future__ import annotations

import json

import numpy as np
import pytest

from drake_funnels.learning.seeds import SeedPlan, SeedRange, check_disjoint


def test_seed_range_seeds_are_half_open():
    r = SeedRange(10, 14, "bound")
    np.testing.assert_array_equal(r.seeds(), [10, 11, 12, 13])
    assert r.seeds().dtype == np.int64
    assert len(r) == 4
    np.testing.assert_array_equal(r.contains([9, 10, 13, 14]), [False, True, True, False])
    assert len(SeedRange(5, 5, "test")) == 0


@pytest.mark.parametrize(
    "args,match",
    [
        ((5, 3, "prior"), r"stop must be >= start; got \[5, 3\)"),
        ((-1, 3, "prior"), r"start must be >= 0; got -1"),
        ((0.5, 3, "prior"), r"start must be an integer; got 0\.5"),
        ((0, 3, ""), r"purpose must be a non-empty string; got ''"),
    ],
)
def test_seed_range_refuses_bad_ends(args, match):
    with pytest.raises(ValueError, match=match):
        SeedRange(*args)


def test_adjacent_ranges_are_disjoint():
    check_disjoint(SeedRange(0, 10, "prior"), SeedRange(10, 20, "bound"), SeedRange(20, 21, "x"))


def test_overlap_names_both_ranges_and_the_shared_seeds():
    a, b = SeedRange(0, 100, "prior"), SeedRange(90, 200, "bound")
    with pytest.raises(
        ValueError,
        match=r"prior seeds \[0, 100\) and bound seeds \[90, 200\) share seeds \[90, 100\)",
    ):
        check_disjoint(a, SeedRange(300, 400, "test"), b)


def test_default_plan_lays_ranges_end_to_end():
    plan = SeedPlan.default(n_prior=50, n_bound=4000, n_test=1000, start=7)
    assert (plan.prior.start, plan.prior.stop) == (7, 57)
    assert (plan.bound.start, plan.bound.stop) == (57, 4057)
    assert (plan.test.start, plan.test.stop) == (4057, 5057)
    all_seeds = np.concatenate([plan.prior.seeds(), plan.bound.seeds(), plan.test.seeds()])
    assert np.unique(all_seeds).size == all_seeds.size == 5050


def test_plan_refuses_overlap_on_construction():
    with pytest.raises(ValueError, match=r"bound seeds \[0, 10\) and test seeds \[5, 20\)"):
        SeedPlan(SeedRange(100, 200, "prior"), SeedRange(0, 10, "bound"), SeedRange(5, 20, "test"))


def test_plan_refuses_mislabelled_range():
    with pytest.raises(ValueError, match=r"SeedPlan.bound must have purpose 'bound'; got 'test'"):
        SeedPlan(SeedRange(0, 1, "prior"), SeedRange(1, 2, "test"), SeedRange(2, 3, "test"))


def test_default_plan_refuses_negative_size():
    with pytest.raises(ValueError, match=r"n_bound must be a non-negative integer; got -3"):
        SeedPlan.default(10, -3, 10)


def test_plan_json_round_trip():
    plan = SeedPlan.default(3, 5, 2)
    again = SeedPlan.from_dict(json.loads(json.dumps(plan.to_dict())))
    assert again == plan


def test_check_bound_seeds():
    plan = SeedPlan.default(10, 5, 5)
    seeds = plan.check_bound_seeds(plan.bound.seeds()[::-1])
    np.testing.assert_array_equal(seeds, [14, 13, 12, 11, 10])
    with pytest.raises(ValueError, match=r"1 seed\(s\) from the prior seeds \[0, 10\), e.g. 9"):
        plan.check_bound_seeds([9, 10, 11, 12, 13])
    with pytest.raises(ValueError, match=r"from the test seeds \[15, 20\), e.g. 15"):
        plan.check_bound_seeds([11, 12, 13, 14, 15])
    with pytest.raises(ValueError, match=r"outside the bound seeds \[10, 15\), e.g. 99"):
        plan.check_bound_seeds([10, 11, 12, 13, 99])
    with pytest.raises(ValueError, match=r"repeat seed 12"):
        plan.check_bound_seeds([10, 11, 12, 12, 13])
    with pytest.raises(ValueError, match=r"cover 4 of the 5 seeds"):
        plan.check_bound_seeds([10, 11, 12, 13])
