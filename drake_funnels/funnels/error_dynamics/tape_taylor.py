"""The interval tape's Taylor models: the linearisation remainder over an error set.

:func:`taylor_models` evaluates the tape's program (``tape_graph``) on second-order Taylor
models (``funnels/arithmetic/taylor_model.py``). :class:`RemainderModel` bounds the
linearisation remainder ``F(z, rho) - AB z`` of ``funnels.interval`` over a step's error set
with them, in the set's shape coordinates; the error-dependent nodes run either as
``TaylorModel`` numpy code or as one compiled program (``tape_taylor_program``, the default,
``IntervalTape.compiled_remainder``; the same arithmetic).

Functions take the tape (an ``IntervalTape``) and read its public attributes (``ops``,
``outputs``, ``depends_on_error``, ``n``, ``d``, ``k``, ``P``, ``X``, ``Q_delta``).
"""

from __future__ import annotations

import numpy as np

from drake_funnels.funnels.arithmetic import taylor_model as tm
from drake_funnels.funnels.arithmetic.interval_arithmetic import Interval
from drake_funnels.funnels.arithmetic.taylor_model import round_up
from drake_funnels.funnels.error_dynamics.tape_taylor_program import (
    StepLoader,
    compiled_remainder_bound,
)

_EPS = np.finfo(float).eps


def taylor_models(tape, e_models, w_models, r_models, shared=None) -> list:
    """Every node as a Taylor model, for inputs given as Taylor models (``e_models``: the
    state error in state coordinates). ``shared(t)``: the model of reference-only node t
    (evaluated once for all steps) instead of evaluating it again."""
    cols = {"e": e_models, "w": w_models, "r": r_models}
    m_q = e_models[0].m_q
    lift = [None] * len(tape.ops)
    dep = tape.depends_on_error
    for t, op in enumerate(tape.ops):
        kind = op[0]
        if shared is not None and not dep[t]:
            lift[t] = shared(t)
        elif kind == "input":
            lift[t] = cols[op[1]][op[2]]
        elif kind == "const":
            lift[t] = tm.TaylorModel.constant(Interval(float(op[1])), m_q)
        elif kind == "rational":
            lift[t] = tm.TaylorModel.constant(Interval(float(op[1])) / float(op[2]), m_q)
        elif kind in ("add", "mul"):
            # reference-only factors first: their products carry no quadratic terms
            args = sorted((lift[a] for a in op[1]), key=lambda u: u.xi)
            out = args[0]
            for a in args[1:]:
                out = out + a if kind == "add" else out * a
            lift[t] = out
        elif kind == "pow":
            lift[t] = tm.tm_power(lift[op[1]], op[2], op[3])
        elif kind == "sin":
            lift[t] = tm.tm_sin(lift[op[1][0]])
        elif kind == "cos":
            lift[t] = tm.tm_cos(lift[op[1][0]])
        elif kind == "atan2":
            lift[t] = tm.tm_atan2(*(lift[a] for a in op[1]))
    return lift


# -- the reference as models -------------------------------------------------------------------
def _reference_models(lo, hi, k: int, m: int, p: int, m_q: int) -> list:
    """Per reference entry j < k, over each step (rows of lo, hi: (num_steps, k)), the model
    of its interval: the centre plus the radius times the shared variable ``p + j``."""
    c = 0.5 * (lo + hi)
    rad = round_up(np.maximum(hi - c, c - lo))
    models = []
    for j in range(k):
        l = np.zeros((m, c.shape[0]))
        l[p + j] = rad[:, j]
        zero = np.zeros(c.shape[0])
        models.append(tm.TaylorModel(c[:, j].copy(), l, None, zero, zero, m_q, False))
    return models


def _reference_models_in_time(c, a, b, k: int, m: int, p: int, m_q: int) -> list:
    """Per reference entry j < k, ``c + a tau + b v_j`` over each step ((num_steps, k) arrays;
    ``tau`` the variable ``p``, ``v_j`` the variable ``p + 1 + j``)."""
    models = []
    for j in range(k):
        l = np.zeros((m, c.shape[0]))
        l[p] = a[:, j]  # tau
        l[p + 1 + j] = b[:, j]  # the rest of the step's variation, one variable each
        zero = np.zeros(c.shape[0])
        models.append(tm.TaylorModel(c[:, j].copy(), l, None, zero, zero, m_q, False, tau=True))
    return models


def _step_model(model, i, m_q: int):
    """The model of step(s) i of a model over all steps."""

    def take(x):  # the last axis is the step's (scalars broadcast); one step: scalar
        return x if x is None or np.ndim(x) == 0 else x[..., i]

    return tm.TaylorModel(
        take(model.c),
        take(model.l),
        take(model.Q),
        take(model.lo),
        take(model.hi),
        m_q,
        model.xi,
        take(model.T),
        model.tau,
        take(model.S),
    )


# -- products with the steps' axis last (one step: the plain products, to the bit) ------------
def _mat_vec_steps(A, v):  # (n, p, L) (p, L) -> (n, L)
    return np.einsum("np...,p...->n...", A, v)


def _mat_mat_steps(A, B):  # (n, p, L) (p, q) -> (n, q, L)
    return np.einsum("np...,pq->nq...", A, B)


def _dot_steps(a, b):  # (p, L) (p, L) -> (L,)
    return (a * b).sum(axis=0)


def _matmul(A, B):
    return A @ B


# -- the bound over a set ----------------------------------------------------------------------
def _box_of_set(Tf, yz_lo, yz_hi, delta):
    """``(y_mid, y_rad)``: the box [yz_lo, yz_hi] of the set ``{Tf y + delta}`` with the
    residual ``delta`` absorbed into the box of y rigorously."""
    X_T, dT = tm.inverse_enclosure(Tf)
    spill = round_up((np.abs(X_T) + dT) @ delta)
    y_lo, y_hi = yz_lo - spill, yz_hi + spill
    y_mid = 0.5 * (y_lo + y_hi)
    y_rad = round_up(np.maximum(y_hi - y_mid, y_mid - y_lo))
    return y_mid, y_rad


def _error_map(tape, Tf, y_mid, y_rad):
    """``(M, e_err)``: the state error ``e = X q`` (X: the float inverse of P, ``|P^-1 - X| <=
    Q_delta``), ``q = T y``, as ``e = M y`` with ``M = X T`` and the error bound ``e_err``."""
    n = tape.n
    T = Tf[:n, :n]
    M = tape.X @ T
    q_mag = np.abs(T) @ (np.abs(y_mid[:n]) + y_rad[:n])
    e_err = round_up(
        tape.Q_delta * q_mag.sum(axis=0)
        + (n + 2) * _EPS * (np.abs(tape.X) @ q_mag + np.abs(M) @ np.abs(y_mid[:n]))
    )
    return M, e_err


def _linearisation(AB, AB_time, Tf, y_mid, y_rad, steps: bool):
    """``(L, lin_c, lin_err, L_t, lin_t)``: ``(AB + tau AB_time) z = L y + tau L_t y`` for
    ``z = Tf y``, ``y = y_mid + y_rad xi``: ``lin_c = L y_mid``, ``lin_t = L_t y_mid``
    (``L_t``, ``lin_t`` None without ``AB_time``) and the bound ``lin_err`` of their rounding."""
    mat_vec, mat_mat = (_mat_vec_steps, _mat_mat_steps) if steps else (_matmul, _matmul)
    p = Tf.shape[0]
    L = mat_mat(AB, Tf)
    lin_c = mat_vec(L, y_mid)
    y_mag = np.abs(Tf) @ (np.abs(y_mid) + y_rad)
    lin_err = round_up((p + 2) * _EPS * mat_vec(np.abs(AB), y_mag))
    L_t = lin_t = None
    if AB_time is not None:
        L_t = mat_mat(AB_time, Tf)
        lin_t = mat_vec(L_t, y_mid)
        lin_err = round_up(lin_err + (p + 2) * _EPS * mat_vec(np.abs(AB_time), y_mag))
    return L, lin_c, lin_err, L_t, lin_t


def _input_models(tape, M, y_mid, y_rad, e_err, m: int, timed: bool):
    """``(e_models, w_models)``: ``e = M (y_mid + y_rad xi) + [-e_err, e_err]`` and ``w_j =
    y_mid + y_rad xi`` as models (scalar models for one step: ``TaylorModel`` without the K
    axis)."""
    n, d = tape.n, tape.d
    m_q = n + d
    K = y_mid.shape[1:]
    e_models, w_models = [], []
    for a in range(n):
        l = np.zeros((m, *K))
        l[:n] = M[a].reshape(M[a].shape + (1,) * len(K)) * y_rad[:n]
        c = M[a] @ y_mid[:n]
        err = e_err[a] + (n + 2) * _EPS * (np.abs(M[a]) @ (np.abs(y_mid[:n]) + y_rad[:n]))
        err = round_up(err)
        e_models.append(tm.TaylorModel(c, l, None, -err, err, m_q, True, tau=timed))
    for j in range(d):
        l = np.zeros((m, *K))
        l[n + j] = y_rad[n + j]
        zero = np.zeros(K)[()]
        w_models.append(tm.TaylorModel(y_mid[n + j], l, None, zero, zero, m_q, True, tau=timed))
    return e_models, w_models


def _subtract_linearisation(row, a: int, linear, y_rad, m: int, timed: bool, steps: bool):
    """``(lo, hi)``: the bound of output row a's model ``row`` less its linearisation
    (``linear`` from :func:`_linearisation`), with the rounding of the products and of the
    differences (relative to both terms) in the remainder."""
    L, lin_c, lin_err, L_t, lin_t = linear
    dot = _dot_steps if steps else _matmul
    p = row.m_q
    K = y_rad.shape[1:]
    l = np.zeros((m, *K)) if row.l is None else row.l.copy()
    err = lin_err[a] + round_up(
        4 * _EPS * (dot(np.abs(L[a]), y_rad) + abs(lin_c[a]) + np.abs(l[:p]).sum(axis=0))
    )
    l[:p] -= L[a] * y_rad
    T_row = row.T
    if timed:
        old_t = abs(l[p]) + (0.0 if T_row is None else np.abs(T_row).sum(axis=0))
        l[p] -= lin_t[a]
        T_row = -L_t[a] * y_rad if T_row is None else T_row - L_t[a] * y_rad
        err = round_up(err + 4 * _EPS * (dot(np.abs(L_t[a]), y_rad) + abs(lin_t[a]) + old_t))
    out = tm.TaylorModel(
        row.c - lin_c[a], l, row.Q, row.lo - err, row.hi + err, p, True, T_row, timed, row.S
    ).bound()
    return out.lo, out.hi


class RemainderModel:
    """``rem(i, shape, AB, AB_time=None)``: an enclosure of the linearisation remainder
    ``F(z, rho) - AB z`` over step i's error set, for every reference ``rho`` in the step's
    enclosure ``R[i]`` ((num_steps, k) Interval), by second-order Taylor models in the set's
    shape coordinates (``shape``: ``(Tf, yz, delta, outer)`` from ``funnels.interval``'s shape
    coordinates; ``AB``: (n, n + d), tape coordinates). Uses ``F(z, rho) = f(x_nom(r) + e, w,
    r) - f(x_nom(r), 0, r)`` (``F(0, rho(t)) = 0`` along the reference), with ``rho`` as shared
    linear variables so that the reference's variation over the step cancels.

    With ``reference_in_time = (c, a, b)`` ((num_steps, k) arrays: over step i the reference
    is ``r(t) in c + a tau + [-b, b]``, ``tau`` in [-1, 1] the normalised time over the step)
    the reference is a model in ``tau``, products of the error with ``tau`` are kept, and
    ``rem`` encloses ``F(z, rho(t)) - (AB + tau AB_time) z`` over the step (``AB_time``:
    (n, n + d), the linearisation's first-order change over half a step; ``funnels.interval``'s
    time-varying linearisation). :meth:`steps` bounds several steps at once."""

    def __init__(self, tape, R, reference_in_time=None):
        n, d, k = tape.n, tape.d, tape.k
        p = n + d
        self.tape, self.m_q = tape, p
        num_steps = R.lo.shape[0]
        self.timed = timed = reference_in_time is not None
        self.m = m = p + k + int(timed)
        zero = np.zeros(num_steps)
        zero_model = tm.TaylorModel(zero, None, None, zero, zero, p, False, tau=timed)
        if timed:
            references = _reference_models_in_time(*reference_in_time, k, m, p, p)
        else:
            references = _reference_models(R.lo, R.hi, k, m, p, p)
        #: Every node's model over all steps at zero error.
        self.nodes = taylor_models(tape, [zero_model] * n, [zero_model] * d, references)
        self.loader = None
        if tape.compiled_remainder:
            self.loader = StepLoader(tape, self.nodes, num_steps, m, p, timed)

    def _shared(self, steps):
        """``shared(t)`` for :func:`taylor_models`: node t's model at the step(s) ``steps``."""
        return lambda t: _step_model(self.nodes[t], steps, self.m_q)

    def _check_time(self, AB_time) -> None:
        if (AB_time is not None) != self.timed:
            raise ValueError("AB_time goes with a remainder model made with reference_in_time")

    def __call__(self, i: int, shape, AB: np.ndarray, AB_time: np.ndarray | None = None):
        """The enclosure (an Interval (n,)) for step i over the set ``shape``."""
        self._check_time(AB_time)
        Tf, yz, delta, _ = shape
        y_mid, y_rad = _box_of_set(Tf, yz.lo, yz.hi, delta)
        if self.loader is None:
            lo, hi = self._numpy_bound(Tf, y_mid, y_rad, AB, AB_time, self._shared(i), False)
            return Interval(lo, hi)
        M, e_err = _error_map(self.tape, Tf, y_mid, y_rad)
        linear = _linearisation(AB, AB_time, Tf, y_mid, y_rad, False)
        loader = self.loader
        lo, hi = compiled_remainder_bound(
            self.tape, loader.store, lambda store: loader(store, i), M, y_mid, y_rad, e_err, linear
        )
        return Interval(lo, hi)

    def steps(self, steps, Tf, y_lo, y_hi, delta, AB, AB_time=None):
        """The enclosure for several steps at once (vectorised over them, one shape matrix
        ``Tf``): ``y_lo, y_hi, delta`` (len(steps), n + d) the boxes and residual bounds of
        their sets in ``Tf``'s coordinates, ``AB``/``AB_time`` (len(steps), n, n + d). Returns
        an Interval (len(steps), n)."""
        self._check_time(AB_time)
        steps = np.asarray(steps)
        y_mid, y_rad = _box_of_set(Tf, y_lo.T, y_hi.T, delta.T)
        lo, hi = self._numpy_bound(
            Tf,
            y_mid,
            y_rad,
            np.moveaxis(AB, 0, -1),
            None if AB_time is None else np.moveaxis(AB_time, 0, -1),
            self._shared(steps),
            True,
        )
        return Interval(lo.T, hi.T)

    def _numpy_bound(self, Tf, y_mid, y_rad, AB, AB_time, shared, steps: bool):
        """``(lo, hi)``, each (n,) for one step or (n, L) for L steps (``steps``; y_mid, y_rad
        (p, L), AB (n, p, L)): the bound with ``TaylorModel``'s numpy operations."""
        tape, m, timed = self.tape, self.m, self.timed
        n = tape.n
        M, e_err = _error_map(tape, Tf, y_mid, y_rad)
        linear = _linearisation(AB, AB_time, Tf, y_mid, y_rad, steps)
        e_models, w_models = _input_models(tape, M, y_mid, y_rad, e_err, m, timed)
        # the reference enters only through reference-only nodes, all shared
        lift = taylor_models(tape, e_models, w_models, None, shared=shared)
        at_z = [lift[o] for o in tape.outputs]
        diff = [a + shared(o).scale(-1.0) for a, o in zip(at_z, tape.outputs, strict=True)]
        rows = tm.linear_combination(tape.P, diff, self.m_q)  # tape coordinates y' = P e'
        K = y_mid.shape[1:]
        lo, hi = np.empty((n, *K)), np.empty((n, *K))
        for a, row in enumerate(rows):
            lo[a], hi[a] = _subtract_linearisation(row, a, linear, y_rad, m, timed, steps)
        return lo, hi
