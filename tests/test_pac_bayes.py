"""Tests of the PAC-Bayes bounds and of the posterior program in drake_funnels.learning."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.special import rel_entr, softmax
from scipy.stats import entropy

from drake_funnels.learning.pac_bayes import (
    KL_INVERSE_TOL,
    gibbs_posterior,
    kl_bernoulli,
    kl_divergence,
    kl_inverse,
    kl_inverse_bound,
    optimize_posterior,
    quadratic_bound,
)

# Solver accuracy: Clarabel's default tolerances are 1e-8; candidates along the curve are
# scored exactly from p, so the optimum found matches a reference to well under this.
OPTIMUM_TOL = 1e-7


def random_costs(rng, n, m, lo=0.1, hi=0.3):
    """Costs in {0, 0.1, ..., 1} with policy means drawn in [lo, hi]."""
    mu = rng.uniform(lo, hi, m)
    return rng.binomial(10, mu, size=(n, m)) / 10.0


def gibbs_grid_optimum(costs, delta):
    """Minimum of the quadratic bound over the Gibbs family on a dense lambda grid.

    For every empirical cost L the KL-minimising posterior is a Gibbs posterior, so the global
    optimum over the simplex lies in this family.
    """
    n, m = costs.shape
    c = costs.mean(axis=0)
    lams = np.concatenate([[0.0], np.geomspace(1e-2, 1e6, 40001)])
    p = softmax(-lams[:, None] * c[None, :], axis=1)
    kl = rel_entr(p, 1.0 / m).sum(axis=1)
    r = (kl + np.log(2.0 * np.sqrt(n) / delta)) / (2.0 * n)
    b = (np.sqrt(p @ c + r) + np.sqrt(r)) ** 2
    return float(b.min())


def slsqp_optimum(costs, delta):
    """scipy SLSQP on the simplex minimising the quadratic bound directly, from p0."""
    n, m = costs.shape
    c = costs.mean(axis=0)
    p0 = np.full(m, 1.0 / m)

    def f(p):
        p = np.clip(p, 0.0, None)
        return quadratic_bound(min(float(c @ p), 1.0), float(rel_entr(p, p0).sum()), n, delta)

    res = minimize(
        f,
        p0,
        method="SLSQP",
        bounds=[(0.0, 1.0)] * m,
        constraints=[{"type": "eq", "fun": lambda p: p.sum() - 1.0}],
        options={"ftol": 1e-12, "maxiter": 500},
    )
    p = np.clip(res.x, 0.0, None)
    return f(p / p.sum())


# ----------------------------------------------------------------------------- divergences


def test_kl_divergence_matches_scipy_and_handles_zeros():
    rng = np.random.default_rng(1)
    p, p0 = rng.dirichlet(np.ones(6)), rng.dirichlet(np.ones(6))
    assert kl_divergence(p, p0) == pytest.approx(entropy(p, p0), rel=1e-12)
    p = np.array([0.5, 0.5, 0.0])
    expected = sum(pi * math.log(pi * 3.0) for pi in p if pi > 0)
    assert kl_divergence(p, np.full(3, 1.0 / 3.0)) == pytest.approx(expected, rel=1e-12)
    assert kl_divergence(np.array([0.5, 0.5]), np.array([1.0, 0.0])) == math.inf
    assert kl_divergence(p0, p0) == 0.0


def test_kl_bernoulli_against_formula():
    for q, p in [(0.2, 0.5), (0.7, 0.1), (0.0, 0.3), (1.0, 0.4)]:
        terms = [a * math.log(a / b) for a, b in ((q, p), (1 - q, 1 - p)) if a > 0]
        assert kl_bernoulli(q, p) == pytest.approx(sum(terms), rel=1e-12)
    assert kl_bernoulli(0.3, 0.3) == 0.0
    assert kl_bernoulli(0.3, 1.0) == math.inf


@pytest.mark.parametrize("q,c", [(0.1, 0.01), (0.5, 0.2), (0.01, 1e-4), (0.9, 0.05), (0.2, 1e-6)])
def test_kl_inverse_brackets_the_supremum_from_above(q, c):
    r = kl_inverse(q, c)
    assert q <= r <= 1.0
    # r >= sup: kl(q || r) >= c (kl increases on [q, 1]), unless r is at the end point 1.
    assert r == 1.0 or kl_bernoulli(q, r) >= c
    # r - tol <= sup: r - tol is still feasible.
    assert kl_bernoulli(q, max(q, r - KL_INVERSE_TOL)) <= c


def test_kl_inverse_closed_form_at_zero_cost():
    # kl(0 || p) = -log(1 - p), so sup = 1 - exp(-c).
    for c in (1e-3, 0.1, 2.0):
        r = kl_inverse(0.0, c)
        assert 0.0 <= r - (1.0 - math.exp(-c)) <= KL_INVERSE_TOL + 1e-15
    assert kl_inverse(0.4, math.inf) == 1.0


def test_kl_inverse_at_zero_budget_stays_near_q():
    # At c = 0 the sup is q itself; kl(q || q + d) ~ d^2 / (2 q (1 - q)) rounds to 0 for
    # d below ~1e-8, so the bisection can only resolve the answer to that level (from above).
    r = kl_inverse(0.3, 0.0)
    assert 0.3 <= r <= 0.3 + 1e-7


# ----------------------------------------------------------------------------- bounds


def test_quadratic_bound_solves_its_defining_equation():
    # B = (sqrt(C + R) + sqrt(R))^2 is the larger root of (B - C)^2 = 4 R B.
    rng = np.random.default_rng(2)
    for _ in range(20):
        c, kl, n, delta = rng.uniform(), rng.uniform(0, 5), int(rng.integers(1, 10**5)), 0.05
        r = (kl + math.log(2 * math.sqrt(n) / delta)) / (2 * n)
        b = quadratic_bound(c, kl, n, delta)
        assert (b - c) ** 2 == pytest.approx(4 * r * b, rel=1e-9)
        assert b >= c


def test_kl_inverse_bound_is_tighter_and_both_exceed_empirical_cost():
    rng = np.random.default_rng(3)
    for _ in range(200):
        c, kl = rng.uniform(0.0, 0.6), rng.exponential(2.0)
        n, delta = int(rng.integers(10, 10**5)), rng.uniform(1e-4, 0.5)
        kb, qb = kl_inverse_bound(c, kl, n, delta), quadratic_bound(c, kl, n, delta)
        assert c <= kb
        # kl_inverse may exceed the true sup by its bisection tolerance, nothing more.
        assert kb <= qb + KL_INVERSE_TOL


def test_bounds_monotone_in_n_delta_kl_and_cost():
    for bound in (quadratic_bound, kl_inverse_bound):
        assert bound(0.2, 1.0, 4000, 0.01) < bound(0.2, 1.0, 1000, 0.01)
        assert bound(0.2, 1.0, 1000, 0.001) > bound(0.2, 1.0, 1000, 0.01)
        assert bound(0.2, 2.0, 1000, 0.01) > bound(0.2, 1.0, 1000, 0.01)
        assert bound(0.3, 1.0, 1000, 0.01) > bound(0.2, 1.0, 1000, 0.01)


# ----------------------------------------------------------------------------- posterior


@pytest.mark.parametrize(
    "seed,n,m,delta", [(4, 500, 10, 0.01), (5, 4000, 40, 0.01), (6, 60, 8, 0.1)]
)
def test_posterior_matches_gibbs_grid_and_beats_slsqp(seed, n, m, delta):
    costs = random_costs(np.random.default_rng(seed), n, m)
    res = optimize_posterior(costs, delta)
    ref = gibbs_grid_optimum(costs, delta)
    assert abs(res.quadratic_bound - ref) <= OPTIMUM_TOL
    assert res.quadratic_bound <= slsqp_optimum(costs, delta) + OPTIMUM_TOL
    assert res.gibbs_tv < 1e-4  # the solver's p is the analytic Gibbs solution
    assert res.n_failed == 0 and res.solver == "Clarabel"


def test_posterior_bounds_are_recomputed_from_p():
    costs = random_costs(np.random.default_rng(7), 300, 12)
    res = optimize_posterior(costs, 0.05)
    p0 = np.full(12, 1.0 / 12)
    assert np.all(res.p >= 0.0) and res.p.sum() == pytest.approx(1.0, abs=1e-14)
    assert not res.p.flags.writeable
    c = costs.mean(axis=0)
    assert res.emp_cost == pytest.approx(float(c @ res.p), abs=1e-15)
    assert res.kl == pytest.approx(float(rel_entr(res.p, p0).sum()), rel=1e-12)
    assert res.quadratic_bound == quadratic_bound(res.emp_cost, res.kl, 300, 0.05)
    assert res.kl_inverse_bound == kl_inverse_bound(res.emp_cost, res.kl, 300, 0.05)
    assert res.emp_cost <= res.kl_inverse_bound <= res.quadratic_bound + KL_INVERSE_TOL
    assert (res.n, res.m, res.delta) == (300, 12, 0.05)


def test_kl_inverse_objective_is_no_worse_on_its_own_bound():
    costs = random_costs(np.random.default_rng(8), 1000, 20)
    quad = optimize_posterior(costs, 0.01)
    kli = optimize_posterior(costs, 0.01, objective="kl_inverse")
    assert kli.kl_inverse_bound <= quad.kl_inverse_bound + OPTIMUM_TOL


def test_equal_costs_give_the_prior():
    for costs in (np.full((50, 7), 0.3), np.tile(np.array([[0.0], [0.5], [1.0]]), (10, 5))):
        res = optimize_posterior(costs, 0.01)
        m = costs.shape[1]
        np.testing.assert_array_equal(res.p, np.full(m, 1.0 / m))
        assert res.kl == 0.0
        assert res.n_solves == 0


def test_gibbs_posterior_infinite_lambda_is_uniform_on_cheapest():
    np.testing.assert_array_equal(
        gibbs_posterior(np.array([0.2, 0.1, 0.1, 0.4]), math.inf), [0.0, 0.5, 0.5, 0.0]
    )


def test_posterior_bound_monotone_in_n_and_delta():
    costs = random_costs(np.random.default_rng(9), 400, 10)
    base = optimize_posterior(costs, 0.01)
    more_envs = optimize_posterior(np.tile(costs, (3, 1)), 0.01)  # same C, N = 1200
    smaller_delta = optimize_posterior(costs, 0.001)
    assert more_envs.quadratic_bound < base.quadratic_bound
    assert more_envs.kl_inverse_bound < base.kl_inverse_bound
    assert smaller_delta.quadratic_bound > base.quadratic_bound
    assert smaller_delta.kl_inverse_bound > base.kl_inverse_bound


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("delta", [0.0, 1.0, -0.1, 1.5, float("nan")])
def test_bad_delta_refused(delta):
    with pytest.raises(ValueError, match=rf"delta must lie in \(0, 1\); got delta = {delta!r}"):
        optimize_posterior(np.full((3, 2), 0.5), delta)


@pytest.mark.parametrize(
    "costs,match",
    [
        (np.array([[0.1, 1.2]]), r"costs must lie in \[0, 1\]; got costs\[0, 1\] = 1\.2"),
        (np.array([[-0.1, 0.2]]), r"costs must lie in \[0, 1\]; got costs\[0, 0\] = -0\.1"),
        (np.array([[0.1, np.nan]]), r"costs must be finite; got costs\[0, 1\] = nan"),
        (np.array([[0.1], [np.inf]]), r"costs must be finite; got costs\[1, 0\] = inf"),
        (np.zeros((0, 3)), r"N = 0 environments"),
        (np.zeros((3, 0)), r"m = 0 policies"),
        (np.zeros(3), r"2-D array .* got shape \(3,\)"),
        (np.zeros((2, 2, 2)), r"2-D array .* got shape \(2, 2, 2\)"),
    ],
)
def test_bad_costs_refused(costs, match):
    with pytest.raises(ValueError, match=match):
        optimize_posterior(costs, 0.01)


def test_bad_bound_arguments_refused():
    with pytest.raises(ValueError, match=r"emp_cost must lie in \[0, 1\]; got emp_cost = 1\.5"):
        quadratic_bound(1.5, 0.0, 10, 0.01)
    with pytest.raises(ValueError, match=r"kl must be >= 0; got kl = -1\.0"):
        kl_inverse_bound(0.1, -1.0, 10, 0.01)
    with pytest.raises(ValueError, match=r"n must be a positive integer; got n = 0"):
        quadratic_bound(0.1, 0.0, 0, 0.01)
    with pytest.raises(ValueError, match=r"c must be >= 0; got c = -0\.5"):
        kl_inverse(0.1, -0.5)
    with pytest.raises(ValueError, match=r"objective must be one of .* got 'mean'"):
        optimize_posterior(np.full((3, 2), 0.5), 0.01, objective="mean")
