"""Times the PAC-Bayes posterior program against a scipy baseline in the same process.

The paper's size: N = 4000 bound environments, m = 40 policies, delta = 0.01. Costs are
1 - k/K with K = 10 (values in {0, 0.1, ..., 1}); policy j's mean cost is drawn in
[0.1, 0.3].

    .venv/bin/python tools/bench_pac_bayes.py --n 4000 --m 40 --repeats 5
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.optimize import minimize
from scipy.special import rel_entr

from drake_funnels import cli


def random_costs(rng: np.random.Generator, n: int, m: int) -> np.ndarray:
    """N x m costs in {0, 0.1, ..., 1}; policy means drawn uniformly in [0.1, 0.3]."""
    mu = rng.uniform(0.1, 0.3, m)
    return rng.binomial(10, mu, size=(n, m)) / 10.0


def slsqp_posterior(costs: np.ndarray, delta: float) -> np.ndarray:
    """Baseline: scipy SLSQP on the simplex minimising the quadratic bound directly, from p0.

    The KL gradient log(p / p0) + 1 is unbounded at p = 0, so p is kept >= 1e-12.
    """
    n, m = costs.shape
    c = costs.mean(axis=0)
    p0 = np.full(m, 1.0 / m)
    log_term = np.log(2.0 * np.sqrt(n) / delta)

    def f_and_grad(p):
        kl = float(rel_entr(p, p0).sum())
        r = (kl + log_term) / (2.0 * n)
        emp = float(c @ p)
        a, b = np.sqrt(emp + r), np.sqrt(r)
        value = (a + b) ** 2
        # d/d emp and d/d r of (a + b)^2.
        d_emp = (a + b) / a
        d_r = (a + b) * (1.0 / a + 1.0 / b)
        grad = d_emp * c + d_r * (np.log(p / p0) + 1.0) / (2.0 * n)
        return value, grad

    res = minimize(
        f_and_grad,
        p0,
        jac=True,
        method="SLSQP",
        bounds=[(1e-12, 1.0)] * m,
        constraints=[{"type": "eq", "fun": lambda p: p.sum() - 1.0, "jac": lambda p: np.ones(m)}],
        options={"ftol": 1e-12, "maxiter": 1000},
    )
    p = np.clip(res.x, 0.0, None)
    return p / p.sum()


def certify(costs: np.ndarray, p: np.ndarray, delta: float) -> tuple[float, float, float, float]:
    """(quadratic bound, kl-inverse bound, KL, C_S(p)) recomputed from p."""
    # Here, not at the top: --help imports no Drake.
    from drake_funnels.learning.pac_bayes import (
        expected_cost,
        kl_divergence,
        kl_inverse_bound,
        quadratic_bound,
    )

    n, m = costs.shape
    emp = float(expected_cost(p, costs.mean(axis=0)))
    kl = kl_divergence(p, np.full(m, 1.0 / m))
    return quadratic_bound(emp, kl, n, delta), kl_inverse_bound(emp, kl, n, delta), kl, emp


def build_parser() -> argparse.ArgumentParser:
    """The command line (standard library only: ``--help`` imports no Drake)."""
    parser = cli.argument_parser(__doc__)
    parser.add_argument("--n", type=int, default=4000, help="environments N")
    parser.add_argument("--m", type=int, default=40, help="policies m")
    parser.add_argument("--delta", type=float, default=0.01, help="confidence parameter")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs of each (best kept)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random costs")
    return parser


def main(argv=None):
    """Times both (module docstring) and prints the table."""
    args = build_parser().parse_args(argv)
    # Here, not at the top: --help imports no Drake.
    from drake_funnels.learning.pac_bayes import optimize_posterior

    costs = random_costs(np.random.default_rng(args.seed), args.n, args.m)
    optimize_posterior(costs, args.delta)  # warm-up: imports, first solver call

    drake_times, result = [], None
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        result = optimize_posterior(costs, args.delta)
        drake_times.append(time.perf_counter() - t0)
    scipy_times, p_scipy = [], None
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        p_scipy = slsqp_posterior(costs, args.delta)
        scipy_times.append(time.perf_counter() - t0)

    t_drake, t_scipy = min(drake_times), min(scipy_times)
    rows = [
        (f"Drake {result.solver} + L-search", t_drake, *certify(costs, result.p, args.delta)),
        ("scipy SLSQP on simplex", t_scipy, *certify(costs, p_scipy, args.delta)),
    ]
    print(f"N = {args.n}, m = {args.m}, delta = {args.delta}, best of {args.repeats} runs")
    header = f"{'method':<32}{'time [s]':>10}{'quad bound':>13}{'kl-inv bound':>14}"
    print(header + f"{'KL':>9}{'C_S(p)':>10}")
    for name, t, qb, kb, kl, emp in rows:
        print(f"{name:<32}{t:>10.4f}{qb:>13.7f}{kb:>14.7f}{kl:>9.4f}{emp:>10.6f}")
    print(
        f"time ratio scipy / Drake = {t_scipy / t_drake:.2f}; Drake: {result.n_solves} "
        f"programs, {result.solve_time_s:.4f} s in the solver; Gibbs TV = {result.gibbs_tv:.1e}"
    )


if __name__ == "__main__":
    main()
