"""Second-order Taylor models: a quadratic polynomial over a box plus a rigorous remainder.

The remainder of conservative linearisation (``funnels/interval/``) is second order in the
error. Bounding it with an interval Hessian over the a-priori tube makes the Hessian far wider
than it is (every node of a deep expression graph widens it); on the quadrotor that bound is
10-100x the quadratic term itself. A Taylor model keeps the quadratic term as a polynomial in
the set's own coordinates and pushes only third-order terms into an interval:

    u(xi, rho) in c + l . (xi, rho) + xi' Q xi + tau (T . xi) + S tau^2 + [lo, hi]
                                                  for xi in [-1, 1]^m_q, rho in [-1, 1]^m_r.

``xi`` are the normalised shape coordinates of the error set (quadratic terms kept), ``rho``
the normalised reference over a time step (linear terms kept, so that ``F(z, rho) - F(0, rho)``
cancels the reference's variation; products with ``rho`` go to the remainder). Optionally
(``tau=True``) the first reference variable is the normalised time over the step,
``tau = (2 t - t_k - t_{k+1}) / h``, and products ``xi_a tau`` are kept too (``T``: the
first-order time variation of the linearisation, which a time-varying linearisation
subtracts, ``funnels/interval/linearisation.py``, ``IntervalFunnelConfig.time_varying``), and
so is ``tau^2`` (``S``: the reference's curvature over the step, which then cancels in
``F(z, rho) - F(0, rho)``
instead of entering both as intervals).

Bounds over the box: a quadratic form's range is the entrywise bound (``xi_i^2`` in [0, 1],
``xi_i xi_j`` in [-1, 1]) intersected with the eigen-decomposition bound of
:func:`eigen_quadratic_range` (exact for definite rank-one forms, where the entrywise one is
twice as wide).

``funnels/arithmetic/taylor_kernel.py`` runs the same operations compiled (numba) on models
stored as array rows, for long straight-line programs of single models (a closed loop's
remainder, ``funnels/error_dynamics/tape_taylor.py``; on the drone its time a step against
these numpy operations: docs/performance.md), and ``tests/test_taylor_model.py`` checks it
against them.

Rigour: every operation encloses the exact result for every point of the box. Sums and
products of coefficients are done in floating point; their rounding error is bounded by
``COEFFICIENT_ROUNDING`` times the magnitude of the operands' terms and added to the
remainder, and every computed bound is inflated by ``round_up`` (a relative 1e-12, far above
the n u of a sum of n terms for the sizes used here). Elementary functions expand about the
centre to second order with a third-order Lagrange remainder from the interval third
derivative over the range.
"""

from __future__ import annotations

import numpy as np

from drake_funnels.funnels.arithmetic.interval_arithmetic import Interval, iatan2, icos, isin, isqrt

#: Relative bound on the rounding error of the coefficients of one operation (a few
#: unit round-offs per coefficient, summed over the coefficients).
COEFFICIENT_ROUNDING = 64 * np.finfo(float).eps


def round_up(x):
    """An upper bound computed in floating point, inflated past its rounding error."""
    return x * (1.0 + 1e-12) + 1e-300


class TaylorModel:
    """``c + l . v + xi' Q xi + tau (T . xi) + S tau^2 + [lo, hi]`` with ``v = (xi, rho)``,
    vectorised over K.

    Shapes: c (K,), l (m, K) or None (zero), Q (m_q, m_q, K) or None (zero; symmetric),
    T (m_q, K) or None (zero), S (K,) or None (zero), lo/hi (K,); or, for one model, the
    same without the K axis (c, lo, hi scalars: numpy's scalar arithmetic is about twice as
    fast as on arrays of length one). ``m_q`` is the number of leading variables with
    quadratic terms; with ``tau`` the variable after them (index ``m_q``) is the time
    ``tau``, whose products with ``xi`` are kept in ``T`` and whose square in ``S``.
    """

    __slots__ = (
        "c", "l", "Q", "T", "S", "lo", "hi", "m_q", "xi", "tau",
        "_split", "_q1", "_t1", "_dev", "_imag", "_mag",
    )  # fmt: skip

    def __init__(
        self, c, l, Q, lo, hi, m_q: int, xi: bool | None = None, T=None, tau=False, S=None
    ):
        self.c, self.l, self.Q, self.lo, self.hi, self.m_q = c, l, Q, lo, hi, m_q
        self.T, self.S, self.tau = T, S, bool(tau)
        #: Whether the model depends on xi (False: reference-only, no quadratic terms).
        self.xi = (l is not None and bool(np.any(l[:m_q] != 0))) if xi is None else xi
        self._split = self._q1 = self._t1 = self._dev = self._imag = self._mag = None

    @staticmethod
    def constant(value: Interval, m_q: int, tau: bool = False) -> TaylorModel:
        c = 0.5 * (value.lo + value.hi)
        rad = round_up(np.maximum(value.hi - c, c - value.lo))
        return TaylorModel(c, None, None, -rad, rad, m_q, False, tau=tau)

    # -- magnitudes (all upper bounds) ----------------------------------------------------
    def l1(self):
        lq, lt, lr = self.l1_split()
        return round_up(lq + lt + lr)

    def l1_split(self):
        """(|l_xi|_1, |l_tau|, |l_rho|_1 of the other reference variables); without ``tau``
        the middle one is 0."""
        if self._split is None:
            if self.l is None:
                self._split = (0.0, 0.0, 0.0)
            else:
                a = np.abs(self.l)
                mq = self.m_q
                lq = round_up(a[:mq].sum(axis=0)) if self.xi else 0.0
                if self.tau:
                    self._split = (lq, a[mq], round_up(a[mq + 1 :].sum(axis=0)))
                else:
                    self._split = (lq, 0.0, round_up(a[mq:].sum(axis=0)))
        return self._split

    def q1(self):
        if self._q1 is None:
            self._q1 = 0.0 if self.Q is None else round_up(np.abs(self.Q).sum(axis=(0, 1)))
        return self._q1

    def t1(self):
        """|T|_1 + |S| (the products xi_a tau and tau^2)."""
        if self._t1 is None:
            t1 = 0.0 if self.T is None else np.abs(self.T).sum(axis=0)
            self._t1 = round_up(t1 + (0.0 if self.S is None else np.abs(self.S)))
        return self._t1

    def imag(self):
        if self._imag is None:
            self._imag = np.maximum(np.abs(self.lo), np.abs(self.hi))
        return self._imag

    def deviation(self):
        """Upper bound of |u - c| over the box."""
        if self._dev is None:
            self._dev = round_up(self.l1() + self.q1() + self.t1() + self.imag())
        return self._dev

    def magnitude(self):
        if self._mag is None:
            self._mag = round_up(np.abs(self.c) + self.deviation())
        return self._mag

    def quadratic_range(self):
        """Interval of xi' Q xi over the box (xi_i^2 in [0, 1], xi_i xi_j in [-1, 1]): the
        entrywise bound intersected with :func:`eigen_quadratic_range`'s."""
        if self.Q is None:
            return 0.0, 0.0
        diag = np.diagonal(self.Q, 0, 0, 1)  # (K, m_q) or (m_q,)
        off = round_up(np.abs(self.Q).sum(axis=(0, 1)) - np.abs(diag).sum(axis=-1))
        off = np.maximum(off, 0.0)
        lo = np.minimum(diag, 0.0).sum(axis=-1) - off
        hi = np.maximum(diag, 0.0).sum(axis=-1) + off
        lo, hi = lo - round_up(np.abs(lo)) * 1e-12, hi + round_up(np.abs(hi)) * 1e-12
        e_lo, e_hi = eigen_quadratic_range(self.Q)
        return np.maximum(lo, e_lo), np.minimum(hi, e_hi)

    def bound(self) -> Interval:
        """Interval enclosure of the model over the whole box."""
        q_lo, q_hi = self.quadratic_range()
        t1 = 0.0 if self.T is None else np.abs(self.T).sum(axis=0)
        lin = round_up(self.l1() + t1)
        lo = self.c - lin + q_lo + self.lo
        hi = self.c + lin + q_hi + self.hi
        if self.S is not None:  # S tau^2 in [min(S, 0), max(S, 0)]
            lo, hi = lo + np.minimum(self.S, 0.0), hi + np.maximum(self.S, 0.0)
        slack = round_up(np.abs(lo) + np.abs(hi)) * 1e-15 + 1e-300
        return Interval(np.nextafter(lo - slack, -np.inf), np.nextafter(hi + slack, np.inf))

    # -- arithmetic -----------------------------------------------------------------------
    def __add__(self, other: TaylorModel) -> TaylorModel:
        c = self.c + other.c
        l = _add_opt(self.l, other.l)
        Q = _add_opt(self.Q, other.Q)
        T = _add_opt(self.T, other.T)
        S = _add_opt(self.S, other.S)
        err = COEFFICIENT_ROUNDING * round_up(self.magnitude() + other.magnitude())
        lo, hi = _down(self.lo + other.lo - err), _upn(self.hi + other.hi + err)
        xi, tau = self.xi or other.xi, self.tau or other.tau
        return TaylorModel(c, l, Q, lo, hi, self.m_q, xi, T, tau, S)

    def scale(self, a) -> TaylorModel:
        """``a * self`` for a float (array of shape (K,) or scalar)."""
        a = np.asarray(a, dtype=float)
        lo, hi = a * self.lo, a * self.hi
        err = COEFFICIENT_ROUNDING * round_up(np.abs(a) * self.magnitude())
        return TaylorModel(
            a * self.c,
            None if self.l is None else a * self.l,
            None if self.Q is None else a * self.Q,
            _down(np.minimum(lo, hi) - err),
            _upn(np.maximum(lo, hi) + err),
            self.m_q,
            self.xi,
            None if self.T is None else a * self.T,
            self.tau,
            None if self.S is None else a * self.S,
        )

    def __mul__(self, other: TaylorModel) -> TaylorModel:
        a, b, mq = self, other, self.m_q
        c = a.c * b.c
        l = _add_opt(None if b.l is None else a.c * b.l, None if a.l is None else b.c * a.l)
        Q = _add_opt(None if b.Q is None else a.c * b.Q, None if a.Q is None else b.c * a.Q)
        T = _add_opt(None if b.T is None else a.c * b.T, None if a.T is None else b.c * a.T)
        S = _add_opt(None if b.S is None else a.c * b.S, None if a.S is None else b.c * a.S)
        higher = 0.0
        (aq, at, ar), (bq, bt, br) = a.l1_split(), b.l1_split()
        if a.l is not None and b.l is not None:
            if a.xi and b.xi:
                outer = a.l[:mq, None] * b.l[None, :mq]  # (i, j, K)
                Q = _add_opt(Q, 0.5 * (outer + np.swapaxes(outer, 0, 1)))
            # products xi_a tau (T) and tau^2 (S) are kept; products with rho go to I
            if a.tau and b.xi:
                T = _add_opt(T, a.l[mq] * b.l[:mq])
            if b.tau and a.xi:
                T = _add_opt(T, b.l[mq] * a.l[:mq])
            if a.tau and b.tau:
                S = _add_opt(S, a.l[mq] * b.l[mq])
            higher = higher + ar * (bq + bt + br) + (aq + at) * br
        al, bl = a.l1(), b.l1()
        aQ, bQ = round_up(a.q1() + a.t1()), round_up(b.q1() + b.t1())
        higher = round_up(higher + al * bQ + bl * aQ + aQ * bQ)
        # (p_a + I_a)(p_b + I_b) - p_a p_b = c_a I_b + c_b I_a + (p_a - c_a) I_b
        #                                    + (p_b - c_b) I_a + I_a I_b
        lo1, hi1 = _scale(a.c, b.lo, b.hi)
        lo2, hi2 = _scale(b.c, a.lo, a.hi)
        lo3, hi3 = _product(a.lo, a.hi, b.lo, b.hi)
        cross = round_up((al + aQ) * b.imag() + (bl + bQ) * a.imag())
        err = COEFFICIENT_ROUNDING * round_up(a.magnitude() * b.magnitude())
        rest = higher + cross + err
        lo = lo1 + lo2 + lo3 - rest
        hi = hi1 + hi2 + hi3 + rest
        xi, tau = a.xi or b.xi, a.tau or b.tau
        return TaylorModel(c, l, Q, _down(lo), _upn(hi), mq, xi, T, tau, S)

    def unary(self, f, d1, d2, d3) -> TaylorModel:
        """``f(self)``: f, d1, d2, d3 map Intervals to enclosures of f, f', f'', f'''."""
        x, mq = self, self.m_q
        X = x.bound()
        point = Interval(x.c)
        F0, F1, F2, F3 = f(point), d1(point), d2(point), d3(X)
        f1, f2 = F1.mid, F2.mid
        lq, lt, lr = x.l1_split()
        S = x.deviation()  # |s| with s = u - c
        rest = round_up(lr + x.q1() + x.t1() + x.imag())  # |s - l_xi . xi - l_tau tau|
        l = None if x.l is None else f1 * x.l
        Q = None if x.Q is None else f1 * x.Q
        T = None if x.T is None else f1 * x.T
        S2 = None if x.S is None else f1 * x.S
        if x.xi:
            outer = x.l[:mq, None] * x.l[None, :mq]
            Q = _add_opt(Q, 0.5 * f2 * outer)
            if x.tau:
                T = _add_opt(T, f2 * x.l[mq] * x.l[:mq])
        if x.tau and x.l is not None:
            S2 = _add_opt(S2, 0.5 * f2 * x.l[mq] * x.l[mq])
        # f(c + s) = f(c) + f'(c) s + f''(c) s^2 / 2 + f'''(X) s^3 / 6; the polynomial keeps
        # f(c) -> c, f1 (l xi + Q + tau T + S tau^2) and f2/2 (l_xi . xi + l_tau tau)^2; the
        # rest (everything with the other terms) goes to the interval.
        lin_lo, lin_hi = _scale(f1, x.lo, x.hi)
        s2_rest = round_up(2 * (lq + lt) * rest + rest * rest)
        bound = round_up(
            F1.rad * S
            + 0.5 * np.abs(f2) * s2_rest
            + 0.5 * F2.rad * S * S
            + F3.mag * S * S * S / 6.0
            + F0.rad
            + COEFFICIENT_ROUNDING * (np.abs(f1) * S + np.abs(f2) * S * S + np.abs(F0.mid))
        )
        c = np.add(F0.mid, np.zeros(np.shape(x.c)))  # a numpy scalar for a scalar model
        lo, hi = _down(lin_lo - bound), _upn(lin_hi + bound)
        return TaylorModel(c, l, Q, lo, hi, mq, x.xi, T, x.tau, S2)


def eigen_quadratic_range(Q) -> tuple:
    """Interval of ``xi' Q xi`` over xi in [-1, 1]^m for symmetric Q (m, m) or a batch
    (m, m, K), from its eigen-decomposition in floating point, ``Q = V diag(lam) V' + E``:
    ``xi'Q xi = sum_k lam_k (v_k' xi)^2 + xi'E xi`` holds exactly for the computed ``V``,
    ``lam`` (whatever their accuracy) with ``E`` their exact residual, so with
    ``0 <= (v_k' xi)^2 <= (|v_k|_1)^2`` and ``|xi'E xi| <= sum |E_ij|`` (``E`` bounded with the
    rounding of its computation) the range is ``[sum_{lam < 0} lam_k |v_k|_1^2 - e,
    sum_{lam > 0} lam_k |v_k|_1^2 + e]``. Exact for a definite rank-one Q, where the entrywise
    bound is twice as wide."""
    Qk = np.moveaxis(Q, -1, 0) if Q.ndim == 3 else Q[None]
    m = Qk.shape[-1]
    lam, V = np.linalg.eigh(Qk)  # (K, m), (K, m, m): column k is v_k
    absV = np.abs(V)
    R = np.einsum("kij,kj,klj->kil", V, lam, V)
    R_err = (m + 2) * _EPS * np.einsum("kij,kj,klj->kil", absV, np.abs(lam), absV)
    E = np.abs(Qk - R) * (1.0 + 2 * _EPS) + R_err
    e = round_up(E.sum(axis=(1, 2)) * (1.0 + (m * m + 2) * _EPS))
    square = round_up((absV.sum(axis=1) * (1.0 + (m + 2) * _EPS)) ** 2)  # (K, m): |v_k|_1^2
    neg = (np.minimum(lam, 0.0) * square).sum(axis=1)
    pos = (np.maximum(lam, 0.0) * square).sum(axis=1)
    lo = neg - round_up(np.abs(neg)) * (m + 2) * _EPS - e
    hi = pos + round_up(np.abs(pos)) * (m + 2) * _EPS + e
    lo, hi = lo - round_up(np.abs(lo)) * 1e-12, hi + round_up(np.abs(hi)) * 1e-12
    return (lo, hi) if Q.ndim == 3 else (lo[0], hi[0])


_EPS = np.finfo(float).eps


def _down(x):
    return np.nextafter(x, -np.inf)


def _scale(a, lo, hi):
    """``a [lo, hi]`` for floats a, rounded outward."""
    p, q = a * lo, a * hi
    return _down(np.minimum(p, q)), _upn(np.maximum(p, q))


def _product(alo, ahi, blo, bhi):
    """``[alo, ahi] [blo, bhi]``, rounded outward."""
    p1, p2, p3, p4 = alo * blo, alo * bhi, ahi * blo, ahi * bhi
    lo = np.minimum(np.minimum(p1, p2), np.minimum(p3, p4))
    hi = np.maximum(np.maximum(p1, p2), np.maximum(p3, p4))
    return _down(lo), _upn(hi)


def _upn(x):
    return np.nextafter(x, np.inf)


def _add_opt(a, b):
    if a is None:
        return b
    return a if b is None else a + b


def power_interval(x: Interval, num: int, den: int) -> Interval:
    """``x^(num / den)`` for den in (1, 2) (den = 2 needs x > 0)."""
    if den == 1:
        return x**num
    root = isqrt(x)
    out = root ** abs(num)
    return out.reciprocal() if num < 0 else out


def tm_power(u: TaylorModel, num: int, den: int) -> TaylorModel:
    """``u^(num / den)``: positive integer powers by products, the rest by expansion."""
    if den == 1 and num >= 1:
        out = u
        for _ in range(num - 1):
            out = out * u
        return out
    a = num / den

    def deriv(order):
        coefficient = 1.0
        for j in range(order):
            coefficient *= a - j

        def f(x):
            return power_interval(x, num - order * den, den) * coefficient

        return f

    return u.unary(deriv(0), deriv(1), deriv(2), deriv(3))


def tm_sin(u: TaylorModel) -> TaylorModel:
    return u.unary(isin, icos, lambda x: -isin(x), lambda x: -icos(x))


def tm_cos(u: TaylorModel) -> TaylorModel:
    return u.unary(icos, lambda x: -isin(x), lambda x: -icos(x), isin)


def tm_atan2(y: TaylorModel, x: TaylorModel) -> TaylorModel:
    """atan2 of two models without quadratic terms or xi-dependence (reference-only values,
    x > 0): first order in rho, the second order bounded by the interval Hessian."""
    mq = y.m_q
    if x.xi or y.xi:
        raise NotImplementedError("atan2 of the error state")
    X, Y = x.bound(), y.bound()
    if np.any(X.lo <= 0):  # off the branch cut, atan2 is smooth and the expansion holds
        raise ValueError(f"atan2 needs x > 0 over the model's range, got x >= {X.lo.min()!r}")
    px, py = Interval(x.c), Interval(y.c)
    r2 = px * px + py * py
    fx, fy = -py / r2, px / r2  # d atan2(y, x) / dx, / dy at the centre
    R2 = X * X + Y * Y
    R4 = R2 * R2
    hxx, hxy = (X * Y * 2.0) / R4, (Y * Y - X * X) / R4
    Sx, Sy = x.deviation(), y.deviation()
    l = _add_opt(None if x.l is None else fx.mid * x.l, None if y.l is None else fy.mid * y.l)
    S = _add_opt(None if x.S is None else fx.mid * x.S, None if y.S is None else fy.mid * y.S)
    F0 = iatan2(py, px)
    lin = Interval(x.lo, x.hi) * fx.mid + Interval(y.lo, y.hi) * fy.mid
    bound = round_up(
        fx.rad * Sx
        + fy.rad * Sy
        + 0.5 * (hxx.mag * (Sx * Sx + Sy * Sy) + 2 * hxy.mag * Sx * Sy)
        + F0.rad
        + COEFFICIENT_ROUNDING * (np.abs(fx.mid) * Sx + np.abs(fy.mid) * Sy + np.abs(F0.mid))
    )
    c = np.add(F0.mid, np.zeros(np.shape(x.c)))
    lo, hi = _down(lin.lo - bound), _upn(lin.hi + bound)
    return TaylorModel(c, l, None, lo, hi, mq, False, None, x.tau or y.tau, S)


def linear_combination(M: np.ndarray, models: list, m_q: int) -> list:
    """``M @ models`` for a float matrix M (rows: outputs), rounded into the remainders."""
    out = []
    for row in M:
        acc = None
        for coefficient, model in zip(row, models, strict=True):
            if coefficient == 0.0:
                continue
            term = model.scale(coefficient)
            acc = term if acc is None else acc + term
        if acc is None:
            zero = np.zeros_like(models[0].c)
            acc = TaylorModel(zero, None, None, zero, zero, m_q, False, tau=models[0].tau)
        out.append(acc)
    return out


def inverse_enclosure(T: np.ndarray, what: str = "shape matrix") -> tuple[np.ndarray, float]:
    """``(X, delta)`` with ``|T^-1 - X| <= delta`` entrywise: ``X = inv(T)`` in floating point,
    ``R = I - T X`` bounded with rounding, and ``|T^-1 - X| <= ||X|| r / (1 - r)`` for
    ``r = ||R||_inf < 1/2``. ``what`` names T in the errors."""
    n = T.shape[0]
    try:
        X = np.linalg.inv(T)
    except np.linalg.LinAlgError as err:
        raise ValueError(f"{what} is singular: {err}") from err
    gamma = (n + 2) * np.finfo(float).eps
    resid = np.abs(np.eye(n) - T @ X) + gamma * (np.abs(T) @ np.abs(X) + np.eye(n))
    r = float(np.nextafter(resid.sum(axis=1).max(), np.inf))
    if not r < 0.5:
        raise ValueError(f"{what} is too ill-conditioned to invert rigorously (r = {r})")
    delta = np.nextafter(np.abs(X).sum(axis=1).max() * r / (1.0 - r) * (1 + 4 * gamma), np.inf)
    return X, float(delta)
