"""The 4-ulp libm assumption of the interval code, checked against Arb (python-flint).

``funnels/arithmetic/interval_arithmetic.py`` (numpy, on arrays) and
``funnels/arithmetic/taylor_kernel.py`` (numba, on scalars) take ``sin cos tan arctan arctan2``
(and, in ``Interval.__pow__`` for a non-integer exponent, ``power``) from the platform and move
each end ``LIBM_ULPS`` = 4 spacings outward (``down_libm`` / ``up_libm``). Their rigour rests
on that being enough. Here, at a few thousand points per function, the exact value (an Arb
ball at 200 bits, the double argument converted exactly) must lie in the widened result, for
every call path the interval code uses:

* numpy's ufuncs on contiguous arrays of lengths 1, 2, 3, 4, 7, 8, 9, 16, 17, 1000 and the
  whole sample, on strided and transposed views, on 0-d arrays (``Interval.lift`` of a
  float), numpy scalars and Python floats, and, for ``arctan2``, with one operand broadcast.
  On x86_64 with AVX-512 numpy's ``tan arctan arctan2 power`` are its own SIMD (SVML) code,
  not libm, and differ from ``math``'s in the last bit; ``sin`` and ``cos`` are libm's;
* the interval functions themselves (``isin icos itan iatan iatan2`` and ``**``) on point
  intervals, through their own widening;
* numba's compiled ``np.sin`` / ``np.cos`` (``taylor_kernel.interval_sin`` / ``interval_cos``).

Points: the car's headings and heading errors (|theta| < 1 rad), steering angles (|zeta| <=
pi/3, tan), the drone's roll and pitch (|.| < pi/2) and yaw (|.| <= pi), reference headings
and attitudes as atan2 of velocities / thrust components (x > 0), then |x| <= 10 rad, the
doubles next to multiples of pi/2 (zeros of sin/cos, poles of tan), tiny and subnormal values,
the ends of the ranges and log-uniform magnitudes. Besides containment, the largest observed
error (in units of ``np.spacing`` of the result, the widening's unit) must be at most
``HEADROOM_ULPS`` = 2, half the assumption: sampling cannot see every input, so the sampled
maximum should leave room. The checker is shown to reject a function that is 8 ulps off, a
single-precision ``sin`` and ``isin`` without its widening. Budget: ~10 s.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest

from drake_funnels.funnels.arithmetic import interval_arithmetic as ia
from drake_funnels.funnels.arithmetic import taylor_kernel as tk

flint = pytest.importorskip("flint", reason="python-flint (the dev extra) gives Arb's values")

PREC = 200  # bits of Arb's working precision
HEADROOM_ULPS = 2.0
CHUNKS = (1, 2, 3, 4, 7, 8, 9, 16, 17, 1000)
HALF_PI = 0.5 * np.pi
TINY = np.array(
    [0.0, 5e-324, 1e-320, 2.2250738585072014e-308, 1e-300, 1e-200, 1e-100, 1e-30, 1e-16]
    + [2.0**-26, 1e-8, 1e-5, 1e-3]
)

ARB = {
    "sin": lambda a: a.sin(),
    "cos": lambda a: a.cos(),
    "tan": lambda a: a.tan(),
    "arctan": lambda a: a.atan(),
}
NUMPY = {"sin": np.sin, "cos": np.cos, "tan": np.tan, "arctan": np.arctan}
INTERVAL = {"sin": ia.isin, "cos": ia.icos, "tan": ia.itan, "arctan": ia.iatan}


@numba.njit
def _numba_sin(x):
    return np.sin(x)


@numba.njit
def _numba_cos(x):
    return np.cos(x)


NUMBA = {"sin": (_numba_sin, tk.interval_sin), "cos": (_numba_cos, tk.interval_cos)}


# -- inputs -----------------------------------------------------------------------------------
def _signed(rng, magnitudes):
    return np.copysign(magnitudes, rng.standard_normal(magnitudes.size))


def _neighbours(c, k=3):
    """c and the k doubles on either side of it."""
    return c + np.arange(-k, k + 1) * np.spacing(abs(c))


def _unary_inputs(name, rng):
    parts = [
        rng.uniform(-1.0, 1.0, 1500),  # car: heading, heading error theta_r - theta
        rng.uniform(-np.pi / 3, np.pi / 3, 500),  # car: steering angle (clip pi/3), tan
        rng.uniform(-HALF_PI, HALF_PI, 1000),  # drone: roll, pitch
        rng.uniform(-np.pi, np.pi, 500),  # drone: yaw
        rng.uniform(-10.0, 10.0, 2000),
        _signed(rng, 10.0 ** rng.uniform(-12.0, 1.0, 1000)),
        TINY,
        -TINY,
    ]
    for k in range(-6, 7):  # k pi / 2 within |x| <= 10: zeros of sin / cos, poles of tan
        if k:
            c = k * HALF_PI
            parts.append(_neighbours(c, 16))
            parts.append(c * (1.0 + _signed(rng, 10.0 ** -np.arange(1.0, 16.0))))
    for end in (1.0, np.pi / 3, HALF_PI - 1e-9, HALF_PI, np.pi, 10.0):
        parts += [_neighbours(end), -_neighbours(end)]
    if name == "arctan":  # no range reduction: large arguments too
        parts += [_signed(rng, 10.0 ** rng.uniform(0.0, 308.0, 500)), np.array([1e308, -1e308])]
    else:
        parts.append(_signed(rng, 10.0 ** rng.uniform(1.0, 6.0, 300)))
    return np.concatenate(parts)


BLOCKS, BLOCK = 10, 50  # arctan2 points with one coordinate constant over a block


def _atan2_inputs(rng):
    """(y, x), x > 0 first (iatan2's domain); the first 2 * BLOCKS * BLOCK points come in
    blocks with x, then y, constant, for the broadcast call shapes."""
    xb = np.repeat(10.0 ** rng.uniform(-2.0, 2.0, BLOCKS), BLOCK)
    yb = np.repeat(_signed(rng, 10.0 ** rng.uniform(-2.0, 2.0, BLOCKS)), BLOCK)
    ys = [_signed(rng, 10.0 ** rng.uniform(-3.0, 3.0, xb.size)), yb]
    xs = [xb, 10.0 ** rng.uniform(-3.0, 3.0, yb.size)]

    def polar(phi, r):
        ys.append(r * np.sin(phi))
        xs.append(r * np.cos(phi))

    n = 1500
    polar(rng.uniform(-1.0, 1.0, n), 10.0 ** rng.uniform(-1.0, 1.5, n))  # car: velocity heading
    tz = rng.uniform(2.0, 20.0, n)  # drone: pitch = atan2(a, t_z), roll = atan2(-b, |(a, t_z)|)
    a, b = rng.uniform(-10.0, 10.0, n), rng.uniform(-10.0, 10.0, n)
    ys += [a, -b]
    xs += [tz, np.sqrt(a * a + tz * tz)]
    polar(rng.uniform(-HALF_PI, HALF_PI, n), 10.0 ** rng.uniform(-6.0, 6.0, n))
    ratio = _signed(rng, 10.0 ** rng.uniform(-30.0, 30.0, 500))  # y / x extreme
    ys.append(ratio)
    xs.append(np.ones_like(ratio))
    tiny = TINY[TINY > 0]  # tiny angles, angles near +-pi/2, subnormal results
    ys += [TINY, -TINY, np.ones_like(tiny), -np.ones_like(tiny), tiny]
    xs += [np.ones_like(TINY), np.ones_like(TINY), tiny, tiny, np.full_like(tiny, 1e10)]
    y, x = np.concatenate(ys), np.concatenate(xs)
    keep = x > 0
    y, x = y[keep], x[keep]
    n_right = x.size
    # the rest of the plane (numpy's arctan2 alone; iatan2 needs x > 0). No signed zeros: Arb
    # has none, so atan2(-0.0, x < 0) = -pi would be compared with pi.
    phi, r = rng.uniform(-np.pi, np.pi, 1500), 10.0 ** rng.uniform(-3.0, 3.0, 1500)
    y = np.concatenate([y, r * np.sin(phi), [0.0, 1e-300, -1e-300, 1.0, -1.0]])
    x = np.concatenate([x, r * np.cos(phi), [-1.0, -1.0, -1.0, -1e-300, 0.0]])
    return y, x, n_right


# -- exact values, errors, containment --------------------------------------------------------
class _Exact(list):
    """Arb balls of f at the points (the double arguments converted exactly), at PREC bits;
    ``refine`` recomputes one at more bits (cos near 0 is 1 - x^2 / 2: at x = 5e-324 it takes
    over 2000 bits to tell the exact value from the clamp at 1)."""

    def __init__(self, f, *args):
        self.f, self.points = f, list(zip(*args, strict=True))
        super().__init__(self._at(i, PREC) for i in range(len(self.points)))

    def _at(self, i, prec):
        with flint.ctx.workprec(prec):
            return self.f(*(flint.arb(float(a)) for a in self.points[i]))

    def refine(self, i, prec):
        self[i] = self._at(i, prec)
        return self[i]


def _errors(exact, y):
    """|y - exact| in units of np.spacing(|y|) (upper bounds; the widening's unit)."""
    with flint.ctx.workprec(PREC):
        return np.array(
            [
                float(abs((flint.arb(float(v)) - e) / flint.arb(float(np.spacing(abs(v))))).upper())
                for e, v in zip(exact, y, strict=True)
            ]
        )


def _contained(exact, lo, hi):
    """Whether lo <= exact <= hi certainly (Arb's comparisons are rigorous), per point; where
    the ball is too wide to tell, at 1000 and then 4000 bits."""

    def inside(e, a, b):
        return flint.arb(float(a)) <= e <= flint.arb(float(b))

    ok = np.array([inside(e, a, b) for e, a, b in zip(exact, lo, hi, strict=True)])
    for i in np.flatnonzero(~ok):
        for prec in (1000, 4000):
            if inside(exact.refine(i, prec), lo[i], hi[i]):
                ok[i] = True
                break
    return ok


class _Paths:
    """Values of one function by several call paths, checked at the points where they differ."""

    def __init__(self, n):
        self.n = n
        self.raw = {}  # name -> (indices, unwidened value)
        self.widened = {}  # name -> (indices, lo, hi)

    def add_raw(self, name, y, idx=None):
        idx = np.arange(self.n) if idx is None else idx
        self.raw[name] = (idx, np.asarray(y, dtype=float).ravel())

    def add_widened(self, name, lo, hi, idx=None):
        idx = np.arange(self.n) if idx is None else idx
        lo = np.broadcast_to(np.asarray(lo, dtype=float), idx.shape)
        hi = np.broadcast_to(np.asarray(hi, dtype=float), idx.shape)
        self.widened[name] = (idx, lo, hi)

    def check(self, exact, points):
        """Asserts containment of exact in every widened result (the raw values widened with
        interval_arithmetic's down_libm / up_libm) and the headroom; returns the largest
        error of each raw path."""
        widened = dict(self.widened)
        for name, (idx, y) in self.raw.items():
            widened[f"{name} + _libm"] = (idx, ia.down_libm(y), ia.up_libm(y))
        lo, hi = np.full(self.n, -np.inf), np.full(self.n, np.inf)
        for idx, a, b in widened.values():
            np.maximum.at(lo, idx, a)
            np.minimum.at(hi, idx, b)
        bad = np.flatnonzero(~_contained(exact, lo, hi))
        lines = []
        for i in bad[:10]:
            lines.append(f"  x = {points(i)}, exact {exact[i].str(25)}:")
            failing = {}  # widened result -> the paths giving it
            for name, (idx, a, b) in widened.items():
                for j in np.flatnonzero(idx == i):
                    if not flint.arb(float(a[j])) <= exact[i] <= flint.arb(float(b[j])):
                        failing.setdefault((float(a[j]), float(b[j])), []).append(name)
            lines += [f"    [{a!r}, {b!r}]: {', '.join(ks)}" for (a, b), ks in failing.items()]
        assert not bad.size, f"{bad.size} points not enclosed, e.g.:\n" + "\n".join(lines)

        # errors: each raw path at the points where it differs from the first one
        first, (idx0, y0) = next(iter(self.raw.items()))
        ref = np.full(self.n, np.nan)
        ref[idx0] = y0
        err = np.zeros(self.n)
        err[idx0] = _errors([exact[i] for i in idx0], y0)
        worst = {first: (err.max(), int(np.argmax(err)), 0)}
        for name, (idx, y) in list(self.raw.items())[1:]:
            e = err[idx].copy()
            differ = np.flatnonzero(y != ref[idx])  # NaN-free: every point is enclosed
            e[differ] = _errors([exact[idx[j]] for j in differ], y[differ])
            worst[name] = (e.max(), int(idx[np.argmax(e)]), differ.size)
        groups = {}  # paths with the same largest error, on one line
        for k, (e, i, d) in worst.items():
            groups.setdefault((float(e), i), []).append(
                f"{k} ({d} differ from {first})" if d else k
            )
        table = "\n".join(
            f"  {e:.3f} at x = {points(i)}: {', '.join(ks)}" for (e, i), ks in groups.items()
        )
        m = max(e for e, _, _ in worst.values())
        assert m <= ia.LIBM_ULPS, f"error beyond LIBM_ULPS = {ia.LIBM_ULPS}:\n{table}"
        assert m <= HEADROOM_ULPS, f"sampled error too close to LIBM_ULPS:\n{table}"
        return table


def _numpy_paths(paths, f, *args):
    """f by the call shapes of the interval code (args: equal-length 1-D arrays)."""
    n = args[0].size
    paths.add_raw(f"contiguous[{n}]", f(*args))
    for m in CHUNKS:
        y = [f(*(a[i : i + m] for a in args)) for i in range(0, n, m)]
        paths.add_raw(f"contiguous[{m}]", np.concatenate(y))
    paths.add_raw("0-d array", [f(*(np.asarray(a[i]) for a in args)) for i in range(n)])
    paths.add_raw("numpy scalar", [f(*(a[i] for a in args)) for i in range(n)])
    paths.add_raw("python float", [f(*(float(a[i]) for a in args)) for i in range(n)])
    strided = []
    for a in args:
        buf = np.zeros(3 * n)
        buf[1::3] = a
        strided.append(buf[1::3])
    paths.add_raw("strided", f(*strided))
    m = n - n % 4
    paths.add_raw("transposed", f(*(a[:m].reshape(4, -1).T for a in args)).T, np.arange(m))


def _interval_paths(paths, f, idx, *args):
    """The interval function f on point intervals at args[.][idx]."""
    pts = [ia.Interval(a[idx]) for a in args]
    r = f(*pts)
    paths.add_widened("interval, contiguous", r.lo, r.hi, idx)
    for m in (1, 7, 8, 1000):
        parts = [f(*(p[i : i + m] for p in pts)) for i in range(0, idx.size, m)]
        lo = np.concatenate([p.lo for p in parts])
        paths.add_widened(f"interval[{m}]", lo, np.concatenate([p.hi for p in parts]), idx)
    parts = [f(*(ia.Interval.lift(float(a[i])) for a in args)) for i in idx]
    lo = np.array([p.lo for p in parts])
    paths.add_widened("interval, 0-d", lo, np.array([p.hi for p in parts]), idx)


# -- tests ------------------------------------------------------------------------------------
def test_widening_is_the_interval_codes():
    """The numba kernel widens as interval_arithmetic does (the checker uses the latter)."""
    assert ia.LIBM_ULPS == 4
    y = np.concatenate([np.random.default_rng(0).uniform(-10, 10, 200), TINY, -TINY, [1.0, -1.0]])
    np.testing.assert_array_equal([tk.down_libm(v) for v in y], ia.down_libm(y))
    np.testing.assert_array_equal([tk.up_libm(v) for v in y], ia.up_libm(y))
    assert np.all(ia.down_libm(y) < y) and np.all(ia.up_libm(y) > y)


@pytest.mark.parametrize("name", ["sin", "cos", "tan", "arctan"])
def test_unary_within_libm_ulps(name):
    rng = np.random.default_rng(22)
    x = _unary_inputs(name, rng)
    exact = _Exact(ARB[name], x)
    paths = _Paths(x.size)
    _numpy_paths(paths, NUMPY[name], x)
    inside = np.flatnonzero(np.abs(x) < HALF_PI - 1e-9) if name == "tan" else np.arange(x.size)
    _interval_paths(paths, INTERVAL[name], inside, x)
    if name in NUMBA:
        raw, widened = NUMBA[name]
        paths.add_raw("numba", [raw(v) for v in x])
        lohi = np.array([widened(v, v) for v in x])
        paths.add_widened("taylor_kernel", lohi[:, 0], lohi[:, 1])
    paths.add_raw("math", [getattr(math, name.replace("arc", "a"))(v) for v in x])  # libm
    table = paths.check(exact, lambda i: repr(float(x[i])))
    print(f"{name}, {x.size} points, largest errors [spacings of the result]:\n{table}")


def test_arctan2_within_libm_ulps():
    rng = np.random.default_rng(22)
    y, x, n_right = _atan2_inputs(rng)
    exact = _Exact(flint.arb.atan2, y, x)
    paths = _Paths(x.size)
    _numpy_paths(paths, np.arctan2, y, x)
    paths.add_raw("math", [math.atan2(a, b) for a, b in zip(y, x, strict=True)])
    right = np.arange(n_right)
    _interval_paths(paths, ia.iatan2, right, y, x)
    # one operand broadcast (iatan2 of an interval vector and a scalar interval)
    lo, hi, raw = [], [], {"broadcast x": [], "broadcast y": []}
    for k in range(2 * BLOCKS):
        yy, xx = y[k * BLOCK : (k + 1) * BLOCK], x[k * BLOCK : (k + 1) * BLOCK]
        if k < BLOCKS:
            r = ia.iatan2(ia.Interval(yy), ia.Interval.lift(float(xx[0])))
            raw["broadcast x"].append(np.arctan2(yy, xx[0]))
        else:
            r = ia.iatan2(ia.Interval.lift(float(yy[0])), ia.Interval(xx))
            raw["broadcast y"].append(np.arctan2(yy[0], xx))
        lo.append(r.lo)
        hi.append(r.hi)
    for j, (name, values) in enumerate(raw.items()):
        paths.add_raw(
            name, np.concatenate(values), np.arange(j * BLOCKS * BLOCK, (j + 1) * BLOCKS * BLOCK)
        )
    assert np.all(np.ptp(x[: BLOCKS * BLOCK].reshape(BLOCKS, -1), axis=1) == 0)
    paths.add_widened(
        "interval, broadcast", np.concatenate(lo), np.concatenate(hi), np.arange(2 * BLOCKS * BLOCK)
    )
    table = paths.check(exact, lambda i: f"({float(y[i])!r}, {float(x[i])!r})")
    print(f"arctan2, {x.size} points ({n_right} with x > 0), largest errors:\n{table}")


@pytest.mark.parametrize("e", [0.5, 1.5, 2.5, -0.5, -1.5, 1.0 / 3.0, 0.75])
def test_power_within_libm_ulps(e):
    """Interval.__pow__ with a non-integer exponent: np.power(lo, e) widened likewise."""
    rng = np.random.default_rng(22)
    x = np.concatenate(
        [
            rng.uniform(0.0, 2.0, 800)[1:],
            10.0 ** rng.uniform(-6.0, 6.0, 800),
            _neighbours(1.0, 16),
            TINY[TINY >= 1e-100],  # no overflow for |e| <= 2.5
            [1e-100, 1e100],
        ]
    )
    x = x[x > 0]
    exact = _Exact(lambda a: a ** flint.arb(e), x)  # the double e, exactly
    paths = _Paths(x.size)
    _numpy_paths(paths, lambda a: np.power(a, e), x)
    r = ia.Interval(x) ** e
    paths.add_widened("interval, contiguous", r.lo, r.hi)
    parts = [ia.Interval.lift(float(v)) ** e for v in x]
    paths.add_widened("interval, 0-d", [p.lo for p in parts], [p.hi for p in parts])
    table = paths.check(exact, lambda i: repr(float(x[i])))
    print(f"power(., {e}), {x.size} points, largest errors:\n{table}")


def test_checker_rejects_a_wrong_function(monkeypatch):
    """The same check fails for sin 8 spacings off (either way), for float32 sin, and for the
    interval code's own isin without its widening (LIBM_ULPS = 0)."""
    rng = np.random.default_rng(7)
    x = np.concatenate([rng.uniform(-10.0, 10.0, 500), _neighbours(np.pi, 4)])
    exact = _Exact(ARB["sin"], x)
    y = np.sin(x)
    for sign in (1.0, -1.0):
        bad = y + sign * 8.0 * np.spacing(np.abs(y))
        assert not np.any(_contained(exact, ia.down_libm(bad), ia.up_libm(bad)))
        assert np.all((_errors(exact, bad) > 7.0) & (_errors(exact, bad) < 9.0))
        paths = _Paths(x.size)
        paths.add_raw("8 ulps off", bad)
        with pytest.raises(AssertionError, match="not enclosed"):
            paths.check(exact, lambda i: repr(float(x[i])))
    single = np.sin(x.astype(np.float32)).astype(float)
    assert np.mean(_contained(exact, ia.down_libm(single), ia.up_libm(single))) < 0.05
    monkeypatch.setattr(ia, "LIBM_ULPS", 0)
    r = ia.isin(ia.Interval(x))
    assert np.mean(_contained(exact, r.lo, r.hi)) < 0.05
