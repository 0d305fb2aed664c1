"""The interval tape: forward-mode interval differentiation of a closed loop's expression graph.

Moved out of the drone module; see the class docstrings.
"""

from __future__ import annotations

import numpy as np

from drake_funnels.funnels.validation import nominal_expressions


class _Dual:
    """Value, gradient (p, K) and Hessian (its upper triangle, (p (p + 1) / 2, K), see
    ``_triangle``) as Intervals; None where identically 0."""

    __slots__ = ("v", "g", "H")

    def __init__(self, v, g=None, H=None):
        self.v, self.g, self.H = v, g, H


def _iv(lo, hi=None):
    from drake_funnels.funnels.arithmetic.interval_arithmetic import Interval

    obj = object.__new__(Interval)
    obj.lo, obj.hi = lo, lo if hi is None else hi
    return obj


#: Outward rounding of the tape's fast interval operations: a correctly rounded product or
#: sum ``r`` differs from the exact value by at most half an ulp, ``<= 2^-53 |r|`` (plus
#: 2^-1075 for subnormals); moving each end by ``2^-51 |r| + 1e-300`` outward (the move itself
#: rounded to nearest) therefore encloses the exact value.
_REL, _ABS = 2.0**-51, 1e-300


def _fmul(a, b):
    """Interval product, rounded outward like ``Interval.__mul__`` but without its
    allocations (the Hessian arrays are large)."""
    p1, p2, p3, p4 = a.lo * b.lo, a.lo * b.hi, a.hi * b.lo, a.hi * b.hi
    lo = np.minimum(np.minimum(p1, p2), np.minimum(p3, p4))
    hi = np.maximum(np.maximum(p1, p2), np.maximum(p3, p4))
    return _iv(lo - (np.abs(lo) * _REL + _ABS), hi + (np.abs(hi) * _REL + _ABS))


def _fadd(a, b):
    lo, hi = a.lo + b.lo, a.hi + b.hi
    return _iv(lo - (np.abs(lo) * _REL + _ABS), hi + (np.abs(hi) * _REL + _ABS))


def _add_opt(a, b):
    if a is None:
        return b
    return a if b is None else _fadd(a, b)


_TRIANGLES: dict = {}


def _triangle(p: int):
    """``(I, J, FULL)`` for Hessians stored as their upper triangle, (p (p + 1) / 2, K): entry
    t holds H[I[t], J[t]] (I <= J); ``H[FULL]`` is the full (p, p, K) array."""
    if p not in _TRIANGLES:
        I, J = np.triu_indices(p)
        full = np.empty((p, p), dtype=np.intp)
        full[I, J] = full[J, I] = np.arange(len(I))
        _TRIANGLES[p] = (I, J, full)
    return _TRIANGLES[p]


def _full_hessian(H, p: int):
    """The full (p, p, K) Interval of a triangle-stored Hessian (``_triangle``)."""
    full = _triangle(p)[2]
    return _iv(H.lo[full], H.hi[full])


def _take(a, index):
    return _iv(a.lo[index], a.hi[index])


def _dual_mul(a: _Dual, b: _Dual, second: bool) -> _Dual:
    v = _fmul(a.v, b.v)
    g = _add_opt(None if b.g is None else _fmul(a.v, b.g), None if a.g is None else _fmul(b.v, a.g))
    H = None
    if second:
        H = _add_opt(
            None if b.H is None else _fmul(a.v, b.H), None if a.H is None else _fmul(b.v, a.H)
        )
        if a.g is not None and b.g is not None:
            # (a_i b_j + a_j b_i) on the triangle: the sum the full array's cross + cross'
            # forms, in the same order (so the same floating-point values)
            I, J, _ = _triangle(a.g.lo.shape[0])
            cross = _fadd(_fmul(_take(a.g, I), _take(b.g, J)), _fmul(_take(a.g, J), _take(b.g, I)))
            H = _add_opt(H, cross)
    return _Dual(v, g, H)


def _dual_unary(u: _Dual, value, d1, d2, second: bool) -> _Dual:
    """f(u) with f(U) = value, f'(U) = d1, f''(U) = d2 (callables, evaluated lazily)."""
    if u.g is None:
        return _Dual(value())
    f1 = d1()
    g = _fmul(f1, u.g)
    H = None
    if second:
        I, J, _ = _triangle(u.g.lo.shape[0])
        H = _fmul(_fmul(_take(u.g, I), _take(u.g, J)), d2())
        if u.H is not None:
            H = _fadd(H, _fmul(f1, u.H))
    return _Dual(value(), g, H)


def _isum(x, axis: int = 0):
    """Sum of an Interval along ``axis``, rounded outward."""
    m = x.lo.shape[axis]
    slack = (m + 2) * np.finfo(float).eps * np.maximum(np.abs(x.lo), np.abs(x.hi)).sum(axis=axis)
    return _iv(
        np.nextafter(x.lo.sum(axis=axis) - slack, -np.inf),
        np.nextafter(x.hi.sum(axis=axis) + slack, np.inf),
    )


def _intersect(a, b):
    """a intersected with b where they overlap (both enclose the same quantity; where rounding
    left them disjoint, a is kept)."""
    lo, hi = np.maximum(a.lo, b.lo), np.minimum(a.hi, b.hi)
    bad = lo > hi
    if np.any(bad):
        lo, hi = np.where(bad, a.lo, lo), np.where(bad, a.hi, hi)
    return _iv(lo, hi)


def _stack_list(xs: list, lo: bool) -> np.ndarray:
    from drake_funnels.funnels.arithmetic.interval_arithmetic import Interval

    xs = [Interval.lift(x) for x in xs]
    shape = np.broadcast_shapes(*[np.shape(x.lo) for x in xs])
    return np.stack([np.broadcast_to(x.lo if lo else x.hi, shape) for x in xs])


def _point_combination(P: np.ndarray, lo: np.ndarray, hi: np.ndarray):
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


def _post_order(root, done: dict, children, visit) -> None:
    """Calls ``visit(node)`` on every node under ``root`` not yet in ``done``, children first
    (iteratively: the closed loop's expression graph is too deep for recursion); ``visit``
    must enter the node into ``done``."""
    stack = [root]
    while stack:
        top = stack[-1]
        if top in done:
            stack.pop()
            continue
        pending = [a for a in children(top) if a not in done]
        if pending:
            stack.extend(pending)
            continue
        stack.pop()
        visit(top)


class _Tape:
    """The closed loop's error dynamics ``e' = F(e, w, rho)`` as a straight-line program over
    the SymPy DAG (shared subexpressions evaluated once), evaluated with forward-mode
    automatic differentiation (first and second order) in interval arithmetic.

    ``prepare_error_dynamics`` in ``funnels/interval.py`` differentiates the SymPy expression
    trees themselves, which for the quadrotor (rpy'' is ~1e5 operations as a tree, ~400 as a
    DAG) did not finish in 10 minutes; this evaluates the same expressions in milliseconds.

    The tube bounds (values, gradients, Hessians over a tube, :meth:`_cached`) run as one
    compiled program by default (``compiled_duals``, ``funnels.dual_kernel``: the arithmetic of
    :meth:`evaluate_nodes` and ``_tighten``, only the gradient and Hessian entries that are
    not identically zero computed); :meth:`evaluate_nodes` stays the reference the tests
    compare it with.

    Coordinates: the tape's inputs and outputs are ``y = P e`` for an invertible ``P``
    (``set_transform``; ``P^-1`` enclosed rigorously), so that ``funnels.interval`` works on
    well-scaled boxes. Rigour: every operation is an interval operation rounded outward
    (``_fmul``, ``_fadd``, the ``interval_arithmetic`` functions for sqrt, sin, cos, atan2);
    the value, gradient and Hessian of every node enclose the true ranges over the input box,
    and ``_tighten`` intersects each with its mean-value form about ``e = w = 0``, which keeps
    that property (``mean_value_nodes``; about 3x narrower Jacobians in the angular rows).
    """

    def __init__(self, dynamics, nominal_map, transform=None):
        import sympy

        from drake_funnels.funnels.arithmetic.interval_arithmetic import LAMBDIFY_MODULE

        symbols, exprs = dynamics.sympy_form()
        n, d, k = dynamics.num_states, dynamics.num_disturbances, dynamics.num_reference
        self.n, self.d, self.k = n, d, k
        xs, ws, rs = symbols[:n], symbols[n : n + d], symbols[n + d :]
        es = sympy.symbols(f"e0:{n}")
        #: x_nom(r), the nominal state of a reference (SymPy in, SymPy or floats out).
        self.nominal_map = nominal_map
        xnom = nominal_expressions(nominal_map, rs, n)
        self._nominal = sympy.lambdify(list(rs), xnom, modules=[LAMBDIFY_MODULE], cse=True)
        self.set_transform(np.eye(n) if transform is None else transform)
        #: Tighten every node by its mean-value form about e = w = 0 (see ``_tighten``).
        self.mean_value_nodes = True
        #: Also bound the linearisation remainder by second-order Taylor models in the error
        #: set's shape coordinates (``remainder_model``).
        self.taylor_remainder = True
        #: Run the remainder's Taylor-model additions and products one step at a time as one
        #: compiled program (``funnels.taylor_kernel``; False: ``TaylorModel``'s numpy code,
        #: the same arithmetic, about 30x slower on the drone).
        self.compiled_remainder = True
        #: Evaluate the tube bounds' values, gradients and Hessians as one compiled program
        #: (``funnels.dual_kernel``; False: :meth:`evaluate_nodes`' numpy code, the same
        #: arithmetic).
        self.compiled_duals = True

        def nominal_interval(*r):
            return self.to_y(self.nominal_state_interval(*r))

        self.nominal_interval = nominal_interval
        # Substitute x = x_nom(r) + e on the DAG (memoised, so shared nodes stay shared).
        memo = {x: xn + e for x, xn, e in zip(xs, xnom, es, strict=True)}

        def substitute(node):
            def build(top):
                memo[top] = top.func(*[memo[a] for a in top.args]) if top.args else top

            _post_order(node, memo, lambda top: top.args, build)
            return memo[node]

        outputs = [substitute(e) for e in exprs]
        # Topological order of the new DAG.
        index: dict = {}
        self.ops: list = []
        inputs = {s: ("e", i) for i, s in enumerate(es)}
        inputs |= {s: ("w", j) for j, s in enumerate(ws)}
        inputs |= {s: ("r", j) for j, s in enumerate(rs)}

        def children(top):  # a power's exponent is a constant of the op, not a node
            return [top.base] if isinstance(top, sympy.Pow) else top.args

        def emit(top):
            index[top] = len(self.ops)
            self.ops.append(self._op(top, inputs, index, sympy))

        for out in outputs:
            _post_order(out, index, children, emit)
        self.outputs = [index[o] for o in outputs]
        #: Per node: whether it depends on e or w (else on the reference only).
        self.depends_on_error = self._depends_on_error()
        self._cache: dict = {}
        self._dual_program_cache: dict | None = None

    # -- the linear change of coordinates y = P e ----------------------------------------
    def set_transform(self, P) -> None:
        """Use the coordinates ``y = P e`` (P: (n, n) floats, invertible). ``P^-1`` is enclosed
        rigorously: ``X = inv(P)`` in floating point, ``R = I - P X`` bounded with rounding,
        and ``|P^-1 - X| <= ||X|| r / (1 - r)`` entrywise for ``r = ||R||_inf < 1``."""
        P = np.array(P, dtype=float)
        n = self.n
        if P.shape != (n, n) or not np.all(np.isfinite(P)):
            raise ValueError(f"transform must be a finite ({n}, {n}) matrix, got shape {P.shape}")
        from drake_funnels.funnels.arithmetic.taylor_model import inverse_enclosure

        X, delta = inverse_enclosure(P, "transform")
        self.P, self.X = P, X
        self.Q = _iv(np.nextafter(X - delta, -np.inf), np.nextafter(X + delta, np.inf))
        self.Q_delta = float(delta)
        self._cache = {}

    def nominal_state_interval(self, *r) -> list:
        """x_nom(r) (state coordinates) over intervals r."""
        from drake_funnels.funnels.arithmetic.interval_arithmetic import Interval

        return [Interval.lift(v) for v in self._nominal(*r)]

    def to_y(self, xs: list) -> list:
        """``P x`` for a list of n Intervals (each scalar or (K,)), rounded outward."""
        lo, hi = _point_combination(self.P, _stack_list(xs, lo=True), _stack_list(xs, lo=False))
        return [_iv(lo[i], hi[i]) for i in range(self.n)]

    def to_e(self, ys: list) -> list:
        """``P^-1 y`` for a list of n Intervals, with the enclosure Q of ``P^-1``."""
        from drake_funnels.funnels.arithmetic.interval_arithmetic import Interval

        ys = [Interval.lift(y) for y in ys]
        out = []
        for i in range(self.n):
            acc = None
            for j in range(self.n):
                q = _iv(self.Q.lo[i, j], self.Q.hi[i, j])
                if self.Q.lo[i, j] == 0.0 and self.Q.hi[i, j] == 0.0:
                    continue
                term = q * ys[j]
                acc = term if acc is None else acc + term
            out.append(acc if acc is not None else Interval(np.zeros_like(ys[0].lo)))
        return out

    @staticmethod
    def _op(node, inputs, index, sympy):
        if node in inputs:
            return ("input", *inputs[node])
        if isinstance(node, sympy.Rational) and not isinstance(node, sympy.Integer):
            return ("rational", int(node.p), int(node.q))
        if node.is_Number:
            value = float(node)
            if isinstance(node, sympy.Float) and node._prec > 53:
                raise NotImplementedError(f"constant {node} is not a double")
            return ("const", value)
        if isinstance(node, sympy.Add):
            return ("add", [index[a] for a in node.args])
        if isinstance(node, sympy.Mul):
            return ("mul", [index[a] for a in node.args])
        if isinstance(node, sympy.Pow):
            if not node.exp.is_Rational or node.exp.q not in (1, 2):
                raise NotImplementedError(f"power {node.exp} in the closed loop")
            return ("pow", index[node.base], int(node.exp.p), int(node.exp.q))
        for f in ("sin", "cos", "atan2"):
            if isinstance(node, getattr(sympy, f)):
                return (f, [index[a] for a in node.args])
        raise NotImplementedError(f"{type(node).__name__} in the closed loop's dynamics")

    def evaluate(self, e_cols, w_cols, r_cols, second: bool, centre=None) -> list:
        """Output duals (n) for e, w, r given as lists of Intervals or numbers, each scalar or
        of shape (K,). With ``centre`` (every node's dual at e = w = 0 from
        :meth:`evaluate_nodes`), each node is tightened by its mean-value form, see
        :meth:`_tighten`."""
        lift = self.evaluate_nodes(e_cols, w_cols, r_cols, second, centre)
        return [lift[o] for o in self.outputs]

    def evaluate_nodes(
        self, e_cols, w_cols, r_cols, second: bool, centre=None, reference_only: bool = False
    ) -> list:
        """Every node's dual (see :meth:`evaluate`); with ``reference_only``, only those of
        the nodes that do not depend on e or w (None for the others)."""
        from drake_funnels.funnels.arithmetic.interval_arithmetic import (
            Interval,
            iatan2,
            icos,
            isin,
            isqrt,
        )

        y_cols = [Interval.lift(c) for c in e_cols]
        e_cols = self.to_e(y_cols)
        cols = {"e": e_cols, "w": w_cols, "r": r_cols}
        sizes = [np.size(Interval.lift(c).lo) for c in (*e_cols, *w_cols, *r_cols)]
        K = max(sizes)
        p = self.n + self.d
        Z = None
        if centre is not None:  # the box of (y, w), (p, K)
            zs = [*y_cols, *[Interval.lift(c) for c in w_cols]]
            Z = _iv(
                np.stack([np.broadcast_to(z.lo, (K,)) for z in zs]),
                np.stack([np.broadcast_to(z.hi, (K,)) for z in zs]),
            )
        lift = [None] * len(self.ops)
        for t, op in enumerate(self.ops):
            if reference_only and self.depends_on_error[t]:
                continue
            kind = op[0]
            if kind == "input":
                col = Interval.lift(cols[op[1]][op[2]])
                v = _iv(np.broadcast_to(col.lo, (K,)), np.broadcast_to(col.hi, (K,)))
                g = H = None
                if op[1] == "w":
                    seed = np.zeros((p, K))
                    seed[self.n + op[2]] = 1.0
                    g = _iv(seed, seed)
                elif op[1] == "e":  # d e_i / d y = row i of P^-1
                    seed_lo, seed_hi = np.zeros((p, K)), np.zeros((p, K))
                    seed_lo[: self.n] = self.Q.lo[op[2]][:, None]
                    seed_hi[: self.n] = self.Q.hi[op[2]][:, None]
                    g = _iv(seed_lo, seed_hi)
                lift[t] = _Dual(v, g, None)
            elif kind == "const":
                lift[t] = _Dual(_iv(np.full(K, op[1])))
            elif kind == "rational":
                lift[t] = _Dual(Interval(np.full(K, float(op[1]))) / float(op[2]))
            elif kind == "add":
                args = [lift[a] for a in op[1]]
                v = args[0].v
                g, H = args[0].g, args[0].H
                for a in args[1:]:
                    v = _fadd(v, a.v)
                    g = _add_opt(g, a.g)
                    H = _add_opt(H, a.H) if second else None
                lift[t] = _Dual(v, g, H)
            elif kind == "mul":
                args = [lift[a] for a in op[1]]
                out = args[0]
                for a in args[1:]:
                    out = _dual_mul(out, a, second)
                lift[t] = out
            elif kind == "pow":
                u = lift[op[1]]
                num, den = op[2], op[3]
                lift[t] = self._pow(u, num, den, second, isqrt)
            elif kind in ("sin", "cos"):
                u = lift[op[1][0]]
                s = 1.0 if kind == "sin" else -1.0
                f, fp = (isin, icos) if kind == "sin" else (icos, isin)
                lift[t] = _dual_unary(
                    u,
                    lambda u=u, f=f: f(u.v),
                    lambda u=u, fp=fp, s=s: fp(u.v) * s,
                    lambda u=u, f=f: -f(u.v),
                    second,
                )
            elif kind == "atan2":
                y, x = (lift[a] for a in op[1])
                if y.g is not None or x.g is not None:
                    raise NotImplementedError("atan2 of the state in the closed loop")
                lift[t] = _Dual(iatan2(y.v, x.v))
            if Z is not None and kind != "input":
                self._tighten(lift[t], centre[t], Z, second)
        return lift

    def _dual_program(self) -> dict:
        """The error-dependent nodes of :meth:`evaluate_nodes` as a ``funnels.dual_kernel``
        program (n-ary additions and products as chains in the tape's order, as there; one
        slot per node, then the chains' intermediate results). Returns a dict: ``program``,
        ``has_g``, ``has_H`` (per slot), ``reference`` (the reference-only nodes' slots),
        ``outputs``, ``num_tightened``."""
        if self._dual_program_cache is not None:
            return self._dual_program_cache
        from drake_funnels.funnels.arithmetic import dual_kernel as dk

        dep = self.depends_on_error
        n, p = self.n, self.n + self.d
        full = _triangle(p)[2]
        # Per slot: the gradient entries and Hessian triangle entries that are not identically
        # zero (e_i depends on every y, w_j on itself).
        g_sets: list = [set() for _ in self.ops]
        h_sets: list = [set() for _ in self.ops]
        rows: list = []
        tightened = 0

        def pairs(a: set, b: set) -> set:
            return {int(full[i, j]) for i in a for j in b}

        def new_slot() -> int:
            g_sets.append(set())
            h_sets.append(set())
            return len(g_sets) - 1

        def emit(code, dst, a, b=0, num=0, den=0, c=-1):
            if code == dk.COPY:
                g, h = g_sets[a], h_sets[a]
            elif code == dk.ADD:
                g, h = g_sets[a] | g_sets[b], h_sets[a] | h_sets[b]
            elif code == dk.MUL:
                g = g_sets[a] | g_sets[b]
                h = h_sets[a] | h_sets[b] | pairs(g_sets[a], g_sets[b])
            else:  # unary
                g, h = g_sets[a], h_sets[a] | pairs(g_sets[a], g_sets[a])
            g_sets[dst], h_sets[dst] = g, h
            rows.append((code, dst, a, b, num, den, c))

        for t, op in enumerate(self.ops):
            if not dep[t]:
                continue
            kind = op[0]
            if kind == "input":
                g_sets[t] = set(range(n)) if op[1] == "e" else {n + op[2]}
                rows.append((dk.INPUT_E if op[1] == "e" else dk.INPUT_W, t, op[2], 0, 0, 0, -1))
                continue
            if kind in ("add", "mul"):
                code = dk.ADD if kind == "add" else dk.MUL
                args = op[1]
                if len(args) == 1:
                    emit(dk.COPY, t, args[0], c=tightened)
                acc = args[0]
                for i, b in enumerate(args[1:]):
                    last = i == len(args) - 2
                    dst = t if last else new_slot()
                    emit(code, dst, acc, b, c=tightened if last else -1)
                    acc = dst
            elif kind == "pow":
                num, den = op[2], op[3]
                if num == den:
                    emit(dk.COPY, t, op[1], c=tightened)
                else:
                    emit(dk.POW, t, op[1], 0, num, den, c=tightened)
            elif kind in ("sin", "cos"):
                emit(dk.SIN if kind == "sin" else dk.COS, t, op[1][0], c=tightened)
            else:
                raise NotImplementedError(f"{kind} of the state in the closed loop")
            tightened += 1

        def csr(sets):
            ptr = np.cumsum([0] + [len(x) for x in sets]).astype(np.int64)
            idx = np.array([j for x in sets for j in sorted(x)], dtype=np.int64)
            return ptr, idx

        self._dual_program_cache = {
            "program": np.array(rows, dtype=np.int64).reshape(-1, 7),
            "has_g": np.array([bool(x) for x in g_sets], dtype=np.bool_),
            "has_H": np.array([bool(x) for x in h_sets], dtype=np.bool_),
            "g_pattern": csr(g_sets),
            "h_pattern": csr(h_sets),
            "reference": np.array([t for t in range(len(self.ops)) if not dep[t]], np.int64),
            "outputs": np.array(self.outputs, dtype=np.int64),
            "num_tightened": tightened,
        }
        return self._dual_program_cache

    def _compiled_duals(self, e_cols, w_cols, r_cols, second: bool, centre: bool):
        """The outputs' gradients (n, p, K) and Hessian triangles (n, p (p + 1) / 2, K; None
        without ``second``) as :meth:`evaluate` computes them (with ``centre``: each node
        tightened by its mean-value form about e = w = 0), run by ``funnels.dual_kernel``."""
        from drake_funnels.funnels.arithmetic import dual_kernel as dk
        from drake_funnels.funnels.arithmetic.interval_arithmetic import Interval

        prog = self._dual_program()
        n, d = self.n, self.d
        p = n + d
        y_cols = [Interval.lift(c) for c in e_cols]
        w_cols = [Interval.lift(c) for c in w_cols]
        reference = self.evaluate_nodes(y_cols, w_cols, r_cols, False, reference_only=True)
        sizes = [np.size(Interval.lift(c).lo) for c in (*y_cols, *w_cols, *r_cols)]
        K = max(sizes)

        def rows(intervals):  # (len, K) arrays of lo and hi
            if not intervals:
                return np.zeros((0, K)), np.zeros((0, K))
            lo = np.stack([np.broadcast_to(c.lo, (K,)) for c in intervals])
            hi = np.stack([np.broadcast_to(c.hi, (K,)) for c in intervals])
            return np.ascontiguousarray(lo), np.ascontiguousarray(hi)

        ref_lo, ref_hi = rows([reference[t].v for t in prog["reference"]])
        W_lo, W_hi = rows(w_cols)
        I, J, full = _triangle(p)
        tri_I, tri_J = I.astype(np.int64), J.astype(np.int64)
        full = full.astype(np.int64)
        C = prog["num_tightened"]
        outputs = prog["outputs"]
        none2, none3 = np.zeros((1, 1)), np.zeros((1, 1, 1))  # arrays a pass does not use

        def run(E, W, second, tighten, Z, cv, cg, store):
            og = np.empty((len(outputs), p, K)), np.empty((len(outputs), p, K))
            tri = (len(outputs), len(tri_I), K)
            oh = (np.empty(tri), np.empty(tri)) if second else (none3, none3)
            sv = (np.empty((C, K)), np.empty((C, K))) if store else (none2, none2)
            sg = (np.empty((C, p, K)), np.empty((C, p, K))) if store else (none3, none3)
            dk.run_duals(
                prog["program"], prog["has_g"], prog["has_H"], *prog["g_pattern"],
                *prog["h_pattern"], prog["reference"],
                ref_lo, ref_hi, *E, *W, self.Q.lo, self.Q.hi, tri_I, tri_J, full,
                second, tighten, *Z, *cv, *cg, store, *sv, *sg,
                outputs, *og, *oh,
            )  # fmt: skip
            return og, (oh if second else None), sv, sg

        E = rows(self.to_e(y_cols))
        if centre:
            E0 = rows(self.to_e([_iv(np.zeros(1))] * n))
            zero_w = (np.zeros((d, K)), np.zeros((d, K)))
            _, _, sv, sg = run(E0, zero_w, False, False, (none2, none2), (none2, none2),
                               (none3, none3), True)  # fmt: skip
            Z = rows([*y_cols, *w_cols])
            og, oh, _, _ = run(E, (W_lo, W_hi), second, True, Z, sv, sg, False)
        else:
            og, oh, _, _ = run(E, (W_lo, W_hi), second, False, (none2, none2),
                               (none2, none2), (none3, none3), False)  # fmt: skip
        return og, oh

    @staticmethod
    def _tighten(node: _Dual, at_zero: _Dual, Z, second: bool) -> None:
        """Intersects a node's value (and gradient) with its mean-value form about z = 0:
        ``u(z) in u(0) + grad u(Z) . Z`` and ``grad u(z) in grad u(0) + H_u(Z) Z`` for every z in
        the box Z (which holds 0, so the segment [0, z] lies in Z). ``grad u(Z)`` and
        ``H_u(Z)`` are this pass's enclosures over Z, ``u(0)``, ``grad u(0)`` the first pass's
        at z = 0 (with the reference over its own interval). Both sides enclose the true range,
        so does their intersection; later nodes then use the tighter ranges."""
        if node.g is None:
            return
        node.v = _intersect(node.v, _fadd(at_zero.v, _isum(_fmul(node.g, Z))))
        if second and node.H is not None:
            slope = _isum(
                _fmul(_full_hessian(node.H, len(Z.lo)), _iv(Z.lo[None], Z.hi[None])), axis=1
            )
            base = at_zero.g if at_zero.g is not None else _iv(np.zeros_like(slope.lo))
            node.g = _intersect(node.g, _fadd(base, slope))

    @staticmethod
    def _pow(u: _Dual, num: int, den: int, second: bool, isqrt) -> _Dual:
        def power(x, a_num):  # x^(a_num / den), den in (1, 2)
            if den == 1:
                return x**a_num
            root = isqrt(x)
            out = root ** abs(a_num)
            return out.reciprocal() if a_num < 0 else out

        if num == den:
            return u
        a = num / den
        return _dual_unary(
            u,
            lambda: power(u.v, num),
            lambda: power(u.v, num - den) * a,
            lambda: power(u.v, num - 2 * den) * (a * (a - 1.0)),
            second,
        )

    # -- the ErrorDynamics callables ----------------------------------------------------
    def _split(self, args):
        n, d, k = self.n, self.d, self.k
        return list(args[:n]), list(args[n : n + d]), list(args[n + d : n + d + k])

    def _cached(self, args, second: bool):
        key = tuple(id(a) for a in args)
        hit = self._cache.get(key)
        if hit is not None and hit[0] is not None and (hit[2] is not None or not second):
            return hit
        from drake_funnels.funnels.arithmetic.interval_arithmetic import Interval

        e, w, r = self._split(args)
        try:
            use_centre = self.mean_value_nodes and all(
                np.all(Interval.lift(a).lo <= 0) and np.all(Interval.lift(a).hi >= 0)
                for a in (*e, *w)
            )
            if self.compiled_duals:
                (g_lo, g_hi), h_tri = self._compiled_duals(e, w, r, second, use_centre)
            else:
                centre = None
                if use_centre:
                    zero = [_iv(np.zeros(1))] * len(e)
                    centre = self.evaluate_nodes(zero, [0.0] * len(w), r, second=False)
                duals = self.evaluate(e, w, r, second, centre)
                g_lo, g_hi, h_tri = self._numpy_duals(duals, second)
        except ValueError as err:
            # sqrt / division over a box reaching zero: the tube blew up. A ValueError, so that
            # funnels.interval falls back from an (unvalidated) prediction pass to growing the
            # tubes step by step, and reports FunnelBlowUpError from the rigorous pass.
            raise ValueError(
                f"the drone's error dynamics are undefined over a tube: {err}"
            ) from err
        p = self.n + self.d
        # y' = P e': the Jacobian and Hessian in y are P times those of e' in y (exact
        # linear combinations, rounded outward).
        J_lo, J_hi = _point_combination(self.P, g_lo, g_hi)
        H_lo = H_hi = None
        if second:
            full = _triangle(p)[2]
            H_lo, H_hi = _point_combination(self.P, h_tri[0][:, full], h_tri[1][:, full])
        hit = (args, (J_lo, J_hi), (H_lo, H_hi) if second else None)
        self._cache = {key: hit}  # keeps args alive, so their ids stay unique
        return hit

    def _numpy_duals(self, duals: list, second: bool):
        """The output duals' gradients and Hessian triangles as stacked arrays (zero where a
        dual has none): ``g_lo, g_hi`` (n, p, K) and, with ``second``, ``(h_lo, h_hi)``
        (n, p (p + 1) / 2, K) (else None)."""
        K = duals[0].v.lo.shape[0]
        p = self.n + self.d
        zero_g, zero_H = np.zeros((p, K)), np.zeros((p * (p + 1) // 2, K))
        g_lo = np.stack([zero_g if u.g is None else u.g.lo for u in duals])
        g_hi = np.stack([zero_g if u.g is None else u.g.hi for u in duals])
        if not second:
            return g_lo, g_hi, None
        h_lo = np.stack([zero_H if u.H is None else u.H.lo for u in duals])
        h_hi = np.stack([zero_H if u.H is None else u.H.hi for u in duals])
        return g_lo, g_hi, (h_lo, h_hi)

    def jac_ew_interval(self, *args, second: bool = True):
        # Over a tube, _tube_bounds asks for the Hessian next with the same arguments.
        J_lo, J_hi = self._cached(args, second)[1]
        return [[_iv(J_lo[i, j], J_hi[i, j]) for j in range(J_lo.shape[1])] for i in range(self.n)]

    def hessian_bounds(self, *args) -> tuple[np.ndarray, np.ndarray]:
        """``(H_lo, H_hi)``, each (n, n + d, n + d, K): the interval Hessian of F over the
        box ``args`` (as :meth:`hessian_interval`, as arrays)."""
        return self._cached(args, True)[2]

    def jacobian_hessian_bounds(self, *args):
        """``(J_lo, J_hi, H_lo, H_hi)``: :meth:`jac_ew_interval` and :meth:`hessian_interval`
        over the box ``args`` as arrays (n, n + d, K) and (n, n + d, n + d, K)."""
        _, (J_lo, J_hi), (H_lo, H_hi) = self._cached(args, True)
        return J_lo, J_hi, H_lo, H_hi

    def hessian_interval(self, *args):
        H_lo, H_hi = self._cached(args, True)[2]
        p = H_lo.shape[1]
        return [
            [[_iv(H_lo[i, a, b], H_hi[i, a, b]) for b in range(p)] for a in range(p)]
            for i in range(self.n)
        ]

    def jac_ew_point(self, *args):
        from drake_funnels.funnels.arithmetic.interval_arithmetic import Interval

        lifted = [Interval.lift(np.asarray(a, dtype=float)) for a in args]
        J_lo, J_hi = self._cached(lifted, False)[1]
        mid = 0.5 * (J_lo + J_hi)
        return [[mid[i, j] for j in range(mid.shape[1])] for i in range(self.n)]

    def f_natural_interval(self, *args):
        """F over the box by the mean-value form about e = w = 0, where F(0, 0, rho(t)) = 0:
        ``F in J(hull(E, 0), W, R) (E, W)``."""
        from drake_funnels.funnels.arithmetic.interval_arithmetic import Interval, interval_matvec

        n, d = self.n, self.d
        ew = [Interval.lift(a) for a in args[: n + d]]
        if all(np.all(c.lo <= 0) and np.all(c.hi >= 0) for c in ew):
            J_lo, J_hi = self._cached(args, False)[1]
        else:
            hulled = [c.hull(0.0) for c in ew] + list(args[n + d :])
            J_lo, J_hi = self._cached(hulled, False)[1]
        K = J_lo.shape[-1]
        vec = _iv(
            np.stack([np.broadcast_to(c.lo, (K,)) for c in ew], axis=1),
            np.stack([np.broadcast_to(c.hi, (K,)) for c in ew], axis=1),
        )
        out = interval_matvec(np.moveaxis(J_lo, -1, 0), np.moveaxis(J_hi, -1, 0), vec)
        return [_iv(out.lo[:, i], out.hi[:, i]) for i in range(n)]

    def zero_interval(self, *args):
        """d F(0, 0, rho) / d rho along the reference: F(0, 0, rho(t)) = 0 identically."""
        return [[0.0] * (2 * self.k) for _ in range(self.n)]

    def zero_point(self, *args):
        return [0.0] * self.n

    # -- second-order Taylor models of the remainder --------------------------------------
    def _depends_on_error(self) -> list:
        """Per node: whether it depends on e or w (else on the reference only)."""
        dep = []
        for op in self.ops:
            if op[0] == "input":
                dep.append(op[1] in ("e", "w"))
            elif op[0] in ("const", "rational"):
                dep.append(False)
            elif op[0] == "pow":
                dep.append(dep[op[1]])
            else:
                dep.append(any(dep[a] for a in op[1]))
        return dep

    def _taylor_models(self, e_models, w_models, r_models, shared=None) -> list:
        """Every node as a Taylor model, for inputs given as Taylor models (``e_models``: the
        state error in state coordinates). ``shared(t)``: the model of reference-only node t
        (evaluated once for all steps) instead of evaluating it again."""
        from drake_funnels.funnels.arithmetic import taylor_model as tm
        from drake_funnels.funnels.arithmetic.interval_arithmetic import Interval

        cols = {"e": e_models, "w": w_models, "r": r_models}
        m_q = e_models[0].m_q
        lift = [None] * len(self.ops)
        dep = self.depends_on_error
        for t, op in enumerate(self.ops):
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

    def _taylor_program(self):
        """The Taylor models of :meth:`remainder_model` as a ``funnels.taylor_kernel``
        program (cached for the current ``P``): the error-dependent nodes (the operations of
        :meth:`_taylor_models`: an n-ary addition or product as a chain, reference-only
        factors first; integer powers as products, as ``tm_power``), then the outputs'
        differences from their values at zero error in tape coordinates, ``P (F(z, rho) -
        F(0, rho))`` (``linear_combination``'s operations). Returns a dict: ``program`` (K, 6),
        ``constants`` (the SCALE factors), ``rows`` (store rows: node t in row t, then the
        rest), ``e_rows``/``w_rows`` (the inputs' rows), ``zero_rows`` (the outputs at zero
        error, loaded with the reference-only nodes), ``y_rows`` (the result, n rows)."""
        key = self.P.tobytes()
        cached = getattr(self, "_program", None)
        if cached is not None and cached["key"] == key:
            return cached
        from drake_funnels.funnels.arithmetic import taylor_kernel as tk

        dep = self.depends_on_error
        program, constants = [], []
        rows = len(self.ops)

        def new_row():
            nonlocal rows
            rows += 1
            return rows - 1

        def chain(opcode, t, args):
            acc = args[0]
            for j, a in enumerate(args[1:]):
                dst = t if j == len(args) - 2 else new_row()
                program.append((opcode, dst, acc, a, 0, 1))
                acc = dst

        def scale(a, factor):
            dst = new_row()
            program.append((tk.SCALE, dst, a, -1, len(constants), 1))
            constants.append(float(factor))
            return dst

        e_rows, w_rows = np.zeros(self.n, dtype=np.int64), np.zeros(self.d, dtype=np.int64)
        for t, op in enumerate(self.ops):
            kind = op[0]
            if kind == "input" and op[1] in ("e", "w"):
                (e_rows if op[1] == "e" else w_rows)[op[2]] = t
            if not dep[t] or kind == "input":
                continue
            if kind in ("add", "mul"):
                args = sorted(op[1], key=lambda a: dep[a])  # stable, as _taylor_models' sort
                chain(tk.ADD if kind == "add" else tk.MUL, t, args)
            elif kind == "pow" and op[3] == 1 and op[2] >= 2:
                chain(tk.MUL, t, [op[1]] * op[2])
            elif kind == "pow":
                program.append((tk.POW, t, op[1], -1, op[2], op[3]))
            elif kind in ("sin", "cos"):
                program.append((tk.SIN if kind == "sin" else tk.COS, t, op[1][0], -1, 0, 1))
            else:
                raise NotImplementedError(f"{kind} of the error state in the Taylor models")
        zero_rows = np.array([new_row() for _ in self.outputs], dtype=np.int64)
        diff = []
        for o, z in zip(self.outputs, zero_rows, strict=True):
            dst = new_row()
            program.append((tk.ADD, dst, o, scale(z, -1.0), 0, 1))
            diff.append(dst)
        y_rows = []
        for P_row in self.P:
            acc = None
            for coefficient, a in zip(P_row, diff, strict=True):
                if coefficient == 0.0:
                    continue
                term = scale(a, coefficient)
                if acc is None:
                    acc = term
                else:
                    dst = new_row()
                    program.append((tk.ADD, dst, acc, term, 0, 1))
                    acc = dst
            y_rows.append(acc)
        self._program = {
            "key": key,
            "program": np.array(program, dtype=np.int64).reshape(-1, 6),
            "constants": np.array(constants),
            "rows": rows,
            "e_rows": e_rows,
            "w_rows": w_rows,
            "zero_rows": zero_rows,
            "y_rows": np.array(y_rows, dtype=np.int64),
        }
        return self._program

    def _shared_loader(self, nodes, num_steps: int, m: int, m_q: int, timed: bool):
        """``load(store, i)``: writes step i's Taylor models of the reference-only nodes the
        program reads, and of the outputs at zero error (from ``nodes``, every node's model
        over all steps at zero error), into ``store``; ``load.store`` is a ``ModelStore`` for
        the program."""
        from drake_funnels.funnels.arithmetic import taylor_kernel as tk

        compiled = self._taylor_program()
        dep = self.depends_on_error
        read = set()
        for t, op in enumerate(self.ops):
            if dep[t] and op[0] in ("add", "mul", "sin", "cos", "atan2"):
                read.update(a for a in op[1] if not dep[a])
        sources = sorted(read) + list(self.outputs)
        rows = np.array(sorted(read) + list(compiled["zero_rows"]), dtype=np.int64)
        scalars = np.zeros((num_steps, len(rows), tk.NUM_COLUMNS))
        linear = np.zeros((num_steps, len(rows), m))
        for j, t in enumerate(sources):
            u = nodes[t]
            if u.xi or u.Q is not None or u.T is not None:
                raise ValueError(f"node {t} at zero error has error terms")
            scalars[:, j, tk.C] = u.c
            scalars[:, j, tk.LO], scalars[:, j, tk.HI] = u.lo, u.hi
            if u.S is not None:
                scalars[:, j, tk.S] = u.S
            if u.l is not None:
                linear[:, j, :] = np.broadcast_to(u.l, (m, num_steps)).T

        def load(store, i: int) -> None:
            store.scalars[rows] = scalars[i]
            store.l[rows] = linear[i]
            store.restat(rows)

        load.store = tk.ModelStore(compiled["rows"], m, m_q, timed)
        return load

    def _compiled_remainder_bound(self, store, load_step, M, y_mid, y_rad, e_err, linear):
        """:meth:`remainder_model`'s bound for one step with the compiled program: the inputs
        ``e = M (y_mid + y_rad xi) + [-e_err, e_err]``, ``w_j = y_mid + y_rad xi`` written
        into ``store`` (``load_step`` loads the rest), the program run, then ``linear`` (the
        linearisation's terms and their rounding, see ``bound_over_box``) subtracted from the
        outputs, which are bounded."""
        from drake_funnels.funnels.arithmetic import taylor_kernel as tk
        from drake_funnels.funnels.arithmetic import taylor_model as tm

        n, d = self.n, self.d
        p = n + d
        compiled = self._taylor_program()
        load_step(store)
        eps = np.finfo(float).eps
        e_rows, w_rows, y_rows = compiled["e_rows"], compiled["w_rows"], compiled["y_rows"]
        s = store.scalars
        store.l[e_rows] = 0.0
        store.l[e_rows, :n] = M * y_rad[None, :n]
        s[e_rows] = 0.0
        s[e_rows, tk.C] = M @ y_mid[:n]
        err = e_err + (n + 2) * eps * (np.abs(M) @ (np.abs(y_mid[:n]) + y_rad[:n]))
        err = tm._up(err)
        s[e_rows, tk.LO], s[e_rows, tk.HI] = -err, err
        store.l[w_rows] = 0.0
        store.l[w_rows, n + np.arange(d)] = y_rad[n:]
        s[w_rows] = 0.0
        s[w_rows, tk.C] = y_mid[n:]
        s[e_rows, tk.XI] = s[w_rows, tk.XI] = 1.0
        store.restat(np.concatenate([e_rows, w_rows]))
        store.run(compiled["program"], compiled["constants"])
        # Subtract (AB + tau AB_time) z = L y + tau L_t y, z = Tf y, y = y_mid + y_rad xi.
        L, lin_c, lin_err, L_t, lin_t = linear
        l = store.l[y_rows]
        err = lin_err + tm._up(
            4 * eps * (np.abs(L) @ y_rad + np.abs(lin_c) + np.abs(l[:, :p]).sum(axis=1))
        )
        l[:, :p] -= L * y_rad[None, :]
        if store.timed:
            T = store.T[y_rows]
            old_t = np.abs(l[:, p]) + np.abs(T).sum(axis=1)
            l[:, p] -= lin_t
            store.T[y_rows] = T - L_t * y_rad[None, :]
            err = tm._up(err + 4 * eps * (np.abs(L_t) @ y_rad + np.abs(lin_t) + old_t))
        store.l[y_rows] = l
        s[y_rows, tk.C] -= lin_c
        s[y_rows, tk.LO] -= err
        s[y_rows, tk.HI] += err
        store.restat(y_rows)
        return store.bounds(y_rows)

    def remainder_model(self, R, reference_in_time=None):
        """``rem(i, shape, AB, AB_time=None)``: an enclosure of the linearisation remainder
        ``F(z, rho) - AB z`` over step i's error set, for every reference ``rho`` in the
        step's enclosure ``R[i]`` ((num_steps, k) Interval), by second-order Taylor models in
        the set's shape coordinates (``shape`` from ``funnels.interval._shape_coordinates``;
        ``AB``: (n, n + d), tape coordinates). Uses ``F(z, rho) = f(x_nom(r) + e, w, r) -
        f(x_nom(r), 0, r)`` (``F(0, rho(t)) = 0`` along the reference), with ``rho`` as shared
        linear variables so that the reference's variation over the step cancels.

        With ``reference_in_time = (c, a, b)`` ((num_steps, k) arrays: over step i the
        reference is ``r(t) in c + a tau + [-b, b]``, ``tau`` in [-1, 1] the normalised time
        over the step) the reference is a model in ``tau``, products of the error with ``tau``
        are kept, and ``rem`` encloses ``F(z, rho(t)) - (AB + tau AB_time) z`` over the step
        (``AB_time``: (n, n + d), the linearisation's first-order change over half a step;
        ``funnels.interval``'s time-varying linearisation)."""
        from drake_funnels.funnels.arithmetic import taylor_model as tm
        from drake_funnels.funnels.arithmetic.interval_arithmetic import Interval

        n, d, k = self.n, self.d, self.k
        p = n + d
        m_q = p
        num_steps = R.lo.shape[0]
        timed = reference_in_time is not None
        m = p + k + int(timed)

        def reference_models(lo, hi):
            c = 0.5 * (lo + hi)
            rad = tm._up(np.maximum(hi - c, c - lo))
            models = []
            for j in range(k):
                l = np.zeros((m, c.shape[0]))
                l[p + j] = rad[:, j]
                zero = np.zeros(c.shape[0])
                models.append(tm.TaylorModel(c[:, j].copy(), l, None, zero, zero, m_q, False))
            return models

        def reference_models_in_time(c, a, b):
            models = []
            for j in range(k):
                l = np.zeros((m, c.shape[0]))
                l[p] = a[:, j]  # tau
                l[p + 1 + j] = b[:, j]  # the rest of the step's variation, one variable each
                zero = np.zeros(c.shape[0])
                models.append(
                    tm.TaylorModel(c[:, j].copy(), l, None, zero, zero, m_q, False, tau=True)
                )
            return models

        zero = np.zeros(num_steps)
        zero_model = tm.TaylorModel(zero, None, None, zero, zero, m_q, False, tau=timed)
        references = (
            reference_models_in_time(*reference_in_time) if timed else reference_models(R.lo, R.hi)
        )
        nodes = self._taylor_models([zero_model] * n, [zero_model] * d, references)

        def step_model(model, i):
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

        eps = np.finfo(float).eps
        load = None
        if self.compiled_remainder:
            load = self._shared_loader(nodes, num_steps, m, m_q, timed)

        def remainder(i: int, shape, AB: np.ndarray, AB_time: np.ndarray | None = None):
            if (AB_time is not None) != timed:
                raise ValueError("AB_time goes with a remainder model made with reference_in_time")
            Tf, yz, delta, _ = shape
            lo, hi = bound_over_box(
                Tf,
                yz.lo,
                yz.hi,
                delta,
                AB,
                AB_time,
                lambda t: step_model(nodes[t], i),
                None if load is None else lambda store: load(store, i),
            )
            return Interval(lo, hi)

        def remainder_steps(steps, Tf, y_lo, y_hi, delta, AB, AB_time=None):
            """``remainder`` for several steps at once (vectorised over them, one shape
            matrix ``Tf``): ``y_lo, y_hi, delta`` (len(steps), n + d) the boxes and residual
            bounds of their sets in ``Tf``'s coordinates, ``AB``/``AB_time`` (len(steps), n,
            n + d). Returns an Interval (len(steps), n)."""
            if (AB_time is not None) != timed:
                raise ValueError("AB_time goes with a remainder model made with reference_in_time")
            steps = np.asarray(steps)
            lo, hi = bound_over_box(
                Tf,
                y_lo.T,
                y_hi.T,
                delta.T,
                np.moveaxis(AB, 0, -1),
                None if AB_time is None else np.moveaxis(AB_time, 0, -1),
                lambda t: step_model(nodes[t], steps),
            )
            return Interval(lo.T, hi.T)

        def bound_over_box(Tf, yz_lo, yz_hi, delta, AB, AB_time, shared, load_step=None):
            """The enclosure over ``{Tf y + delta}``, y in [yz_lo, yz_hi]: arrays (p,) for one
            step (scalar models) or (p, L) for L steps, ``AB`` (n, p) or (n, p, L). With
            ``load_step`` (one step: loads the reference-only nodes into a ``ModelStore``) the
            error-dependent nodes run as a compiled program (:meth:`_compiled_remainder_bound`)."""
            K = yz_lo.shape[1:]

            def col(v):  # a vector against arrays whose last axis is the steps'
                return v.reshape(v.shape + (1,) * len(K))

            # products with the steps' axis last (one step: the plain products, to the bit)
            if K:

                def mat_vec(A, v):  # (n, p, L) (p, L) -> (n, L)
                    return np.einsum("np...,p...->n...", A, v)

                def mat_mat(A, B):  # (n, p, L) (p, q) -> (n, q, L)
                    return np.einsum("np...,pq->nq...", A, B)

                def dot(a, b):  # (p, L) (p, L) -> (L,)
                    return (a * b).sum(axis=0)

            else:

                def mat_vec(A, v):
                    return A @ v

                def mat_mat(A, B):
                    return A @ B

                def dot(a, b):
                    return a @ b

            # The set lies in {Tf y + delta}; absorb delta into the box of y rigorously.
            X_T, dT = tm.inverse_enclosure(Tf)
            spill = tm._up((np.abs(X_T) + dT) @ delta)
            y_lo, y_hi = yz_lo - spill, yz_hi + spill
            y_mid = 0.5 * (y_lo + y_hi)
            y_rad = tm._up(np.maximum(y_hi - y_mid, y_mid - y_lo))
            # State error e = X q (X: the float inverse of P, |P^-1 - X| <= Q_delta),
            # q = T y: e = M y with M = X T (errors into the remainder).
            T = Tf[:n, :n]
            M = self.X @ T
            q_mag = np.abs(T) @ (np.abs(y_mid[:n]) + y_rad[:n])
            e_err = tm._up(
                self.Q_delta * q_mag.sum(axis=0)
                + (n + 2) * eps * (np.abs(self.X) @ q_mag + np.abs(M) @ np.abs(y_mid[:n]))
            )
            # Subtract (AB + tau AB_time) z = L y + tau L_t y, z = Tf y, y = y_mid + y_rad xi.
            L = mat_mat(AB, Tf)
            lin_c = mat_vec(L, y_mid)
            y_mag = np.abs(Tf) @ (np.abs(y_mid) + y_rad)
            lin_err = tm._up((p + 2) * eps * mat_vec(np.abs(AB), y_mag))
            L_t = lin_t = None
            if timed:
                L_t = mat_mat(AB_time, Tf)
                lin_t = mat_vec(L_t, y_mid)
                lin_err = tm._up(lin_err + (p + 2) * eps * mat_vec(np.abs(AB_time), y_mag))
            if load_step is not None:
                return self._compiled_remainder_bound(
                    load.store, load_step, M, y_mid, y_rad, e_err, (L, lin_c, lin_err, L_t, lin_t)
                )
            # Scalar models for one step (``TaylorModel`` without the K axis).
            e_models, w_models = [], []
            for a in range(n):
                l = np.zeros((m, *K))
                l[:n] = col(M[a]) * y_rad[:n]
                c = M[a] @ y_mid[:n]
                err = e_err[a] + (n + 2) * eps * (np.abs(M[a]) @ (np.abs(y_mid[:n]) + y_rad[:n]))
                err = tm._up(err)
                e_models.append(tm.TaylorModel(c, l, None, -err, err, m_q, True, tau=timed))
            for j in range(d):
                l = np.zeros((m, *K))
                l[n + j] = y_rad[n + j]
                zero = np.zeros(K)[()]
                w_models.append(
                    tm.TaylorModel(y_mid[n + j], l, None, zero, zero, m_q, True, tau=timed)
                )
            # the reference enters only through reference-only nodes, all shared
            lift = self._taylor_models(e_models, w_models, None, shared=shared)
            at_z = [lift[o] for o in self.outputs]
            diff = [a + shared(o).scale(-1.0) for a, o in zip(at_z, self.outputs, strict=True)]
            rows = tm.linear_combination(self.P, diff, m_q)  # tape coordinates y' = P e'
            lo, hi = np.empty((n, *K)), np.empty((n, *K))
            for a, row in enumerate(rows):
                l = np.zeros((m, *K)) if row.l is None else row.l.copy()
                # rounding of the products and of the differences (relative to both terms)
                err = lin_err[a] + tm._up(
                    4 * eps * (dot(np.abs(L[a]), y_rad) + abs(lin_c[a]) + np.abs(l[:p]).sum(axis=0))
                )
                l[:p] -= L[a] * y_rad
                T_row = row.T
                if timed:
                    old_t = abs(l[p]) + (0.0 if T_row is None else np.abs(T_row).sum(axis=0))
                    l[p] -= lin_t[a]
                    T_row = -L_t[a] * y_rad if T_row is None else T_row - L_t[a] * y_rad
                    err = tm._up(
                        err + 4 * eps * (dot(np.abs(L_t[a]), y_rad) + abs(lin_t[a]) + old_t)
                    )
                out = tm.TaylorModel(
                    row.c - lin_c[a],
                    l,
                    row.Q,
                    row.lo - err,
                    row.hi + err,
                    m_q,
                    True,
                    T_row,
                    timed,
                    row.S,
                ).bound()
                lo[a], hi[a] = out.lo, out.hi
            return lo, hi

        remainder.steps = remainder_steps
        return remainder

    def error_dynamics(self):
        from drake_funnels.funnels.interval import ErrorDynamics

        def jac_ew0_interval(*args):
            return self.jac_ew_interval(*args, second=False)

        return ErrorDynamics(
            n=self.n,
            d=self.d,
            k=self.k,
            jac_ew_interval=self.jac_ew_interval,
            jac_ew_point=self.jac_ew_point,
            f0_point=self.zero_point,
            jac_rho0_interval=self.zero_interval,
            nominal_interval=self.nominal_interval,
            f_natural_interval=self.f_natural_interval,
            hessian_interval=self.hessian_interval,
            jacobian_hessian_bounds=self.jacobian_hessian_bounds,
            jac_ew0_interval=jac_ew0_interval,
            guards=[],
            remainder_model=self.remainder_model if self.taylor_remainder else None,
            remainder_in_time=self.taylor_remainder,
        )
