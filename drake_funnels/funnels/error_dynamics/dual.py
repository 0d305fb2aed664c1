"""Interval duals: a value with its gradient and Hessian, in outward-rounded interval arithmetic.

A :class:`Dual` holds a node's value, gradient (p, K) and Hessian (its upper triangle,
(p (p + 1) / 2, K), see :func:`triangle`) as Intervals over K boxes, ``None`` where identically
zero. The operations here are those of forward-mode differentiation (:func:`dual_mul`,
:func:`dual_unary`, :func:`dual_power`) and of the mean-value tightening (:func:`tighten`), on
the fast products and sums :func:`fmul`, :func:`fadd` (rounded outward by
``funnels/arithmetic/rounding.py``'s constants, without ``Interval``'s allocations: the
Hessian arrays are large). ``funnels/arithmetic/dual_kernel.py`` compiles the same operations.
"""

from __future__ import annotations

import numpy as np

from drake_funnels.funnels.arithmetic.interval_arithmetic import (
    Interval,
    icos,
    isin,
    isqrt,
    unchecked_interval,
)
from drake_funnels.funnels.arithmetic.rounding import WIDEN_ABS, WIDEN_REL


class Dual:
    """Value, gradient (p, K) and Hessian (its upper triangle, (p (p + 1) / 2, K), see
    :func:`triangle`) as Intervals; None where identically 0."""

    __slots__ = ("v", "g", "H")

    def __init__(self, v, g=None, H=None):
        self.v, self.g, self.H = v, g, H


# -- outward-rounded interval operations on arrays -----------------------------------------
def fmul(a, b):
    """Interval product, rounded outward like ``Interval.__mul__`` but without its
    allocations (the Hessian arrays are large)."""
    p1, p2, p3, p4 = a.lo * b.lo, a.lo * b.hi, a.hi * b.lo, a.hi * b.hi
    lo = np.minimum(np.minimum(p1, p2), np.minimum(p3, p4))
    hi = np.maximum(np.maximum(p1, p2), np.maximum(p3, p4))
    return unchecked_interval(
        lo - (np.abs(lo) * WIDEN_REL + WIDEN_ABS), hi + (np.abs(hi) * WIDEN_REL + WIDEN_ABS)
    )


def fadd(a, b):
    """Interval sum, rounded outward (see :func:`fmul`)."""
    lo, hi = a.lo + b.lo, a.hi + b.hi
    return unchecked_interval(
        lo - (np.abs(lo) * WIDEN_REL + WIDEN_ABS), hi + (np.abs(hi) * WIDEN_REL + WIDEN_ABS)
    )


def add_opt(a, b):
    """:func:`fadd` of two terms either of which may be None (identically zero)."""
    if a is None:
        return b
    return a if b is None else fadd(a, b)


def isum(x, axis: int = 0):
    """Sum of an Interval along ``axis``, rounded outward."""
    m = x.lo.shape[axis]
    slack = (m + 2) * np.finfo(float).eps * np.maximum(np.abs(x.lo), np.abs(x.hi)).sum(axis=axis)
    return unchecked_interval(
        np.nextafter(x.lo.sum(axis=axis) - slack, -np.inf),
        np.nextafter(x.hi.sum(axis=axis) + slack, np.inf),
    )


def intersect(a, b):
    """a intersected with b where they overlap (both enclose the same quantity; where rounding
    left them disjoint, a is kept)."""
    lo, hi = np.maximum(a.lo, b.lo), np.minimum(a.hi, b.hi)
    bad = lo > hi
    if np.any(bad):
        lo, hi = np.where(bad, a.lo, lo), np.where(bad, a.hi, hi)
    return unchecked_interval(lo, hi)


def take(a, index):
    """The entries ``index`` of an Interval's leading axis."""
    return unchecked_interval(a.lo[index], a.hi[index])


def stack_bounds(xs: list, lo: bool) -> np.ndarray:
    """The lower (``lo``) or upper ends of a list of Intervals or numbers, broadcast to one
    shape and stacked along a new leading axis."""
    xs = [Interval.lift(x) for x in xs]
    shape = np.broadcast_shapes(*[np.shape(x.lo) for x in xs])
    return np.stack([np.broadcast_to(x.lo if lo else x.hi, shape) for x in xs])


def point_combination(P: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """``P z`` for z in the interval [lo, hi] (leading axis of length n), rounded outward:
    the sum of n products is exact up to ``n eps`` times the sum of their magnitudes."""
    pos, neg = np.maximum(P, 0.0), np.minimum(P, 0.0)
    out_lo = np.tensordot(pos, lo, axes=1) + np.tensordot(neg, hi, axes=1)
    out_hi = np.tensordot(pos, hi, axes=1) + np.tensordot(neg, lo, axes=1)
    slack = (
        (P.shape[1] + 2)
        * np.finfo(float).eps
        * np.tensordot(np.abs(P), np.maximum(np.abs(lo), np.abs(hi)), axes=1)
    )
    return np.nextafter(out_lo - slack, -np.inf), np.nextafter(out_hi + slack, np.inf)


# -- Hessians stored as their upper triangle -----------------------------------------------
_TRIANGLES: dict = {}


def triangle(p: int):
    """``(I, J, FULL)`` for Hessians stored as their upper triangle, (p (p + 1) / 2, K): entry
    t holds H[I[t], J[t]] (I <= J); ``H[FULL]`` is the full (p, p, K) array."""
    if p not in _TRIANGLES:
        I, J = np.triu_indices(p)
        full = np.empty((p, p), dtype=np.intp)
        full[I, J] = full[J, I] = np.arange(len(I))
        _TRIANGLES[p] = (I, J, full)
    return _TRIANGLES[p]


def full_hessian(H, p: int):
    """The full (p, p, K) Interval of a triangle-stored Hessian (:func:`triangle`)."""
    full = triangle(p)[2]
    return unchecked_interval(H.lo[full], H.hi[full])


# -- forward-mode differentiation ----------------------------------------------------------
def dual_mul(a: Dual, b: Dual, second: bool) -> Dual:
    """The product a b (with its Hessian when ``second``)."""
    v = fmul(a.v, b.v)
    g = add_opt(None if b.g is None else fmul(a.v, b.g), None if a.g is None else fmul(b.v, a.g))
    H = None
    if second:
        H = add_opt(
            None if b.H is None else fmul(a.v, b.H), None if a.H is None else fmul(b.v, a.H)
        )
        if a.g is not None and b.g is not None:
            # (a_i b_j + a_j b_i) on the triangle: the sum the full array's cross + cross'
            # forms, in the same order (so the same floating-point values)
            I, J, _ = triangle(a.g.lo.shape[0])
            cross = fadd(fmul(take(a.g, I), take(b.g, J)), fmul(take(a.g, J), take(b.g, I)))
            H = add_opt(H, cross)
    return Dual(v, g, H)


def dual_unary(u: Dual, value, d1, d2, second: bool) -> Dual:
    """f(u) with f(U) = value, f'(U) = d1, f''(U) = d2 (callables, evaluated lazily)."""
    if u.g is None:
        return Dual(value())
    f1 = d1()
    g = fmul(f1, u.g)
    H = None
    if second:
        I, J, _ = triangle(u.g.lo.shape[0])
        H = fmul(fmul(take(u.g, I), take(u.g, J)), d2())
        if u.H is not None:
            H = fadd(H, fmul(f1, u.H))
    return Dual(value(), g, H)


def dual_sin_cos(u: Dual, kind: str, second: bool) -> Dual:
    """``sin u`` (``kind`` "sin") or ``cos u`` ("cos")."""
    s = 1.0 if kind == "sin" else -1.0
    f, fp = (isin, icos) if kind == "sin" else (icos, isin)
    return dual_unary(
        u,
        lambda: f(u.v),
        lambda: fp(u.v) * s,
        lambda: -f(u.v),
        second,
    )


def _power(x, a_num: int, den: int):
    """x^(a_num / den), den in (1, 2)."""
    if den == 1:
        return x**a_num
    root = isqrt(x)
    out = root ** abs(a_num)
    return out.reciprocal() if a_num < 0 else out


def dual_power(u: Dual, num: int, den: int, second: bool) -> Dual:
    """``u^(num / den)``, den in (1, 2)."""
    if num == den:
        return u
    a = num / den
    return dual_unary(
        u,
        lambda: _power(u.v, num, den),
        lambda: _power(u.v, num - den, den) * a,
        lambda: _power(u.v, num - 2 * den, den) * (a * (a - 1.0)),
        second,
    )


def tighten(node: Dual, at_zero: Dual, Z, second: bool) -> None:
    """Intersects a node's value (and gradient) with its mean-value form about z = 0:
    ``u(z) in u(0) + grad u(Z) . Z`` and ``grad u(z) in grad u(0) + H_u(Z) Z`` for every z in
    the box Z (which holds 0, so the segment [0, z] lies in Z). ``grad u(Z)`` and
    ``H_u(Z)`` are this pass's enclosures over Z, ``u(0)``, ``grad u(0)`` the first pass's
    at z = 0 (with the reference over its own interval). Both sides enclose the true range,
    so does their intersection; later nodes then use the tighter ranges."""
    if node.g is None:
        return
    node.v = intersect(node.v, fadd(at_zero.v, isum(fmul(node.g, Z))))
    if second and node.H is not None:
        slope = isum(
            fmul(full_hessian(node.H, len(Z.lo)), unchecked_interval(Z.lo[None], Z.hi[None])),
            axis=1,
        )
        base = at_zero.g if at_zero.g is not None else unchecked_interval(np.zeros_like(slope.lo))
        node.g = intersect(node.g, fadd(base, slope))
