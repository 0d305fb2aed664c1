"""Taylor-model arithmetic compiled with numba, on models stored as array rows.

``funnels/arithmetic/taylor_model.py``'s ``TaylorModel`` is numpy code: on one model (no batch
axis) every operation is a few dozen numpy calls on arrays of tens of entries, so a
straight-line program of hundreds of products (the drone's linearisation remainder,
``funnels/error_dynamics/tape_taylor_program.py``) is bound by Python's per-call overhead.
:class:`ModelStore` keeps the models of such a program as rows of arrays and runs it as one
compiled loop (:func:`run_program`): additions, products, scaling, sin, cos and powers, each
the arithmetic of ``TaylorModel.__add__``,
``__mul__``, ``scale`` and ``unary`` (the same terms kept, the same rounding bounds, outward
rounding with ``nextafter``; the interval derivatives of the elementary functions as
``funnels/arithmetic/interval_arithmetic.py`` computes them), and ``TaylorModel.bound``
(:meth:`ModelStore.bounds`). Models go in and out as ``TaylorModel`` objects
(:meth:`ModelStore.put`, :meth:`ModelStore.get`). Absent terms (``None`` in a
``TaylorModel``) are zeros here, which changes the bounds by at most the ``1e-300`` that
``taylor_model.round_up`` adds to a sum of zeros.

Rigour is ``TaylorModel``'s: every result encloses the exact operation over the box. numba
compiles without ``fastmath``, so IEEE 754 double arithmetic and ``nextafter`` behave as in
numpy, and ``sin``/``cos`` come from the platform's libm with the same 4-ulp widening
(``interval_arithmetic.LIBM_ULPS``, the documented assumption, checked against Arb in
``tests/test_libm_accuracy.py``); ``tests/test_taylor_model.py`` checks the compiled operations
against ``TaylorModel``'s.
"""

from __future__ import annotations

import numba
import numpy as np

from drake_funnels.funnels.arithmetic.interval_arithmetic import LIBM_ULPS
from drake_funnels.funnels.arithmetic.taylor_model import COEFFICIENT_ROUNDING, TaylorModel

#: Opcodes of a program row ``(opcode, destination, a, b, num, den)``: ``a + b``, ``a b``,
#: ``sin a``, ``cos a``, ``a^(num / den)`` (den in (1, 2); ``TaylorModel.unary``'s expansion),
#: ``constants[num] a`` (``TaylorModel.scale``).
ADD, MUL, SIN, COS, POW, SCALE = 0, 1, 2, 3, 4, 5

# Columns of the scalar table: the model's constant, tau^2 coefficient, remainder interval,
# whether it depends on xi, and its magnitudes (TaylorModel.l1_split, q1, t1, imag, deviation,
# magnitude; all upper bounds).
C, S, LO, HI, XI, LQ, LT, LR, Q1, T1, IMAG, DEV, MAG = range(13)
NUM_COLUMNS = 13


@numba.njit(cache=True, inline="always")
def _up(x):
    """taylor_model.round_up."""
    return x * (1.0 + 1e-12) + 1e-300


@numba.njit(cache=True)
def _restat(s, l, Q, T, row, m_q, timed):
    """Recomputes row's magnitudes (as TaylorModel does, lazily) from its terms."""
    m = l.shape[1]
    lq = 0.0
    for j in range(m_q):
        lq += abs(l[row, j])
    s[row, LQ] = _up(lq) if s[row, XI] != 0.0 else 0.0
    if timed:
        s[row, LT] = abs(l[row, m_q])
        first = m_q + 1
    else:
        s[row, LT] = 0.0
        first = m_q
    lr = 0.0
    for j in range(first, m):
        lr += abs(l[row, j])
    s[row, LR] = _up(lr)
    q1 = 0.0
    for i in range(m_q):
        for j in range(m_q):
            q1 += abs(Q[row, i, j])
    s[row, Q1] = _up(q1)
    t1 = 0.0
    for j in range(m_q):
        t1 += abs(T[row, j])
    s[row, T1] = _up(t1 + abs(s[row, S]))
    s[row, IMAG] = max(abs(s[row, LO]), abs(s[row, HI]))
    l1 = _up(s[row, LQ] + s[row, LT] + s[row, LR])
    s[row, DEV] = _up(l1 + s[row, Q1] + s[row, T1] + s[row, IMAG])
    s[row, MAG] = _up(abs(s[row, C]) + s[row, DEV])


@numba.njit(cache=True)
def _restat_rows(s, l, Q, T, rows, m_q, timed):
    for row in rows:
        _restat(s, l, Q, T, row, m_q, timed)


@numba.njit(cache=True, inline="always")
def _scale_interval(a, lo, hi):
    p, q = a * lo, a * hi
    return np.nextafter(min(p, q), -np.inf), np.nextafter(max(p, q), np.inf)


@numba.njit(cache=True)
def _add(s, l, Q, T, dst, a, b, m_q, timed):
    m = l.shape[1]
    s[dst, C] = s[a, C] + s[b, C]
    for j in range(m):
        l[dst, j] = l[a, j] + l[b, j]
    for i in range(m_q):
        for j in range(m_q):
            Q[dst, i, j] = Q[a, i, j] + Q[b, i, j]
        T[dst, i] = T[a, i] + T[b, i]
    s[dst, S] = s[a, S] + s[b, S]
    err = COEFFICIENT_ROUNDING * _up(s[a, MAG] + s[b, MAG])
    lo = np.nextafter(s[a, LO] + s[b, LO] - err, -np.inf)
    hi = np.nextafter(s[a, HI] + s[b, HI] + err, np.inf)
    s[dst, LO], s[dst, HI] = lo, hi
    s[dst, XI] = 1.0 if (s[a, XI] != 0.0 or s[b, XI] != 0.0) else 0.0
    _restat(s, l, Q, T, dst, m_q, timed)


@numba.njit(cache=True)
def _mul(s, l, Q, T, dst, a, b, m_q, timed):
    m = l.shape[1]
    ca, cb = s[a, C], s[b, C]
    a_xi, b_xi = s[a, XI] != 0.0, s[b, XI] != 0.0
    # magnitudes of the operands first: dst may be one of them
    aq, at, ar = s[a, LQ], s[a, LT], s[a, LR]
    bq, bt, br = s[b, LQ], s[b, LT], s[b, LR]
    al, bl = _up(aq + at + ar), _up(bq + bt + br)
    aQ, bQ = _up(s[a, Q1] + s[a, T1]), _up(s[b, Q1] + s[b, T1])
    a_imag, b_imag = s[a, IMAG], s[b, IMAG]
    a_mag, b_mag = s[a, MAG], s[b, MAG]
    alo, ahi, blo, bhi = s[a, LO], s[a, HI], s[b, LO], s[b, HI]
    la_tau = l[a, m_q] if timed else 0.0
    lb_tau = l[b, m_q] if timed else 0.0
    Sa, Sb = s[a, S], s[b, S]
    # the products of the linear parts kept (read before dst's terms are written)
    for i in range(m_q):
        for j in range(m_q):
            Q[dst, i, j] = ca * Q[b, i, j] + cb * Q[a, i, j]
    if a_xi and b_xi:
        for i in range(m_q):
            for j in range(m_q):
                Q[dst, i, j] += 0.5 * (l[a, i] * l[b, j] + l[a, j] * l[b, i])
    for i in range(m_q):
        t = ca * T[b, i] + cb * T[a, i]
        if timed and b_xi:
            t += la_tau * l[b, i]
        if timed and a_xi:
            t += lb_tau * l[a, i]
        T[dst, i] = t
    new_S = ca * Sb + cb * Sa
    if timed:
        new_S += la_tau * lb_tau
    for j in range(m):
        l[dst, j] = ca * l[b, j] + cb * l[a, j]
    higher = ar * (bq + bt + br) + (aq + at) * br
    higher = _up(higher + al * bQ + bl * aQ + aQ * bQ)
    lo1, hi1 = _scale_interval(ca, blo, bhi)
    lo2, hi2 = _scale_interval(cb, alo, ahi)
    p1, p2, p3, p4 = alo * blo, alo * bhi, ahi * blo, ahi * bhi
    lo3 = np.nextafter(min(min(p1, p2), min(p3, p4)), -np.inf)
    hi3 = np.nextafter(max(max(p1, p2), max(p3, p4)), np.inf)
    cross = _up((al + aQ) * b_imag + (bl + bQ) * a_imag)
    err = COEFFICIENT_ROUNDING * _up(a_mag * b_mag)
    rest = higher + cross + err
    s[dst, C] = ca * cb
    s[dst, S] = new_S
    s[dst, LO] = np.nextafter(lo1 + lo2 + lo3 - rest, -np.inf)
    s[dst, HI] = np.nextafter(hi1 + hi2 + hi3 + rest, np.inf)
    s[dst, XI] = 1.0 if (a_xi or b_xi) else 0.0
    _restat(s, l, Q, T, dst, m_q, timed)


# -- interval arithmetic on (lo, hi) pairs: interval_arithmetic.py's, one value ---------------
_TWO_PI = 2.0 * np.pi
_EPS = np.finfo(np.float64).eps


@numba.njit(cache=True, inline="always")
def _down(x):
    return np.nextafter(x, -np.inf)


@numba.njit(cache=True, inline="always")
def _upn(x):
    return np.nextafter(x, np.inf)


@numba.njit(cache=True)
def _i_mul(alo, ahi, blo, bhi):
    p1, p2, p3, p4 = alo * blo, alo * bhi, ahi * blo, ahi * bhi
    return _down(min(min(p1, p2), min(p3, p4))), _upn(max(max(p1, p2), max(p3, p4)))


@numba.njit(cache=True)
def _i_reciprocal(lo, hi):
    if lo <= 0.0 <= hi:
        raise ValueError("interval division by an interval containing zero")
    return _down(1.0 / hi), _upn(1.0 / lo)


@numba.njit(cache=True)
def _i_sqrt(lo, hi):
    if lo < 0.0:
        raise ValueError("sqrt of an interval reaching below zero")
    return _down(np.sqrt(lo)), _upn(np.sqrt(hi))


@numba.njit(cache=True)
def _i_power_int(lo, hi, k):
    """Interval.__pow__ for an integer exponent."""
    if k == 0:
        return 1.0, 1.0
    if k < 0:
        plo, phi = _i_power_int(lo, hi, -k)
        return _i_reciprocal(plo, phi)
    if k == 1:
        return lo, hi
    if k % 2 == 0:
        mag = max(abs(lo), abs(hi))
        low = 0.0 if (lo <= 0.0 and hi >= 0.0) else min(abs(lo), abs(hi))
        blo, bhi = max(_down(low * low), 0.0), _upn(mag * mag)
        olo, ohi = blo, bhi
        for _ in range(k // 2 - 1):
            olo, ohi = _i_mul(olo, ohi, blo, bhi)
        return max(olo, 0.0), ohi
    olo, ohi = lo, hi
    for _ in range(k - 1):
        olo, ohi = _i_mul(olo, ohi, lo, hi)
    return olo, ohi


@numba.njit(cache=True)
def interval_power(lo, hi, num, den):
    """taylor_model.power_interval: x^(num / den) for den in (1, 2)."""
    if den == 1:
        return _i_power_int(lo, hi, num)
    rlo, rhi = _i_sqrt(lo, hi)
    olo, ohi = _i_power_int(rlo, rhi, abs(num))
    if num < 0:
        return _i_reciprocal(olo, ohi)
    return olo, ohi


@numba.njit(cache=True, inline="always")
def down_libm(x):
    """interval_arithmetic.down_libm of one value."""
    return x - LIBM_ULPS * np.spacing(abs(x)) - 5e-324


@numba.njit(cache=True, inline="always")
def up_libm(x):
    """interval_arithmetic.up_libm of one value."""
    return x + LIBM_ULPS * np.spacing(abs(x)) + 5e-324


@numba.njit(cache=True, inline="always")
def _contains_point(lo, hi, offset):
    k_lo = np.ceil((lo - offset) / _TWO_PI - 1e-9)
    return k_lo * _TWO_PI + offset <= hi + 1e-9 * max(1.0, abs(hi))


@numba.njit(cache=True)
def interval_sin(lo, hi):
    """interval_arithmetic.isin of [lo, hi]: (lo, hi) of its enclosure."""
    a, b = np.sin(lo), np.sin(hi)
    rlo, rhi = min(a, b), max(a, b)
    wide = (hi - lo) >= _TWO_PI
    if wide or _contains_point(lo, hi, 0.5 * np.pi):
        rhi = 1.0
    if wide or _contains_point(lo, hi, -0.5 * np.pi):
        rlo = -1.0
    return max(down_libm(rlo), -1.0), min(up_libm(rhi), 1.0)


@numba.njit(cache=True)
def interval_cos(lo, hi):
    """interval_arithmetic.icos of [lo, hi]: (lo, hi) of its enclosure."""
    a, b = np.cos(lo), np.cos(hi)
    rlo, rhi = min(a, b), max(a, b)
    wide = (hi - lo) >= _TWO_PI
    if wide or _contains_point(lo, hi, 0.0):
        rhi = 1.0
    if wide or _contains_point(lo, hi, np.pi):
        rlo = -1.0
    return max(down_libm(rlo), -1.0), min(up_libm(rhi), 1.0)


@numba.njit(cache=True)
def elementary_derivative(op, order, lo, hi, num, den):
    """Enclosure of the order-th derivative of sin, cos or x^(num / den) over [lo, hi]: the
    derivative functions of taylor_model.tm_sin, tm_cos and tm_power."""
    if op == SIN or op == COS:
        phase = order + (1 if op == COS else 0)  # cos = sin', so cos^(k) = sin^(k + 1)
        if phase % 2 == 0:
            flo, fhi = interval_sin(lo, hi)
        else:
            flo, fhi = interval_cos(lo, hi)
        if phase % 4 >= 2:
            return -fhi, -flo
        return flo, fhi
    a = num / den
    coefficient = 1.0
    for j in range(order):
        coefficient *= a - j
    plo, phi = interval_power(lo, hi, num - order * den, den)
    return _i_mul(plo, phi, coefficient, coefficient)


# -- bounds -----------------------------------------------------------------------------------
@numba.njit(cache=True)
def _quadratic_range(Qm):
    """TaylorModel.quadratic_range of one symmetric Q: the entrywise bound intersected with
    taylor_model.eigen_quadratic_range's (the same formulas, summed in loops)."""
    m = Qm.shape[0]
    total, diag_abs, dlo, dhi = 0.0, 0.0, 0.0, 0.0
    for i in range(m):
        for j in range(m):
            total += abs(Qm[i, j])
        q = Qm[i, i]
        diag_abs += abs(q)
        dlo += min(q, 0.0)
        dhi += max(q, 0.0)
    off = max(_up(total - diag_abs), 0.0)
    lo, hi = dlo - off, dhi + off
    lo, hi = lo - _up(abs(lo)) * 1e-12, hi + _up(abs(hi)) * 1e-12
    lam, V = np.linalg.eigh(Qm)
    e_sum = 0.0
    for i in range(m):
        for k in range(m):
            r, r_abs = 0.0, 0.0
            for j in range(m):
                r += V[i, j] * lam[j] * V[k, j]
                r_abs += abs(V[i, j]) * abs(lam[j]) * abs(V[k, j])
            e_sum += abs(Qm[i, k] - r) * (1.0 + 2 * _EPS) + (m + 2) * _EPS * r_abs
    e = _up(e_sum * (1.0 + (m * m + 2) * _EPS))
    neg, pos = 0.0, 0.0
    for k in range(m):
        col = 0.0
        for i in range(m):
            col += abs(V[i, k])
        square = _up((col * (1.0 + (m + 2) * _EPS)) ** 2)
        neg += min(lam[k], 0.0) * square
        pos += max(lam[k], 0.0) * square
    e_lo = neg - _up(abs(neg)) * (m + 2) * _EPS - e
    e_hi = pos + _up(abs(pos)) * (m + 2) * _EPS + e
    e_lo, e_hi = e_lo - _up(abs(e_lo)) * 1e-12, e_hi + _up(abs(e_hi)) * 1e-12
    return max(lo, e_lo), min(hi, e_hi)


@numba.njit(cache=True)
def _bound(s, l, Q, T, row, m_q):
    """TaylorModel.bound of one row."""
    q_lo, q_hi = _quadratic_range(Q[row])
    t1 = 0.0
    for j in range(m_q):
        t1 += abs(T[row, j])
    lin = _up(_up(s[row, LQ] + s[row, LT] + s[row, LR]) + t1)
    lo = s[row, C] - lin + q_lo + s[row, LO] + min(s[row, S], 0.0)
    hi = s[row, C] + lin + q_hi + s[row, HI] + max(s[row, S], 0.0)
    slack = _up(abs(lo) + abs(hi)) * 1e-15 + 1e-300
    return _down(lo - slack), _upn(hi + slack)


@numba.njit(cache=True)
def _unary(s, l, Q, T, dst, a, op, num, den, m_q, timed):
    """TaylorModel.unary: f(c) + f'(c) u + f''(c) u^2 / 2 + f'''(X) u^3 / 6 with u the
    deviation from the centre, the terms in (l_xi . xi + l_tau tau) kept."""
    m = l.shape[1]
    X_lo, X_hi = _bound(s, l, Q, T, a, m_q)
    c = s[a, C]
    F0 = elementary_derivative(op, 0, c, c, num, den)
    F1 = elementary_derivative(op, 1, c, c, num, den)
    F2 = elementary_derivative(op, 2, c, c, num, den)
    F3 = elementary_derivative(op, 3, X_lo, X_hi, num, den)
    f0 = 0.5 * (F0[0] + F0[1])
    f1 = 0.5 * (F1[0] + F1[1])
    f2 = 0.5 * (F2[0] + F2[1])
    r0, r1, r2 = 0.5 * (F0[1] - F0[0]), 0.5 * (F1[1] - F1[0]), 0.5 * (F2[1] - F2[0])
    m3 = max(abs(F3[0]), abs(F3[1]))
    lq, lt, lr = s[a, LQ], s[a, LT], s[a, LR]
    dev = s[a, DEV]
    rest = _up(lr + s[a, Q1] + s[a, T1] + s[a, IMAG])
    x_xi = s[a, XI] != 0.0
    l_tau = l[a, m_q] if timed else 0.0
    half_f2 = 0.5 * f2
    for i in range(m_q):
        for j in range(m_q):
            q = f1 * Q[a, i, j]
            if x_xi:
                q += half_f2 * (l[a, i] * l[a, j])
            Q[dst, i, j] = q
        t = f1 * T[a, i]
        if x_xi and timed:
            t += f2 * l_tau * l[a, i]
        T[dst, i] = t
    new_S = f1 * s[a, S]
    if timed:
        new_S += half_f2 * l_tau * l_tau
    lin_lo, lin_hi = _scale_interval(f1, s[a, LO], s[a, HI])
    s2_rest = _up(2 * (lq + lt) * rest + rest * rest)
    bound = _up(
        r1 * dev
        + 0.5 * abs(f2) * s2_rest
        + 0.5 * r2 * dev * dev
        + m3 * dev * dev * dev / 6.0
        + r0
        + COEFFICIENT_ROUNDING * (abs(f1) * dev + abs(f2) * dev * dev + abs(f0))
    )
    for j in range(m):
        l[dst, j] = f1 * l[a, j]
    s[dst, C] = f0
    s[dst, S] = new_S
    s[dst, LO] = _down(lin_lo - bound)
    s[dst, HI] = _upn(lin_hi + bound)
    s[dst, XI] = s[a, XI]
    _restat(s, l, Q, T, dst, m_q, timed)


@numba.njit(cache=True)
def _scale(s, l, Q, T, dst, a, factor, m_q, timed):
    """TaylorModel.scale: factor times row a."""
    m = l.shape[1]
    lo, hi = factor * s[a, LO], factor * s[a, HI]
    err = COEFFICIENT_ROUNDING * _up(abs(factor) * s[a, MAG])
    s[dst, C] = factor * s[a, C]
    for j in range(m):
        l[dst, j] = factor * l[a, j]
    for i in range(m_q):
        for j in range(m_q):
            Q[dst, i, j] = factor * Q[a, i, j]
        T[dst, i] = factor * T[a, i]
    s[dst, S] = factor * s[a, S]
    s[dst, LO] = _down(min(lo, hi) - err)
    s[dst, HI] = _upn(max(lo, hi) + err)
    s[dst, XI] = s[a, XI]
    _restat(s, l, Q, T, dst, m_q, timed)


@numba.njit(cache=True)
def run_program(s, l, Q, T, program, constants, start, stop, m_q, timed):
    """Runs rows start..stop-1 of ``program`` ((K, 6) int64: opcode, destination, a, b, num,
    den; ``constants`` the factors of SCALE); every destination differs from its operands."""
    for k in range(start, stop):
        op, dst, a, b = program[k, 0], program[k, 1], program[k, 2], program[k, 3]
        if op == ADD:
            _add(s, l, Q, T, dst, a, b, m_q, timed)
        elif op == MUL:
            _mul(s, l, Q, T, dst, a, b, m_q, timed)
        elif op == SCALE:
            _scale(s, l, Q, T, dst, a, constants[program[k, 4]], m_q, timed)
        else:
            _unary(s, l, Q, T, dst, a, op, program[k, 4], program[k, 5], m_q, timed)


@numba.njit(cache=True)
def _bound_rows(s, l, Q, T, rows, m_q, lo, hi):
    for k in range(len(rows)):
        lo[k], hi[k] = _bound(s, l, Q, T, rows[k], m_q)


class ModelStore:
    """``rows`` Taylor models in ``m`` variables (the first ``m_q`` with quadratic terms; with
    ``timed`` the next one the time ``tau``, see ``TaylorModel``), stored as arrays: ``scalars``
    (rows, NUM_COLUMNS), ``l`` (rows, m), ``Q`` (rows, m_q, m_q), ``T`` (rows, m_q)."""

    def __init__(self, rows: int, m: int, m_q: int, timed: bool):
        if not 0 < m_q <= m - int(timed):
            raise ValueError(f"m_q = {m_q} does not fit m = {m} variables (timed={timed})")
        self.m, self.m_q, self.timed = m, m_q, bool(timed)
        self.scalars = np.zeros((rows, NUM_COLUMNS))
        self.l = np.zeros((rows, m))
        self.Q = np.zeros((rows, m_q, m_q))
        self.T = np.zeros((rows, m_q))

    def restat(self, rows) -> None:
        """Recomputes the magnitudes of ``rows`` after their terms were written directly."""
        rows = np.asarray(rows, dtype=np.int64)
        _restat_rows(self.scalars, self.l, self.Q, self.T, rows, self.m_q, self.timed)

    def run(self, program: np.ndarray, constants=None, start: int = 0, stop=None) -> None:
        """Runs program rows ``start..stop-1`` (see :func:`run_program`)."""
        stop = len(program) if stop is None else stop
        constants = np.zeros(1) if constants is None else np.asarray(constants, dtype=float)
        s, l, Q, T = self.scalars, self.l, self.Q, self.T
        run_program(s, l, Q, T, program, constants, start, stop, self.m_q, self.timed)

    def bounds(self, rows) -> tuple[np.ndarray, np.ndarray]:
        """``TaylorModel.bound`` of each row in ``rows``: arrays (lo, hi)."""
        rows = np.asarray(rows, dtype=np.int64)
        lo, hi = np.empty(len(rows)), np.empty(len(rows))
        _bound_rows(self.scalars, self.l, self.Q, self.T, rows, self.m_q, lo, hi)
        return lo, hi

    def get(self, row: int) -> TaylorModel:
        """Row ``row`` as a ``TaylorModel`` (one model: scalars without a batch axis)."""
        s = self.scalars[row]
        return TaylorModel(
            s[C],
            self.l[row].copy(),
            self.Q[row].copy(),
            s[LO],
            s[HI],
            self.m_q,
            bool(s[XI]),
            self.T[row].copy(),
            self.timed,
            s[S],
        )

    def put(self, row: int, model: TaylorModel) -> None:
        """Writes one model (no batch axis) into row ``row``."""
        s = self.scalars[row]
        s[C], s[LO], s[HI] = model.c, model.lo, model.hi
        s[S] = 0.0 if model.S is None else model.S
        s[XI] = float(model.xi)
        self.l[row] = 0.0 if model.l is None else model.l
        self.Q[row] = 0.0 if model.Q is None else model.Q
        self.T[row] = 0.0 if model.T is None else model.T
        self.restat([row])
