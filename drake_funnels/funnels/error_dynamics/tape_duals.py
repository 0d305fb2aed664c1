"""The interval tape's duals: every node's value, gradient and Hessian over boxes.

:func:`evaluate_nodes` runs the tape's program (``tape_graph``) on :class:`~dual.Dual`
numbers in numpy, one node at a time, optionally tightening each node by its mean-value form
about ``e = w = 0`` (``dual.tighten``). :func:`dual_program` lists the error-dependent nodes as
a ``funnels/arithmetic/dual_kernel.py`` program, which :func:`compiled_duals` runs for the
outputs' gradients and Hessians over a tube (the same arithmetic, only the gradient and
Hessian entries that are not identically zero computed). :func:`output_derivatives` picks one
of the two; ``tests/test_taylor_model.py`` checks that they agree.

Each function takes the tape (an ``IntervalTape``) as its first argument and reads its public
attributes (``ops``, ``outputs``, ``depends_on_error``, ``n``, ``d``, ``Q``, ``to_e``).
"""

from __future__ import annotations

import numpy as np

from drake_funnels.funnels.arithmetic import dual_kernel as dk
from drake_funnels.funnels.arithmetic.interval_arithmetic import (
    Interval,
    iatan2,
    unchecked_interval,
)
from drake_funnels.funnels.error_dynamics.dual import (
    Dual,
    add_opt,
    dual_mul,
    dual_power,
    dual_sin_cos,
    fadd,
    tighten,
    triangle,
)


# -- the numpy evaluation --------------------------------------------------------------------
def evaluate_nodes(
    tape, e_cols, w_cols, r_cols, second: bool, centre=None, reference_only: bool = False
) -> list:
    """Every node's dual for e (tape coordinates y), w, r given as lists of Intervals or
    numbers, each scalar or of shape (K,); with ``second``, Hessians too. With ``centre``
    (every node's dual at e = w = 0 from a first pass), each node is tightened by its
    mean-value form (``dual.tighten``). With ``reference_only``, only the nodes that do not
    depend on e or w are evaluated (None for the others)."""
    y_cols = [Interval.lift(c) for c in e_cols]
    e_cols = tape.to_e(y_cols)
    cols = {"e": e_cols, "w": w_cols, "r": r_cols}
    sizes = [np.size(Interval.lift(c).lo) for c in (*e_cols, *w_cols, *r_cols)]
    K = max(sizes)
    Z = None
    if centre is not None:  # the box of (y, w), (p, K)
        zs = [*y_cols, *[Interval.lift(c) for c in w_cols]]
        Z = unchecked_interval(
            np.stack([np.broadcast_to(z.lo, (K,)) for z in zs]),
            np.stack([np.broadcast_to(z.hi, (K,)) for z in zs]),
        )
    lift = [None] * len(tape.ops)
    for t, op in enumerate(tape.ops):
        if reference_only and tape.depends_on_error[t]:
            continue
        if op[0] == "input":
            lift[t] = _input_dual(tape, op, cols, K)
            continue
        lift[t] = _node_dual(op, lift, K, second)
        if Z is not None:
            tighten(lift[t], centre[t], Z, second)
    return lift


def _input_dual(tape, op, cols: dict, K: int) -> Dual:
    """An input's dual: its value over K boxes and its gradient in (y, w) (``d e_i / d y``:
    row i of the enclosure Q of ``P^-1``; ``d w_j / d w``: the unit vector)."""
    n, p = tape.n, tape.n + tape.d
    col = Interval.lift(cols[op[1]][op[2]])
    v = unchecked_interval(np.broadcast_to(col.lo, (K,)), np.broadcast_to(col.hi, (K,)))
    g = None
    if op[1] == "w":
        seed = np.zeros((p, K))
        seed[n + op[2]] = 1.0
        g = unchecked_interval(seed, seed)
    elif op[1] == "e":  # d e_i / d y = row i of P^-1
        seed_lo, seed_hi = np.zeros((p, K)), np.zeros((p, K))
        seed_lo[:n] = tape.Q.lo[op[2]][:, None]
        seed_hi[:n] = tape.Q.hi[op[2]][:, None]
        g = unchecked_interval(seed_lo, seed_hi)
    return Dual(v, g, None)


def _node_dual(op, lift: list, K: int, second: bool) -> Dual:
    """The dual of a non-input operation from its arguments' duals in ``lift``."""
    kind = op[0]
    if kind == "const":
        return Dual(unchecked_interval(np.full(K, op[1])))
    if kind == "rational":
        return Dual(Interval(np.full(K, float(op[1]))) / float(op[2]))
    if kind == "add":
        args = [lift[a] for a in op[1]]
        v = args[0].v
        g, H = args[0].g, args[0].H
        for a in args[1:]:
            v = fadd(v, a.v)
            g = add_opt(g, a.g)
            H = add_opt(H, a.H) if second else None
        return Dual(v, g, H)
    if kind == "mul":
        args = [lift[a] for a in op[1]]
        out = args[0]
        for a in args[1:]:
            out = dual_mul(out, a, second)
        return out
    if kind == "pow":
        return dual_power(lift[op[1]], op[2], op[3], second)
    if kind in ("sin", "cos"):
        return dual_sin_cos(lift[op[1][0]], kind, second)
    if kind == "atan2":
        y, x = (lift[a] for a in op[1])
        if y.g is not None or x.g is not None:
            raise NotImplementedError("atan2 of the state in the closed loop")
        return Dual(iatan2(y.v, x.v))
    raise NotImplementedError(f"{kind} in the tape")


def numpy_duals(duals: list, p: int, second: bool):
    """The output duals' gradients and Hessian triangles as stacked arrays (zero where a
    dual has none): ``g_lo, g_hi`` (n, p, K) and, with ``second``, ``(h_lo, h_hi)``
    (n, p (p + 1) / 2, K) (else None)."""
    K = duals[0].v.lo.shape[0]
    zero_g, zero_H = np.zeros((p, K)), np.zeros((p * (p + 1) // 2, K))
    g_lo = np.stack([zero_g if u.g is None else u.g.lo for u in duals])
    g_hi = np.stack([zero_g if u.g is None else u.g.hi for u in duals])
    if not second:
        return g_lo, g_hi, None
    h_lo = np.stack([zero_H if u.H is None else u.H.lo for u in duals])
    h_hi = np.stack([zero_H if u.H is None else u.H.hi for u in duals])
    return g_lo, g_hi, (h_lo, h_hi)


# -- the compiled program ----------------------------------------------------------------------
class _DualProgramBuilder:
    """Rows of a ``dual_kernel`` program and, per slot, the gradient entries and Hessian
    triangle entries that are not identically zero (its structural pattern)."""

    def __init__(self, num_nodes: int, p: int):
        self.full = triangle(p)[2]
        self.g_sets: list = [set() for _ in range(num_nodes)]
        self.h_sets: list = [set() for _ in range(num_nodes)]
        self.rows: list = []

    def pairs(self, a: set, b: set) -> set:
        return {int(self.full[i, j]) for i in a for j in b}

    def new_slot(self) -> int:
        self.g_sets.append(set())
        self.h_sets.append(set())
        return len(self.g_sets) - 1

    def emit(self, code, dst, a, b=0, num=0, den=0, c=-1) -> None:
        g_sets, h_sets = self.g_sets, self.h_sets
        if code == dk.COPY:
            g, h = g_sets[a], h_sets[a]
        elif code == dk.ADD:
            g, h = g_sets[a] | g_sets[b], h_sets[a] | h_sets[b]
        elif code == dk.MUL:
            g = g_sets[a] | g_sets[b]
            h = h_sets[a] | h_sets[b] | self.pairs(g_sets[a], g_sets[b])
        else:  # unary
            g, h = g_sets[a], h_sets[a] | self.pairs(g_sets[a], g_sets[a])
        g_sets[dst], h_sets[dst] = g, h
        self.rows.append((code, dst, a, b, num, den, c))

    def emit_input(self, t: int, op, n: int) -> None:
        self.g_sets[t] = set(range(n)) if op[1] == "e" else {n + op[2]}
        self.rows.append((dk.INPUT_E if op[1] == "e" else dk.INPUT_W, t, op[2], 0, 0, 0, -1))

    def emit_node(self, t: int, op, c: int) -> None:
        """The rows of error-dependent operation t, tightened with index c (n-ary additions
        and products as chains in the tape's order, the chain's intermediate results in new
        slots)."""
        kind = op[0]
        if kind in ("add", "mul"):
            code = dk.ADD if kind == "add" else dk.MUL
            args = op[1]
            if len(args) == 1:
                self.emit(dk.COPY, t, args[0], c=c)
            acc = args[0]
            for i, b in enumerate(args[1:]):
                last = i == len(args) - 2
                dst = t if last else self.new_slot()
                self.emit(code, dst, acc, b, c=c if last else -1)
                acc = dst
        elif kind == "pow":
            num, den = op[2], op[3]
            if num == den:
                self.emit(dk.COPY, t, op[1], c=c)
            else:
                self.emit(dk.POW, t, op[1], 0, num, den, c=c)
        elif kind in ("sin", "cos"):
            self.emit(dk.SIN if kind == "sin" else dk.COS, t, op[1][0], c=c)
        else:
            raise NotImplementedError(f"{kind} of the state in the closed loop")


def _csr(sets: list):
    """``(ptr, idx)``: the sorted entries of each set, concatenated, and where each starts."""
    ptr = np.cumsum([0] + [len(x) for x in sets]).astype(np.int64)
    idx = np.array([j for x in sets for j in sorted(x)], dtype=np.int64)
    return ptr, idx


def dual_program(tape) -> dict:
    """The error-dependent nodes of :func:`evaluate_nodes` as a ``dual_kernel`` program (one
    slot per node, then the chains' intermediate results). Returns a dict: ``program``,
    ``has_g``, ``has_H`` (per slot), ``g_pattern``, ``h_pattern`` (per slot, the entries not
    identically zero, compressed), ``reference`` (the reference-only nodes' slots),
    ``outputs``, ``num_tightened``."""
    dep = tape.depends_on_error
    n, p = tape.n, tape.n + tape.d
    builder = _DualProgramBuilder(len(tape.ops), p)
    tightened = 0
    for t, op in enumerate(tape.ops):
        if not dep[t]:
            continue
        if op[0] == "input":
            builder.emit_input(t, op, n)
            continue
        builder.emit_node(t, op, tightened)
        tightened += 1
    return {
        "program": np.array(builder.rows, dtype=np.int64).reshape(-1, 7),
        "has_g": np.array([bool(x) for x in builder.g_sets], dtype=np.bool_),
        "has_H": np.array([bool(x) for x in builder.h_sets], dtype=np.bool_),
        "g_pattern": _csr(builder.g_sets),
        "h_pattern": _csr(builder.h_sets),
        "reference": np.array([t for t in range(len(tape.ops)) if not dep[t]], np.int64),
        "outputs": np.array(tape.outputs, dtype=np.int64),
        "num_tightened": tightened,
    }


def _rows(intervals: list, K: int):
    """(len, K) contiguous arrays of the Intervals' lower and upper ends."""
    if not intervals:
        return np.zeros((0, K)), np.zeros((0, K))
    lo = np.stack([np.broadcast_to(c.lo, (K,)) for c in intervals])
    hi = np.stack([np.broadcast_to(c.hi, (K,)) for c in intervals])
    return np.ascontiguousarray(lo), np.ascontiguousarray(hi)


_NONE2, _NONE3 = np.zeros((1, 1)), np.zeros((1, 1, 1))  # arrays a pass does not use


class _CompiledPass:
    """``dual_kernel.run_duals`` of a program over K steps, with the reference-only slots'
    values ``reference`` ((lo, hi), each (len(prog["reference"]), K)) and the enclosure Q of
    ``P^-1``."""

    def __init__(self, prog: dict, reference, Q, p: int, K: int):
        self.prog, self.reference, self.Q, self.p, self.K = prog, reference, Q, p, K
        I, J, full = triangle(p)
        self.tri_I, self.tri_J = I.astype(np.int64), J.astype(np.int64)
        self.full = full.astype(np.int64)

    def __call__(self, E, W, second, tighten=False, Z=None, cv=None, cg=None, store=False):
        """``(og, oh, sv, sg)``: the outputs' gradients and Hessian triangles (None without
        ``second``) and, with ``store``, the tightened rows' values and gradients. E, W, Z
        (the box of (y, w), with ``tighten``), cv, cg (the stored values and gradients about
        which to tighten): (lo, hi) pairs."""
        prog, p, K = self.prog, self.p, self.K
        outputs, C = prog["outputs"], prog["num_tightened"]
        Z = (_NONE2, _NONE2) if Z is None else Z
        cv = (_NONE2, _NONE2) if cv is None else cv
        cg = (_NONE3, _NONE3) if cg is None else cg
        og = np.empty((len(outputs), p, K)), np.empty((len(outputs), p, K))
        tri = (len(outputs), len(self.tri_I), K)
        oh = (np.empty(tri), np.empty(tri)) if second else (_NONE3, _NONE3)
        sv = (np.empty((C, K)), np.empty((C, K))) if store else (_NONE2, _NONE2)
        sg = (np.empty((C, p, K)), np.empty((C, p, K))) if store else (_NONE3, _NONE3)
        dk.run_duals(
            prog["program"], prog["has_g"], prog["has_H"], *prog["g_pattern"],
            *prog["h_pattern"], prog["reference"],
            *self.reference, *E, *W, self.Q.lo, self.Q.hi, self.tri_I, self.tri_J, self.full,
            second, tighten, *Z, *cv, *cg, store, *sv, *sg,
            outputs, *og, *oh,
        )  # fmt: skip
        return og, (oh if second else None), sv, sg


def compiled_duals(tape, e_cols, w_cols, r_cols, second: bool, centre: bool):
    """The outputs' gradients (n, p, K) and Hessian triangles (n, p (p + 1) / 2, K; None
    without ``second``) as :func:`evaluate_nodes` computes them (with ``centre``: each node
    tightened by its mean-value form about e = w = 0), run by ``dual_kernel``."""
    prog = tape.dual_program
    n, d = tape.n, tape.d
    y_cols = [Interval.lift(c) for c in e_cols]
    w_cols = [Interval.lift(c) for c in w_cols]
    reference = evaluate_nodes(tape, y_cols, w_cols, r_cols, False, reference_only=True)
    sizes = [np.size(Interval.lift(c).lo) for c in (*y_cols, *w_cols, *r_cols)]
    K = max(sizes)
    ref = _rows([reference[t].v for t in prog["reference"]], K)
    run = _CompiledPass(prog, ref, tape.Q, n + d, K)
    W = _rows(w_cols, K)
    E = _rows(tape.to_e(y_cols), K)
    if centre:
        E0 = _rows(tape.to_e([unchecked_interval(np.zeros(1))] * n), K)
        zero_w = (np.zeros((d, K)), np.zeros((d, K)))
        _, _, sv, sg = run(E0, zero_w, False, store=True)
        Z = _rows([*y_cols, *w_cols], K)
        og, oh, _, _ = run(E, W, second, tighten=True, Z=Z, cv=sv, cg=sg)
    else:
        og, oh, _, _ = run(E, W, second)
    return og, oh


def output_derivatives(tape, e, w, r, second: bool):
    """``((g_lo, g_hi), h_tri)``: the outputs' gradients (n, p, K) in (y, w) and, with
    ``second``, Hessian triangles (``(h_lo, h_hi)``, (n, p (p + 1) / 2, K); else None) over
    the boxes e (tape coordinates), w, r (lists of Intervals or numbers). Where the boxes of e
    and w hold 0 and ``tape.mean_value_nodes``, every node is tightened by its mean-value
    form about e = w = 0; ``tape.compiled_duals`` picks :func:`compiled_duals` or the numpy
    duals. Raises ValueError where the dynamics are undefined over the boxes."""
    try:
        use_centre = tape.mean_value_nodes and all(
            np.all(Interval.lift(a).lo <= 0) and np.all(Interval.lift(a).hi >= 0) for a in (*e, *w)
        )
        if tape.compiled_duals:
            return compiled_duals(tape, e, w, r, second, use_centre)
        centre = None
        if use_centre:
            zero = [unchecked_interval(np.zeros(1))] * len(e)
            centre = evaluate_nodes(tape, zero, [0.0] * len(w), r, second=False)
        lift = evaluate_nodes(tape, e, w, r, second, centre)
        duals = [lift[o] for o in tape.outputs]
        g_lo, g_hi, h_tri = numpy_duals(duals, tape.n + tape.d, second)
        return (g_lo, g_hi), h_tri
    except ValueError as err:
        # sqrt / division over a box reaching zero: the tube blew up. A ValueError, so that
        # funnels.interval falls back from an (unvalidated) prediction pass to growing the
        # tubes step by step, and reports FunnelBlowUpError from the rigorous pass.
        raise ValueError(f"the error dynamics are undefined over a tube: {err}") from err
