"""Vectorised interval arithmetic with outward rounding, for rigorous enclosures.

An ``Interval`` holds numpy arrays ``lo <= hi`` (any shape; operations broadcast). Every
result is rounded outward:

* ``+ - * /`` and ``sqrt`` are correctly rounded in IEEE 754 double precision, so moving each
  end one ulp outward (``np.nextafter``) encloses the exact result.
* ``sin cos tan atan atan2`` come from the platform's libm, which is not correctly rounded;
  each end is moved ``LIBM_ULPS`` = 4 ulps outward. glibc documents at most 1-2 ulp of error
  for these functions on x86_64/aarch64; the 4-ulp inflation is the documented assumption on
  which the rigour of transcendental enclosures rests. ``tests/test_libm_accuracy.py`` checks
  it (and ``**``'s) against Arb for the call paths used; with AVX-512, numpy's ``tan arctan
  arctan2 power`` are its own SIMD code, not libm.

Intervals plug into ``sympy.lambdify`` through ``LAMBDIFY_MODULE``, so expressions generated
from a Drake Diagram are evaluated over boxes without being rewritten by hand.
"""

from __future__ import annotations

import numpy as np

LIBM_ULPS = 4
_INF = np.inf


def _down(x):
    return np.nextafter(x, -_INF)


def _up(x):
    return np.nextafter(x, _INF)


def down_libm(x):
    """A lower bound of the exact value of a libm result x (``LIBM_ULPS`` ulps below it)."""
    return x - LIBM_ULPS * np.spacing(np.abs(x)) - 5e-324


def up_libm(x):
    """An upper bound of the exact value of a libm result x (``LIBM_ULPS`` ulps above it)."""
    return x + LIBM_ULPS * np.spacing(np.abs(x)) + 5e-324


def _new(lo, hi) -> Interval:
    """Internal constructor without validation (results of outward-rounded operations; NaN
    is checked where intervals leave this module, see ``check_finite``)."""
    obj = object.__new__(Interval)
    obj.lo, obj.hi = lo, hi
    return obj


def unchecked_interval(lo, hi=None) -> Interval:
    """``[lo, hi]`` (``hi = lo`` when None) from float arrays known to be ordered and free of
    NaN (the ends of outward-rounded operations), without ``Interval``'s conversion and
    checks."""
    obj = object.__new__(Interval)
    obj.lo, obj.hi = lo, lo if hi is None else hi
    return obj


def check_finite(x: Interval, what: str = "interval") -> Interval:
    """Raises if an enclosure contains NaN (an undefined operation somewhere upstream)."""
    if np.isnan(x.lo).any() or np.isnan(x.hi).any():
        raise ValueError(f"{what} is NaN: an operation was undefined over the box")
    return x


class Interval:
    """[lo, hi] elementwise."""

    __slots__ = ("lo", "hi")
    __array_priority__ = 1000  # numpy scalars defer to our reflected operators

    def __init__(self, lo, hi=None):
        lo = np.asarray(lo, dtype=float)
        hi = lo if hi is None else np.asarray(hi, dtype=float)
        if np.any(np.isnan(lo)) or np.any(np.isnan(hi)):
            raise ValueError("interval bounds are NaN")
        self.lo, self.hi = lo, hi

    # construction -----------------------------------------------------------------------
    @staticmethod
    def lift(x) -> Interval:
        if isinstance(x, Interval):
            return x
        a = np.asarray(x, dtype=float)
        if np.isnan(a).any():
            raise ValueError("interval bounds are NaN")
        return _new(a, a)

    @property
    def mid(self):
        return 0.5 * (self.lo + self.hi)

    @property
    def rad(self):
        return 0.5 * (self.hi - self.lo)

    @property
    def mag(self):
        return np.maximum(np.abs(self.lo), np.abs(self.hi))

    def __getitem__(self, key) -> Interval:
        return _new(self.lo[key], self.hi[key])

    def __repr__(self):
        return f"Interval(lo={self.lo}, hi={self.hi})"

    def contains(self, x) -> np.ndarray:
        return (self.lo <= x) & (x <= self.hi)

    def subset_of(self, other: Interval) -> np.ndarray:
        return (self.lo >= other.lo) & (self.hi <= other.hi)

    def hull(self, other) -> Interval:
        other = Interval.lift(other)
        return _new(np.minimum(self.lo, other.lo), np.maximum(self.hi, other.hi))

    def intersect(self, other: Interval) -> Interval:
        lo, hi = np.maximum(self.lo, other.lo), np.minimum(self.hi, other.hi)
        if np.any(lo > hi):
            raise ValueError("empty intersection of two enclosures: an enclosure is wrong")
        return _new(lo, hi)

    # arithmetic ------------------------------------------------------------------------
    def __neg__(self):
        return _new(-self.hi, -self.lo)

    def __pos__(self):
        return self

    def __add__(self, other):
        other = Interval.lift(other)
        return _new(_down(self.lo + other.lo), _up(self.hi + other.hi))

    __radd__ = __add__

    def __sub__(self, other):
        other = Interval.lift(other)
        return _new(_down(self.lo - other.hi), _up(self.hi - other.lo))

    def __rsub__(self, other):
        return Interval.lift(other) - self

    def __mul__(self, other):
        other = Interval.lift(other)
        p = np.stack(
            np.broadcast_arrays(
                self.lo * other.lo, self.lo * other.hi, self.hi * other.lo, self.hi * other.hi
            )
        )
        return _new(_down(p.min(axis=0)), _up(p.max(axis=0)))

    __rmul__ = __mul__

    def reciprocal(self):
        if np.any((self.lo <= 0) & (self.hi >= 0)):
            raise ValueError("interval division by an interval containing zero")
        return _new(_down(1.0 / self.hi), _up(1.0 / self.lo))

    def __truediv__(self, other):
        other = Interval.lift(other)
        if np.any((other.lo <= 0) & (other.hi >= 0)):
            raise ValueError("interval division by an interval containing zero")
        q = np.stack(
            np.broadcast_arrays(
                self.lo / other.lo, self.lo / other.hi, self.hi / other.lo, self.hi / other.hi
            )
        )
        return _new(_down(q.min(axis=0)), _up(q.max(axis=0)))

    def __rtruediv__(self, other):
        return Interval.lift(other) / self

    def __pow__(self, exponent):
        if isinstance(exponent, Interval):
            raise TypeError("interval exponents are not supported")
        e = float(exponent)
        if e.is_integer():
            k = int(e)
            if k == 0:
                return _new(np.ones_like(self.lo), np.ones_like(self.hi))
            if k < 0:
                return (self ** (-k)).reciprocal()
            if k == 1:
                return self
            if k % 2 == 0:
                m = self.mag
                low = np.where(
                    (self.lo <= 0) & (self.hi >= 0),
                    0.0,
                    np.minimum(np.abs(self.lo), np.abs(self.hi)),
                )
                result = Interval(low, m)
                for _ in range(k // 2 - 1):
                    result = result * Interval(low, m)
                lo2 = _down(low * low)
                hi2 = _up(m * m)
                base = Interval(np.maximum(lo2, 0.0), hi2)
                out = base
                for _ in range(k // 2 - 1):
                    out = out * base
                return _new(np.maximum(out.lo, 0.0), out.hi)
            out = self
            for _ in range(k - 1):
                out = out * self
            return out
        # non-integer power: defined for positive bases, monotone in the base
        if np.any(self.lo <= 0):
            raise ValueError("non-integer power of an interval that is not positive")
        a, b = self.lo**e, self.hi**e
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        return _new(down_libm(lo), up_libm(hi))


# elementary functions ------------------------------------------------------------------
def isqrt(x):
    x = Interval.lift(x)
    if np.any(x.lo < 0):
        raise ValueError(f"sqrt of an interval reaching below zero (lo = {x.lo.min()})")
    return _new(_down(np.sqrt(x.lo)), _up(np.sqrt(x.hi)))


def _contains_point(x: Interval, offset: float) -> np.ndarray:
    """Whether [lo, hi] contains offset + 2 pi k for some integer k (conservative)."""
    two_pi = 2.0 * np.pi
    k_lo = np.ceil((x.lo - offset) / two_pi - 1e-9)
    return k_lo * two_pi + offset <= x.hi + 1e-9 * np.maximum(1.0, np.abs(x.hi))


def isin(x):
    x = Interval.lift(x)
    a, b = np.sin(x.lo), np.sin(x.hi)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    wide = (x.hi - x.lo) >= 2 * np.pi
    hi = np.where(wide | _contains_point(x, 0.5 * np.pi), 1.0, hi)
    lo = np.where(wide | _contains_point(x, -0.5 * np.pi), -1.0, lo)
    return _new(np.maximum(down_libm(lo), -1.0), np.minimum(up_libm(hi), 1.0))


def icos(x):
    x = Interval.lift(x)
    a, b = np.cos(x.lo), np.cos(x.hi)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    wide = (x.hi - x.lo) >= 2 * np.pi
    hi = np.where(wide | _contains_point(x, 0.0), 1.0, hi)
    lo = np.where(wide | _contains_point(x, np.pi), -1.0, lo)
    return _new(np.maximum(down_libm(lo), -1.0), np.minimum(up_libm(hi), 1.0))


def itan(x):
    x = Interval.lift(x)
    if np.any(x.lo <= -0.5 * np.pi + 1e-9) or np.any(x.hi >= 0.5 * np.pi - 1e-9):
        raise ValueError("tan over an interval outside (-pi/2, pi/2)")
    return _new(down_libm(np.tan(x.lo)), up_libm(np.tan(x.hi)))


def iatan(x):
    x = Interval.lift(x)
    return _new(down_libm(np.arctan(x.lo)), up_libm(np.arctan(x.hi)))


def iatan2(y, x):
    """atan2 for x > 0 (monotone in y; corners bound it, see module tests)."""
    y, x = Interval.lift(y), Interval.lift(x)
    if np.any(x.lo <= 0):
        raise ValueError("interval atan2 needs x > 0 over the whole box")
    c = np.stack(
        np.broadcast_arrays(
            np.arctan2(y.lo, x.lo),
            np.arctan2(y.lo, x.hi),
            np.arctan2(y.hi, x.lo),
            np.arctan2(y.hi, x.hi),
        )
    )
    return _new(down_libm(c.min(axis=0)), up_libm(c.max(axis=0)))


def imin(*args):
    args = [Interval.lift(a) for a in args]
    lo, hi = args[0].lo, args[0].hi
    for a in args[1:]:
        lo, hi = np.minimum(lo, a.lo), np.minimum(hi, a.hi)
    return _new(lo, hi)


def imax(*args):
    args = [Interval.lift(a) for a in args]
    lo, hi = args[0].lo, args[0].hi
    for a in args[1:]:
        lo, hi = np.maximum(lo, a.lo), np.maximum(hi, a.hi)
    return _new(lo, hi)


def iabs(x):
    x = Interval.lift(x)
    lo = np.where((x.lo <= 0) & (x.hi >= 0), 0.0, np.minimum(np.abs(x.lo), np.abs(x.hi)))
    return _new(lo, x.mag)


LAMBDIFY_MODULE = {
    "sin": isin,
    "cos": icos,
    "tan": itan,
    "atan": iatan,
    "arctan": iatan,
    "atan2": iatan2,
    "arctan2": iatan2,
    "sqrt": isqrt,
    "Min": imin,
    "Max": imax,
    "amin": imin,
    "amax": imax,
    "Abs": iabs,
    "abs": iabs,
    "pi": np.pi,
}


def interval_matvec(m_lo, m_hi, v: Interval) -> Interval:
    """Interval matrix (..., n, p) times interval vector (..., p), rounded outward."""
    a = np.stack(
        [
            m_lo * v.lo[..., None, :],
            m_lo * v.hi[..., None, :],
            m_hi * v.lo[..., None, :],
            m_hi * v.hi[..., None, :],
        ]
    )
    lo, hi = a.min(axis=0), a.max(axis=0)
    p = lo.shape[-1]
    # Summation error of p terms is at most p ulps of the sum of magnitudes.
    slack = p * np.finfo(float).eps * np.maximum(np.abs(lo), np.abs(hi)).sum(axis=-1)
    return _new(_down(lo.sum(axis=-1) - slack), _up(hi.sum(axis=-1) + slack))
