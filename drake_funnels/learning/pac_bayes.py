"""PAC-Bayes bounds for a finite policy set and the posterior that minimises them.

Notation follows the paper (Sec. "PAC-Bayes Generalization Guarantees"): ``costs`` is the
N x m matrix of funnel-sequence costs C(pi_i, E_j) in [0, 1] of m policies drawn from the
prior P0 on the N environments of the bound set S; ``C`` (length m) is its column mean; the
prior over the m policies is uniform, p0 = 1/m; a posterior p has empirical cost
C_S(p) = C p and regulariser

    R(p, p0) = (KL(p || p0) + log(2 sqrt(N) / delta)) / (2 N).

With probability at least 1 - delta over S ~ D^N, for every posterior p simultaneously,

    kl(C_S(p) || C_D(p)) <= 2 R                                (Maurer / PAC-Bayes-kl)
    C_D(p) <= (sqrt(C_S(p) + R) + sqrt(R))^2                   (the paper's eq. quad-pac-bound)

The first gives :func:`kl_inverse_bound`, the second (a relaxation of the first through
kl(q || p) >= (p - q)^2 / (2 p)) gives :func:`quadratic_bound`; the first is never larger.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from pydrake.solvers import ClarabelSolver, MathematicalProgram, SolverInterface
from scipy.optimize import brentq, minimize_scalar
from scipy.special import rel_entr, softmax

_EPS = float(np.finfo(float).eps)

KL_INVERSE_TOL = 1e-12
"""Default bisection tolerance of :func:`kl_inverse`: the returned value lies in
[sup, sup + tol] (up to rounding in evaluating kl)."""

PROBABILITY_SUM_TOL = 1e-9
"""How far from 1 the sum of a probability vector given to :func:`kl_divergence` may be."""


# ----------------------------------------------------------------------------- validation


def check_delta(delta: float) -> float:
    """Returns ``delta`` as a float after checking it lies in the open interval (0, 1)."""
    d = float(delta)
    if not 0.0 < d < 1.0:
        raise ValueError(f"delta must lie in (0, 1); got delta = {delta!r}")
    return d


def check_costs(costs) -> np.ndarray:
    """Returns ``costs`` as a float N x m array after checking shape, finiteness and range."""
    c = np.asarray(costs, dtype=float)
    if c.ndim != 2:
        raise ValueError(
            f"costs must be a 2-D array (N environments x m policies); got shape {c.shape}"
        )
    n, m = c.shape
    if n == 0:
        raise ValueError(f"costs has N = 0 environments (shape {c.shape})")
    if m == 0:
        raise ValueError(f"costs has m = 0 policies (shape {c.shape})")
    bad = ~np.isfinite(c)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise ValueError(f"costs must be finite; got costs[{i}, {j}] = {c[i, j]}")
    out = (c < 0.0) | (c > 1.0)
    if out.any():
        i, j = np.argwhere(out)[0]
        raise ValueError(f"costs must lie in [0, 1]; got costs[{i}, {j}] = {c[i, j]}")
    return c


def expected_cost(p, costs) -> np.ndarray:
    """``sum_i p_i costs[i, ...]``, the expected cost under the distribution ``p`` (m,) of
    costs (m, ...) in [0, 1].

    The sum is computed exactly as written and then rounded, so a value can leave [0, 1] by
    rounding alone: ``p @ ones`` may be ``1 + 2.2e-16`` for a ``p`` that sums to 1. Values
    within the dot product's rounding bound of [0, 1], ``(m + 2) eps`` (Higham's
    ``gamma_m`` for m non-negative terms, plus ``p``'s own normalisation), are clipped to it;
    anything further out raises, naming the value.
    """
    p = np.asarray(p, dtype=float)
    c = np.asarray(costs, dtype=float)
    if p.ndim != 1 or c.ndim < 1 or c.shape[0] != p.size:
        raise ValueError(f"need p (m,) and costs (m, ...), got {p.shape} and {c.shape}")
    for name, a in (("p", p), ("costs", c)):
        bad = ~np.isfinite(a) | (a < 0.0) | (a > 1.0)
        if bad.any():
            index = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(
                f"{name} must lie in [0, 1]; got {name}{list(index)} = {float(a[index])!r}"
            )
    return clip_rounding_to_unit(np.tensordot(p, c, axes=1), (p.size + 2) * _EPS, "p @ costs")


def clip_rounding_to_unit(values, tolerance: float, name: str = "value") -> np.ndarray:
    """``values`` clipped to [0, 1] where they lie within ``tolerance`` of it (rounding of a
    computation whose exact result is in [0, 1]); a value further out, or NaN, raises a
    ValueError naming it."""
    v = np.asarray(values, dtype=float)
    if not 0.0 <= tolerance < 1e-6:
        raise ValueError(f"tolerance must be a rounding bound in [0, 1e-6); got {tolerance!r}")
    bad = ~np.isfinite(v) | (v < -tolerance) | (v > 1.0 + tolerance)
    if bad.any():
        index = tuple(int(i) for i in np.argwhere(bad)[0]) if v.ndim else ()
        raise ValueError(
            f"{name} must lie in [0, 1] (up to rounding, {tolerance:.3g}); got "
            f"{name}{list(index) if index else ''} = {float(v[index])!r}"
        )
    return np.clip(v, 0.0, 1.0)


def _check_unit(name: str, x) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if not np.all((a >= 0.0) & (a <= 1.0)):
        raise ValueError(f"{name} must lie in [0, 1]; got {name} = {x!r}")
    return a


def _check_n(n) -> int:
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise ValueError(f"n must be a positive integer; got n = {n!r}")
    return int(n)


def _check_kl(kl) -> float:
    k = float(kl)
    if not k >= 0.0:  # also refuses NaN
        raise ValueError(f"kl must be >= 0; got kl = {kl!r}")
    return k


# ----------------------------------------------------------------------------- divergences


def kl_divergence(p, p0) -> float:
    """KL(p || p0) = sum_i p_i log(p_i / p0_i) of two discrete distributions, in nats.

    Terms with p_i = 0 contribute 0; a term with p_i > 0 and p0_i = 0 makes it inf. Both must
    be probability vectors: entries finite and >= 0, summing to 1 within
    ``PROBABILITY_SUM_TOL`` (rounding of a normalisation).
    """
    p = np.asarray(p, dtype=float)
    p0 = np.asarray(p0, dtype=float)
    if p.shape != p0.shape or p.ndim != 1:
        raise ValueError(f"p and p0 must be 1-D of equal length; got {p.shape} and {p0.shape}")
    for name, a in (("p", p), ("p0", p0)):
        bad = ~np.isfinite(a) | (a < 0.0)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"{name} must be finite and non-negative; got {name}[{i}] = {float(a[i])!r}"
            )
        total = float(a.sum())
        if not abs(total - 1.0) <= PROBABILITY_SUM_TOL:
            raise ValueError(
                f"{name} must be a probability vector summing to 1 (within "
                f"{PROBABILITY_SUM_TOL:g}); got sum({name}) = {total!r}"
            )
    return float(rel_entr(p, p0).sum())


def kl_bernoulli(q, p):
    """kl(q || p) between Bernoulli(q) and Bernoulli(p), in nats (broadcasts over arrays)."""
    q = _check_unit("q", q)
    p = _check_unit("p", p)
    out = rel_entr(q, p) + rel_entr(1.0 - q, 1.0 - p)
    return float(out) if out.ndim == 0 else out


def kl_inverse(q: float, c: float, tol: float = KL_INVERSE_TOL) -> float:
    """sup{p in [q, 1] : kl(q || p) <= c}, computed by bisection.

    The bisection keeps an upper end ``hi`` with kl(q || hi) > c (or hi = 1) and returns it
    once the bracket is narrower than ``tol``: the result lies in [sup, sup + tol], so it is
    never below the true supremum (up to rounding in evaluating kl).
    """
    q = float(_check_unit("q", q))
    c = float(c)
    if not c >= 0.0:
        raise ValueError(f"c must be >= 0; got c = {c!r}")
    if not tol > 0.0:
        raise ValueError(f"tol must be > 0; got tol = {tol!r}")
    lo, hi = q, 1.0
    if kl_bernoulli(q, hi) <= c:
        return 1.0
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if mid <= lo or mid >= hi:  # the bracket is down to adjacent floats
            break
        if kl_bernoulli(q, mid) <= c:
            lo = mid
        else:
            hi = mid
    return hi


# ----------------------------------------------------------------------------- bounds


def _confidence_term(n: int, delta: float) -> float:
    """log(2 sqrt(N) / delta)."""
    return math.log(2.0 * math.sqrt(n) / delta)


def regularizer(kl: float, n: int, delta: float) -> float:
    """R = (KL + log(2 sqrt(N) / delta)) / (2 N), the paper's eq. (R)."""
    n, delta, kl = _check_n(n), check_delta(delta), _check_kl(kl)
    return (kl + _confidence_term(n, delta)) / (2.0 * n)


def quadratic_bound(emp_cost: float, kl: float, n: int, delta: float) -> float:
    """The paper's bound on the true expected cost: (sqrt(C_S + R) + sqrt(R))^2."""
    c = float(_check_unit("emp_cost", emp_cost))
    r = regularizer(kl, n, delta)
    return (math.sqrt(c + r) + math.sqrt(r)) ** 2


def kl_inverse_bound(emp_cost: float, kl: float, n: int, delta: float) -> float:
    """The PAC-Bayes-kl bound kl^-1(C_S, (KL + log(2 sqrt(N) / delta)) / N); the tighter one."""
    c = float(_check_unit("emp_cost", emp_cost))
    return kl_inverse(c, 2.0 * regularizer(kl, n, delta))


_BOUNDS = {"quadratic": quadratic_bound, "kl_inverse": kl_inverse_bound}


# ----------------------------------------------------------------------------- posterior


@dataclass(frozen=True)
class PosteriorResult:
    """A posterior over the m policies and the bounds certified from it.

    ``kl``, ``emp_cost`` and both bounds are recomputed from ``p`` itself (clipped at zero
    and re-normalised), never taken from the solver's objective.
    """

    p: np.ndarray
    """Posterior probabilities of the m policies (read-only)."""
    kl: float
    """KL(p || p0) with p0 uniform, in nats."""
    emp_cost: float
    """Empirical cost C_S(p) = C p on the bound set."""
    quadratic_bound: float
    """The paper's bound (sqrt(C_S + R) + sqrt(R))^2 at ``delta``."""
    kl_inverse_bound: float
    """The PAC-Bayes-kl bound at ``delta`` (never larger than the quadratic one)."""
    delta: float
    """The confidence parameter both bounds were computed at."""
    n: int
    """Number of environments N."""
    m: int
    """Number of policies m."""
    objective: str
    """The bound that was minimised: "quadratic" or "kl_inverse"."""
    solver: str
    """Name of the Drake solver of the inner relative-entropy programs."""
    gibbs_lambda: float
    """lambda of the Gibbs posterior p0 exp(-lambda C) / Z with the same empirical cost as p."""
    gibbs_tv: float
    """Total-variation distance between p and that Gibbs posterior (the analytic optimum of
    the inner program); a check on the solver."""
    n_solves: int
    """Number of inner convex programs solved."""
    n_failed: int
    """Number of those the solver reported as not solved (their candidates are skipped)."""
    solve_time_s: float
    """Wall time spent inside the solver."""
    total_time_s: float
    """Wall time of :func:`optimize_posterior`."""


def gibbs_posterior(policy_costs, lam: float) -> np.ndarray:
    """The Gibbs posterior p_i proportional to exp(-lam C_i) (uniform prior); lam >= 0, may
    be inf."""
    if isinstance(lam, bool) or not isinstance(lam, int | float | np.integer | np.floating):
        raise TypeError(f"lam must be a real number; got lam = {lam!r}")
    if not lam >= 0.0:  # also refuses NaN
        raise ValueError(f"lam must be >= 0 (inf allowed); got lam = {lam!r}")
    c = np.asarray(policy_costs, dtype=float)
    if c.ndim != 1 or c.size == 0:
        raise ValueError(f"policy_costs must be a non-empty vector; got shape {c.shape}")
    bad = ~np.isfinite(c)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"policy_costs must be finite; got policy_costs[{i}] = {float(c[i])!r}")
    if np.isinf(lam):
        p = (c == c.min()).astype(float)
        return p / p.sum()
    return softmax(-lam * c)


def gibbs_lambda_for(policy_costs, emp_cost: float) -> float:
    """The lambda >= 0 whose Gibbs posterior has empirical cost ``emp_cost`` (inf at min C)."""
    c = np.asarray(policy_costs, dtype=float)
    lo_c, mean_c = c.min(), c.mean()
    if emp_cost >= mean_c:
        return 0.0
    if emp_cost <= lo_c:
        return math.inf

    def g(lam):
        return float(c @ gibbs_posterior(c, lam)) - emp_cost

    hi = 1.0 / (c.max() - lo_c)
    while g(hi) > 0.0:
        hi *= 2.0
        if hi > 1e300:
            return math.inf
    return brentq(g, 0.0, hi, xtol=1e-12 * hi, rtol=1e-14)


class _RelativeEntropyProgram:
    """min_p KL(p || p0) s.t. C p <= L, sum p = 1, 0 <= p <= 1, built once and re-solved.

    KL is written with one exponential cone per policy: (p0_i, p_i, -t_i) in K_exp, i.e.
    t_i >= p_i log(p_i / p0_i), and the cost is sum_i t_i. For L <= mean C the minimiser
    meets C p = L, so the inequality is the program "C p = L" with a strict interior.
    """

    def __init__(self, policy_costs: np.ndarray, solver: SolverInterface):
        m = policy_costs.size
        self.prog = MathematicalProgram()
        self.p = self.prog.NewContinuousVariables(m, "p")
        t = self.prog.NewContinuousVariables(m, "t")
        self.prog.AddLinearEqualityConstraint(np.ones((1, m)), np.ones(1), self.p)
        self.prog.AddBoundingBoxConstraint(0.0, 1.0, self.p)
        self.emp = self.prog.AddLinearConstraint(
            policy_costs.reshape(1, m), np.array([-np.inf]), np.array([policy_costs.mean()]), self.p
        )
        a = np.asfortranarray([[0.0, 0.0], [1.0, 0.0], [0.0, -1.0]])
        b = np.array([1.0 / m, 0.0, 0.0])
        for i in range(m):
            self.prog.AddExponentialConeConstraint(a, b, np.array([self.p[i], t[i]]))
        self.prog.AddLinearCost(np.ones(m), 0.0, t)
        self.solver = solver
        self.solve_time_s = 0.0
        self.n_solves = 0
        self.n_failed = 0

    def solve(self, emp_cost: float) -> np.ndarray | None:
        """Posterior (clipped, re-normalised) for C p <= emp_cost, or None if not solved."""
        self.emp.evaluator().set_bounds(np.array([-np.inf]), np.array([emp_cost]))
        t0 = time.perf_counter()
        result = self.solver.Solve(self.prog)
        self.solve_time_s += time.perf_counter() - t0
        self.n_solves += 1
        p = result.GetSolution(self.p)
        if not result.is_success() or not np.all(np.isfinite(p)):
            self.n_failed += 1
            return None
        p = np.clip(p, 0.0, None)
        total = p.sum()
        if not total > 0.0:
            self.n_failed += 1
            return None
        return p / total


def optimize_posterior(
    costs,
    delta: float,
    *,
    objective: str = "quadratic",
    n_grid: int = 17,
    refine_xtol: float = 1e-5,
    solver: SolverInterface | None = None,
) -> PosteriorResult:
    """Minimises a PAC-Bayes bound over posteriors p on the m policies (uniform prior p0).

    Both bounds increase in C_S(p) and in KL(p || p0), so the optimum lies on the curve
    L -> min{KL(p || p0) : C p = L}, L in [min C, mean C]. The outer search evaluates
    L = min C + s (mean C - min C) on ``n_grid`` equally spaced s in [0, 1] and then refines
    around the best grid point with bounded Brent (``refine_xtol`` in s): the bound along the
    curve is not known to be unimodal, hence the grid. Each interior L is a Drake
    relative-entropy program (exponential cones); the end points are solved exactly
    (s = 1: p = p0; s = 0: p uniform on the cheapest policies). Every candidate is scored by
    the bound recomputed from its p, and the best one is returned.

    Args:
        costs: N x m matrix of costs in [0, 1] (environments x policies).
        delta: confidence parameter in (0, 1) the bounds are computed at.
        objective: the bound to minimise, "quadratic" (the paper's) or "kl_inverse".
        n_grid: number of grid points in s, >= 3.
        refine_xtol: tolerance in s of the local refinement.
        solver: a Drake solver with exponential-cone support (default ClarabelSolver).
    """
    t_start = time.perf_counter()
    c = check_costs(costs)
    delta = check_delta(delta)
    if objective not in _BOUNDS:
        raise ValueError(f"objective must be one of {sorted(_BOUNDS)}; got {objective!r}")
    if int(n_grid) != n_grid or n_grid < 3:
        raise ValueError(f"n_grid must be an integer >= 3; got n_grid = {n_grid!r}")
    bound = _BOUNDS[objective]
    n, m = c.shape
    policy_costs = c.mean(axis=0)
    p0 = np.full(m, 1.0 / m)
    solver = ClarabelSolver() if solver is None else solver
    solver_name = solver.solver_id().name()

    def score(p: np.ndarray) -> float:
        emp = float(expected_cost(p, policy_costs))
        return bound(emp, kl_divergence(p, p0), n, delta)

    # Candidates: (score, p). p = p0 is exact at s = 1 and is the answer for equal costs.
    best = [score(p0), p0]
    lo_c, mean_c = float(policy_costs.min()), float(policy_costs.mean())
    program = None
    if policy_costs.max() > lo_c:
        program = _RelativeEntropyProgram(policy_costs, solver)
        cache: dict[float, float] = {}

        def along_curve(s: float) -> float:
            if s in cache:
                return cache[s]
            if s <= 0.0:
                p = gibbs_posterior(policy_costs, math.inf)
            elif s >= 1.0:
                p = p0
            else:
                p = program.solve(lo_c + s * (mean_c - lo_c))
            value = math.inf if p is None else score(p)
            if value < best[0]:
                best[:] = [value, p]
            cache[s] = value
            return value

        grid = np.linspace(0.0, 1.0, int(n_grid))
        values = [along_curve(float(s)) for s in grid]
        k = int(np.argmin(values))
        lo_s, hi_s = grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)]
        minimize_scalar(
            along_curve, bounds=(lo_s, hi_s), method="bounded", options={"xatol": refine_xtol}
        )

    p = np.array(best[1], dtype=float)
    emp = float(expected_cost(p, policy_costs))
    kl = kl_divergence(p, p0)
    lam = gibbs_lambda_for(policy_costs, float(policy_costs @ p))
    gibbs_tv = 0.5 * float(np.abs(p - gibbs_posterior(policy_costs, lam)).sum())
    p.setflags(write=False)
    return PosteriorResult(
        p=p,
        kl=kl,
        emp_cost=emp,
        quadratic_bound=quadratic_bound(emp, kl, n, delta),
        kl_inverse_bound=kl_inverse_bound(emp, kl, n, delta),
        delta=delta,
        n=n,
        m=m,
        objective=objective,
        solver=solver_name,
        gibbs_lambda=lam,
        gibbs_tv=gibbs_tv,
        n_solves=0 if program is None else program.n_solves,
        n_failed=0 if program is None else program.n_failed,
        solve_time_s=0.0 if program is None else program.solve_time_s,
        total_time_s=time.perf_counter() - t_start,
    )
