"""Tests of the bound log and of certificates in drake_funnels.learning."""

from __future__ import annotations

import numpy as np
import pytest

from drake_funnels.funnels.problem import DisturbanceBox
from drake_funnels.learning.bound_log import BoundLog, BoundRecord
from drake_funnels.learning.certificate import (
    Certificate,
    compute_certificate,
    guarantee_text,
    hash_file_tree,
)
from drake_funnels.learning.pac_bayes import optimize_posterior
from drake_funnels.learning.seeds import SeedPlan
from drake_funnels.robots import car

N, M = 200, 6
BOX = car.DISTURBANCE_BOX


@pytest.fixture
def plan():
    return SeedPlan.default(n_prior=100, n_bound=N, n_test=50)


@pytest.fixture
def costs():
    rng = np.random.default_rng(0)
    return rng.binomial(10, rng.uniform(0.1, 0.3, M), size=(N, M)) / 10.0


def certify(costs, plan, log, delta=0.01, observe="nominal", seeds=None, **kw):
    return compute_certificate(
        costs,
        plan,
        plan.bound.seeds() if seeds is None else seeds,
        delta,
        log,
        funnel_method=kw.pop("funnel_method", "interval"),
        funnel_library_hash="abc123",
        disturbance=kw.pop("disturbance", BOX),
        funnel_disturbance=kw.pop("funnel_disturbance", BOX),
        observe=observe,
        prior_hash="prior-0",
        policy_seed=kw.pop("policy_seed", 0),
        **kw,
    )


def test_certificate_matches_posterior_and_round_trips(tmp_path, costs, plan):
    log = BoundLog(tmp_path / "bounds.jsonl")
    cert = certify(costs, plan, log, path=tmp_path / "cert.json")
    res = optimize_posterior(costs, 0.01)
    assert cert.quadratic_bound == res.quadratic_bound
    assert cert.kl_inverse_bound == res.kl_inverse_bound
    assert (cert.n, cert.m, cert.n_bounds, cert.delta, cert.delta_total) == (N, M, 1, 0.01, 0.01)
    np.testing.assert_array_equal(cert.p, res.p)
    assert Certificate.load(tmp_path / "cert.json") == cert
    assert "union bound" not in cert.guarantee
    assert (
        "holds rigorously for every disturbance in the box |w_x| <= 0.5 m/s, |w_y| <= 1 m/s, "
        "|w_theta| <= 0.25 rad/s" in cert.guarantee
    )
    assert cert.disturbance_box == BOX
    assert cert.disturbance == {
        "half_widths": [0.5, 1.0, 0.25],
        "names": ["w_x", "w_y", "w_theta"],
        "units": ["m/s", "m/s", "rad/s"],
    }
    (record,) = log.records()
    assert (record.m, record.n, record.prior_hash, record.policy_seed) == (M, N, "prior-0", 0)
    assert record.delta_total == 0.01 and record.bound_seeds == (100, 100 + N)


def test_two_logged_bounds_halve_delta(tmp_path, costs, plan):
    log = BoundLog(tmp_path / "bounds.jsonl")
    first = certify(costs, plan, log)
    second = certify(costs[:, :4], plan, log, policy_seed=1)
    assert first.delta == 0.01
    assert second.delta == 0.005 and second.n_bounds == 2 and second.delta_total == 0.01
    assert second.quadratic_bound == optimize_posterior(costs[:, :4], 0.005).quadratic_bound
    assert "2 bounds were computed" in second.guarantee and "union bound" in second.guarantee
    assert [r.policy_seed for r in log.records()] == [0, 1]


def test_union_delta_refuses_empty_or_inconsistent_log(tmp_path):
    log = BoundLog(tmp_path / "bounds.jsonl")
    with pytest.raises(ValueError, match=r"no bound logged"):
        log.union_delta(0.01)
    record = BoundRecord(
        m=4, n=10, prior_hash="h", policy_seed=0, delta_total=0.05, bound_seeds=(0, 10)
    )
    assert log.append(record) == 1
    assert log.union_delta(0.05) == 0.05
    with pytest.raises(ValueError, match=r"delta_total = 0\.01 differs from delta_total = 0\.05"):
        log.union_delta(0.01)


def test_actual_observations_do_not_claim_rollout_inequality(tmp_path, costs, plan):
    cert = certify(costs, plan, BoundLog(tmp_path / "b.jsonl"), observe="actual")
    assert "c <= C is not implied" in cert.guarantee
    assert "holds rigorously" not in cert.guarantee


def test_seeds_outside_bound_range_refused_and_not_logged(tmp_path, costs, plan):
    log = BoundLog(tmp_path / "b.jsonl")
    prior_seeds = plan.bound.seeds() - 1  # shifts one seed into the prior range
    with pytest.raises(ValueError, match=r"from the prior seeds \[0, 100\), e.g. 99"):
        certify(costs, plan, log, seeds=prior_seeds)
    with pytest.raises(ValueError, match=r"cover 199 of the 200 seeds"):
        certify(costs[:-1], plan, log, seeds=plan.bound.seeds()[:-1])
    assert len(log) == 0


def test_bad_observe_and_delta_refused(tmp_path, costs, plan):
    log = BoundLog(tmp_path / "b.jsonl")
    with pytest.raises(ValueError, match=r"observe must be one of .* got observe = 'disturbed'"):
        certify(costs, plan, log, observe="disturbed")
    with pytest.raises(ValueError, match=r"delta must lie in \(0, 1\); got delta = 1\.0"):
        certify(costs, plan, log, delta=1.0)
    with pytest.raises(ValueError, match=r"costs has N = 200 rows but 199 bound seeds"):
        small = SeedPlan.default(100, N - 1, 50)
        certify(costs, small, log)
    assert len(log) == 0


def test_hash_file_tree(tmp_path):
    (tmp_path / "lib").mkdir()
    (tmp_path / "lib" / "a.npz").write_bytes(b"funnel a")
    (tmp_path / "lib" / "b.json").write_bytes(b"funnel b")
    h = hash_file_tree([tmp_path / "lib"])
    files = [tmp_path / "lib" / "b.json", tmp_path / "lib" / "a.npz"]
    assert hash_file_tree(files) == h  # order of the arguments does not matter
    assert len(h) == 64
    (tmp_path / "lib" / "b.json").write_bytes(b"funnel c")
    assert hash_file_tree([tmp_path / "lib"]) != h
    with pytest.raises(ValueError, match=r"no such file or directory: '.*missing'"):
        hash_file_tree([tmp_path / "missing"])


def test_guarantee_text_without_funnels_claims_nothing_under_disturbance():
    plan = SeedPlan.default(10, 20, 30)
    with_funnels = guarantee_text(
        bound=0.2,
        delta_total=0.01,
        n_bounds=1,
        n=20,
        observe="nominal",
        seed_plan=plan,
        funnel_method="interval",
    )
    without = guarantee_text(
        bound=0.2,
        delta_total=0.01,
        n_bounds=1,
        n=20,
        observe="nominal",
        seed_plan=plan,
        funnel_method="nominal (zero-width boxes)",
    )
    assert "every disturbance in the admissible box" in with_funnels
    assert "every disturbance" not in without
    assert "disturbance-free nominal cost" in without


def test_certificate_refuses_funnels_built_for_another_box(tmp_path, costs, plan):
    """Funnels built for 80 % of the box cannot certify the whole box, nor a box of other
    units; without funnels no box is certified, and with funnels one must be."""
    log = BoundLog(tmp_path / "bounds.jsonl")
    smaller = BOX.scaled(0.8)
    with pytest.raises(ValueError, match=r"funnels were built for the disturbance box .*0\.4"):
        certify(costs, plan, log, funnel_disturbance=smaller)
    other_units = DisturbanceBox(BOX.half_widths, BOX.names, ("m/s", "m/s", "deg/s"))
    with pytest.raises(ValueError, match=r"deg/s"):
        certify(costs, plan, log, funnel_disturbance=other_units)
    with pytest.raises(TypeError, match=r"disturbance must be a DisturbanceBox, got None"):
        certify(costs, plan, log, disturbance=None)
    with pytest.raises(ValueError, match=r"has no funnels, so no disturbance box"):
        certify(costs, plan, log, funnel_method="nominal")
    assert len(log) == 0  # nothing refused was logged
    cert = certify(
        costs, plan, log, funnel_method="nominal", disturbance=None, funnel_disturbance=None
    )
    assert cert.disturbance is None and "Without funnels" in cert.guarantee
    d = cert.to_dict() | {"funnel_method": "interval"}
    with pytest.raises(ValueError, match=r"must record"):
        Certificate.from_dict(d)
