"""What the SOS method checks around its SDPs: the min/max branches over every output step
(interval arithmetic), the Taylor remainder's rate at a sample (interval arithmetic), and the
exact dynamics between samples (sampled, not a proof).

Shapes ``P`` (K+1, n, n) and levels ``rho`` (K+1,) on the output grid; ``gamma`` (d,) the
disturbance bound.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from drake_funnels.funnels.arithmetic.interval_arithmetic import Interval
from drake_funnels.funnels.interval.guards import check_guards
from drake_funnels.funnels.sos.config import SosFunnelConfig
from drake_funnels.funnels.sos.error_dynamics import SosErrorDynamics, columns


@dataclass
class _GuardHost:
    """What ``check_guards`` reads from its error dynamics."""

    n: int
    d: int
    guards: list


def prove_guards(ed: SosErrorDynamics, P, rho, step_half, gamma, r_cols, rdot_cols) -> float:
    """Proves every min/max branch ``g < limit`` (or ``> limit``) over each output step, with
    ``e`` in the hull of the ellipsoids at both ends (inside their boxes), ``w`` in W and the
    reference enclosed over the step, by the tighter of two interval forms:
    ``g(0) + grad g(box) z`` and ``g(0) + grad g(0) z + z' H(box) z / 2``, where the linear
    term in ``e`` is the ellipsoids' support in the midpoint gradient plus the gradient's
    radius times the box. Steps neither proves go to ``interval.guards.check_guards`` (box
    splitting, which raises ``SaturationError``). Returns the smallest slack."""
    n, d = ed.n, ed.d
    num = step_half.shape[0]
    e_box = [Interval(-step_half[:, i], step_half[:, i]) for i in range(n)]
    w_box = [Interval(np.full(num, -gamma[j]), np.full(num, gamma[j])) for j in range(d)]
    zero = [Interval(np.zeros(num))] * (n + d)
    z_half = np.concatenate([step_half, np.broadcast_to(gamma, (num, d))], axis=1)

    def stack(values):
        values = [Interval.lift(v) for v in values]
        lo = np.stack([np.broadcast_to(v.lo, (num,)) for v in values], 1)
        hi = np.stack([np.broadcast_to(v.hi, (num,)) for v in values], 1)
        return lo, hi

    def linear_spread(g_lo, g_hi):
        mid, rad = 0.5 * (g_lo + g_hi), 0.5 * (g_hi - g_lo)
        a = mid[:, :n]
        support = np.maximum(
            np.sqrt(rho[:-1] * np.einsum("ki,kij,kj->k", a, P[:-1], a)),
            np.sqrt(rho[1:] * np.einsum("ki,kij,kj->k", a, P[1:], a)),
        )
        return support + np.sum(rad * z_half, axis=1) + np.abs(mid[:, n:]) @ gamma

    smallest = np.inf
    failed = np.zeros(num, dtype=bool)
    for guard in ed.guards:
        g0_lo, g0_hi = stack([guard.value_interval(*zero, *r_cols, *rdot_cols)])
        first = linear_spread(*stack(guard.grad_interval(*e_box, *w_box, *r_cols, *rdot_cols)))
        second = linear_spread(*stack(guard.grad_interval(*zero, *r_cols, *rdot_cols)))
        H = [stack(row) for row in guard.hess_interval(*e_box, *w_box, *r_cols, *rdot_cols)]
        h_lo, h_hi = np.stack([h[0] for h in H], 1), np.stack([h[1] for h in H], 1)
        h_mag = np.maximum(np.abs(h_lo), np.abs(h_hi))  # (K, p, p)
        box_quad = np.einsum("ki,kij,kj->k", z_half, h_mag, z_half)
        ee = _quadratic_over_ellipsoids(P, rho, h_lo, h_hi, n)
        # the rest (every term with a w) on the box
        rest = box_quad - np.einsum("ki,kij,kj->k", step_half, h_mag[:, :n, :n], step_half)
        quad = np.minimum(box_quad, ee + rest)
        second = second + 0.5 * quad
        spread = np.minimum(first, second) * (1 + 1e-9) + 1e-12
        lo, hi = g0_lo[:, 0] - spread, g0_hi[:, 0] + spread
        slack = (guard.limit - hi) if guard.is_upper else (lo - guard.limit)
        failed |= slack <= 0
        smallest = min(smallest, float(slack.min()))
    if np.any(failed):
        index = np.flatnonzero(failed)
        check_guards(
            _GuardHost(n, d, ed.guards),
            Interval(-step_half[index], step_half[index]),
            Interval(-gamma, gamma),
            [c[index] for c in r_cols],
            [c[index] for c in rdot_cols],
        )
    return smallest


def _quadratic_over_ellipsoids(P, rho, h_lo, h_hi, n: int) -> np.ndarray:
    """Bound (K,) on e'He over the ellipsoids at both ends of each step, H in the e-block
    (first ``n`` rows and columns) of [h_lo, h_hi] (K, p, p):
    ``rho (|lambda|max(L'H_mid L) + || |L|' H_rad |L| ||_2)``, the larger of the two ends."""
    ee = []
    for Pe, re in ((P[:-1], rho[:-1]), (P[1:], rho[1:])):
        L = np.linalg.cholesky(Pe)
        mid = 0.5 * (h_lo + h_hi)[:, :n, :n]
        rad = 0.5 * (h_hi - h_lo)[:, :n, :n]
        core = np.abs(np.linalg.eigvalsh(np.swapaxes(L, 1, 2) @ mid @ L)).max(axis=1)
        absL = np.abs(L)
        extra = np.linalg.norm(np.swapaxes(absL, 1, 2) @ rad @ absL, ord=2, axis=(1, 2))
        ee.append(re * (core + extra))
    return np.maximum(*ee)


def remainder_rate(ed: SosErrorDynamics, P, rho, gamma, R, Rd) -> float:
    """Bound [1/s] on 2 |e'S delta| / rho on the ellipsoid's boundary, delta the Lagrange
    remainder of the Taylor expansion, over the ellipsoid's box (hull 0), W and the reference
    enclosure ``R``, ``Rd`` (intervals (k,))."""
    half = np.sqrt(rho * np.diag(P))
    e_box = [Interval(-half[i], half[i]) for i in range(ed.n)]
    w_box = [Interval(-gamma[j], gamma[j]) for j in range(ed.d)]
    derivs = ed.remainder_interval(
        *e_box, *w_box, *[R[j] for j in range(ed.k)], *[Rd[j] for j in range(ed.k)]
    )
    zmag = np.concatenate([half, gamma]) if not ed.constant_input else half
    delta = np.zeros(ed.n)
    for i, row in enumerate(derivs):
        for alpha, dv in zip(ed.multi_indices, row, strict=True):
            counts = np.bincount(alpha, minlength=len(zmag))
            fact = np.prod([math.factorial(c) for c in counts])
            delta[i] += float(np.max(Interval.lift(dv).mag)) / fact * np.prod(zmag**counts)
    delta *= 1 + 1e-12
    S = np.linalg.inv(P)
    return 2.0 * math.sqrt(max(delta @ np.abs(S) @ delta, 0.0) / rho)


def between_samples_check(
    ed: SosErrorDynamics, P, Pdot, rho, rate, ref, ref_rate, gamma, config: SosFunnelConfig
) -> dict:
    """max over sampled boundary points and disturbance corners of the exact V'/rho at every
    output time, against the rate in use there (sampled; not a proof)."""
    n = ed.n
    rng = np.random.default_rng(config.seed)
    u = rng.standard_normal((config.check_points, n))
    u = np.concatenate([u / np.linalg.norm(u, axis=1, keepdims=True), np.eye(n), -np.eye(n)])
    corners = np.array(list(itertools.product(*[(-g, g) for g in gamma])))
    worst = np.inf
    violations = 0
    for i in range(len(rho) - 1):
        L = np.linalg.cholesky(P[i])
        S = np.linalg.inv(P[i])
        e = np.sqrt(rho[i]) * u @ L.T  # (M, n) on the boundary
        E = np.repeat(e, len(corners), axis=0)
        W = np.tile(corners, (len(e), 1))
        f = ed.f_point(
            *columns(E),
            *columns(W),
            *[np.full(len(E), v) for v in ref[i]],
            *[np.full(len(E), v) for v in ref_rate[i]],
        )
        f = np.stack([np.broadcast_to(np.asarray(v, float), (len(E),)) for v in f], 1)
        Sdot = -S @ Pdot[i] @ S
        vdot = np.einsum("mi,ij,mj->m", E, Sdot, E) + 2 * np.einsum("mi,ij,mj->m", E, S, f)
        slack = rate[i] - vdot / rho[i]
        worst = min(worst, float(slack.min()))
        violations += int(np.count_nonzero(slack < 0))
    return {
        "smallest_slack": worst,
        "violations": violations,
        "points_per_time": int(len(u) * len(corners)),
    }
