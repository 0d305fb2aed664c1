"""Rigorous enclosures of a reference trajectory (a Drake ``PiecewisePolynomial``) over time
intervals, by interval evaluation of each segment's polynomial (Horner, mean-value and Taylor
forms, intersected)."""

from __future__ import annotations

from math import comb

import numpy as np
from pydrake.trajectories import PiecewisePolynomial

from drake_funnels.funnels.arithmetic.interval_arithmetic import Interval


def segment_coefficients(traj: PiecewisePolynomial, derivative: int = 0) -> list[np.ndarray]:
    """Per segment, (rows, degree+1) ascending coefficients in local time t - t_start."""
    out = []
    for s in range(traj.get_number_of_segments()):
        rows = []
        for i in range(traj.rows()):
            poly = traj.getPolynomial(s, i, 0)
            for _ in range(derivative):
                poly = poly.Derivative(1)
            rows.append(np.atleast_1d(np.asarray(poly.GetCoefficients(), dtype=float)))
        deg = max(len(c) for c in rows)
        out.append(np.array([np.pad(c, (0, deg - len(c))) for c in rows]))
    return out


def _horner(c: Interval, tau: Interval) -> Interval:
    """Interval Horner evaluation of rows of ascending coefficients c (rows, deg+1) at each
    interval of tau (J,): (J, rows)."""
    value = Interval(
        np.broadcast_to(c.lo[:, -1], tau.lo.shape[:1] + (c.lo.shape[0],)).copy(),
        np.broadcast_to(c.hi[:, -1], tau.lo.shape[:1] + (c.lo.shape[0],)).copy(),
    )
    t = Interval(tau.lo[:, None], tau.hi[:, None])
    for k in range(c.lo.shape[1] - 2, -1, -1):
        value = value * t + Interval(c.lo[:, k], c.hi[:, k])
    return value


def _polyder(c: Interval) -> Interval:
    """The derivative's coefficients, enclosed (each product by an integer rounded outward)."""
    if c.lo.shape[1] == 1:
        return Interval(np.zeros_like(c.lo))
    return Interval(c.lo[:, 1:], c.hi[:, 1:]) * np.arange(1.0, c.lo.shape[1])[None, :]


def _taylor_form(c: Interval, mid: np.ndarray, offset: Interval) -> Interval:
    """``p(mid + o)`` over o in offset, as ``sum_j p^(j)(mid) / j! o^j``: each Taylor
    coefficient ``sum_{i >= j} C(i, j) c_i mid^(i - j)`` by Horner at the point mid (no
    dependency on the interval), the powers of the small offset taken exactly. Tight where the
    direct Horner form and the mean-value form are not: late in a segment of high degree, where
    both carry the coefficients' size times the interval's width (the drone's degree-9
    positions at t = 1 - 1/1024 s: 1.4 mm wide against a true range of 1e-11 m)."""
    degree = c.lo.shape[1] - 1
    point = Interval(mid)
    o = Interval(offset.lo[:, None], offset.hi[:, None])
    total = None
    for j in range(degree + 1):
        binomials = np.array([float(comb(i, j)) for i in range(j, degree + 1)])  # exact
        coeffs = Interval(c.lo[:, j:], c.hi[:, j:]) * binomials[None, :]
        term = _horner(coeffs, point) * (o**j)
        total = term if total is None else total + term
    return total


def enclose_reference(
    traj: PiecewisePolynomial, order: int, t_lo: np.ndarray, t_hi: np.ndarray
) -> Interval:
    """Encloses (r, r', ..., r^(order)) stacked, over each [t_lo[j], t_hi[j]].

    Each piece is the intersection of the direct interval Horner evaluation, the mean-value
    form ``p(t_mid) + p'([t]) ([t] - t_mid)`` and the Taylor form about ``t_mid``
    (``_taylor_form``: stays tight late in a segment, where Horner's dependency on the interval
    grows with t). The derivatives' coefficients are enclosed (``_polyder``). Returns an
    Interval of shape (J, rows * (order + 1)); intervals may span segments.
    """
    t_lo, t_hi = np.asarray(t_lo, dtype=float), np.asarray(t_hi, dtype=float)
    breaks = np.asarray(traj.get_segment_times())
    pieces_lo, pieces_hi = [], []
    coeffs0 = segment_coefficients(traj, 0)
    for d in range(order + 1):
        lo = np.full((len(t_lo), traj.rows()), np.inf)
        hi = np.full((len(t_lo), traj.rows()), -np.inf)
        for s, c0 in enumerate(coeffs0):
            c = Interval(c0)
            for _ in range(d):
                c = _polyder(c)
            a, b = breaks[s], breaks[s + 1]
            first, last = s == 0, s == len(coeffs0) - 1
            seg_lo = np.maximum(t_lo, a) if not first else t_lo
            seg_hi = np.minimum(t_hi, b) if not last else t_hi
            active = seg_lo <= seg_hi
            if not np.any(active):
                continue
            tau = Interval(seg_lo[active], seg_hi[active]) - a
            direct = _horner(c, tau)
            mid = Interval(tau.mid)
            slope = _horner(_polyder(c), tau)
            offset = Interval(tau.lo - tau.mid, tau.hi - tau.mid)
            offset = Interval(np.nextafter(offset.lo, -np.inf), np.nextafter(offset.hi, np.inf))
            centred = _horner(c, mid) + slope * Interval(offset.lo[:, None], offset.hi[:, None])
            value = direct.intersect(centred).intersect(_taylor_form(c, tau.mid, offset))
            lo[active] = np.minimum(lo[active], value.lo)
            hi[active] = np.maximum(hi[active], value.hi)
        pieces_lo.append(lo)
        pieces_hi.append(hi)
    return Interval(np.concatenate(pieces_lo, axis=1), np.concatenate(pieces_hi, axis=1))
