"""The interval tape's Taylor models as one compiled program (``arithmetic/taylor_kernel.py``).

:func:`taylor_program` lists the error-dependent nodes' Taylor-model operations (those of
``tape_taylor.taylor_models``) and the outputs' differences from their values at zero error in
tape coordinates as a ``taylor_kernel`` program; :class:`StepLoader` loads one step's
reference-only models into a ``ModelStore``; :func:`compiled_remainder_bound` runs the program
on one step's error set and bounds the remainder (``tape_taylor.RemainderModel``'s bound, the
same arithmetic as its numpy path).

Functions take the tape (an ``IntervalTape``) and read its public attributes (``ops``,
``outputs``, ``depends_on_error``, ``n``, ``d``, ``P``, ``taylor_program``).
"""

from __future__ import annotations

import numpy as np

from drake_funnels.funnels.arithmetic import taylor_kernel as tk
from drake_funnels.funnels.arithmetic.taylor_model import round_up

_EPS = np.finfo(float).eps


class _ProgramBuilder:
    """Rows ``(opcode, destination, a, b, num, den)`` of a ``taylor_kernel`` program, its
    SCALE constants, and the number of store rows used (node t in row t, then the rest)."""

    def __init__(self, num_nodes: int):
        self.program: list = []
        self.constants: list = []
        self.rows = num_nodes

    def new_row(self) -> int:
        self.rows += 1
        return self.rows - 1

    def chain(self, opcode, t: int, args: list) -> None:
        """``args[0] op args[1] op ...`` left to right, the last result in row t."""
        acc = args[0]
        for j, a in enumerate(args[1:]):
            dst = t if j == len(args) - 2 else self.new_row()
            self.program.append((opcode, dst, acc, a, 0, 1))
            acc = dst

    def scale(self, a: int, factor: float) -> int:
        dst = self.new_row()
        self.program.append((tk.SCALE, dst, a, -1, len(self.constants), 1))
        self.constants.append(float(factor))
        return dst

    def add(self, a: int, b: int) -> int:
        dst = self.new_row()
        self.program.append((tk.ADD, dst, a, b, 0, 1))
        return dst

    def difference(self, a: int, b: int) -> int:
        """``a - b`` (as ``a + b.scale(-1)``)."""
        dst = self.new_row()
        self.program.append((tk.ADD, dst, a, self.scale(b, -1.0), 0, 1))
        return dst

    def node(self, t: int, op, dep: list) -> None:
        """The rows of error-dependent operation t: an n-ary addition or product as a chain,
        reference-only factors first; integer powers as products, as ``tm_power``."""
        kind = op[0]
        if kind in ("add", "mul"):
            args = sorted(op[1], key=lambda a: dep[a])  # stable, as taylor_models' sort
            self.chain(tk.ADD if kind == "add" else tk.MUL, t, args)
        elif kind == "pow" and op[3] == 1 and op[2] >= 2:
            self.chain(tk.MUL, t, [op[1]] * op[2])
        elif kind == "pow":
            self.program.append((tk.POW, t, op[1], -1, op[2], op[3]))
        elif kind in ("sin", "cos"):
            self.program.append((tk.SIN if kind == "sin" else tk.COS, t, op[1][0], -1, 0, 1))
        else:
            raise NotImplementedError(f"{kind} of the error state in the Taylor models")

    def linear_combination(self, P: np.ndarray, rows: list) -> list:
        """The rows of ``P @ rows`` (``taylor_model.linear_combination``'s operations)."""
        out = []
        for P_row in P:
            acc = None
            for coefficient, a in zip(P_row, rows, strict=True):
                if coefficient == 0.0:
                    continue
                term = self.scale(a, coefficient)
                acc = term if acc is None else self.add(acc, term)
            out.append(acc)
        return out


def taylor_program(tape) -> dict:
    """The Taylor models of ``RemainderModel`` as a ``taylor_kernel`` program: the
    error-dependent nodes, then the outputs' differences from their values at zero error in
    tape coordinates, ``P (F(z, rho) - F(0, rho))``. Returns a dict: ``key`` (the ``P`` it was
    made for), ``program`` (K, 6), ``constants`` (the SCALE factors), ``rows`` (store rows:
    node t in row t, then the rest), ``e_rows``/``w_rows`` (the inputs' rows), ``zero_rows``
    (the outputs at zero error, loaded with the reference-only nodes), ``y_rows`` (the
    result, n rows)."""
    dep = tape.depends_on_error
    builder = _ProgramBuilder(len(tape.ops))
    e_rows, w_rows = np.zeros(tape.n, dtype=np.int64), np.zeros(tape.d, dtype=np.int64)
    for t, op in enumerate(tape.ops):
        if op[0] == "input" and op[1] in ("e", "w"):
            (e_rows if op[1] == "e" else w_rows)[op[2]] = t
        if dep[t] and op[0] != "input":
            builder.node(t, op, dep)
    zero_rows = np.array([builder.new_row() for _ in tape.outputs], dtype=np.int64)
    diff = [builder.difference(o, z) for o, z in zip(tape.outputs, zero_rows, strict=True)]
    y_rows = builder.linear_combination(tape.P, diff)
    return {
        "key": tape.P.tobytes(),
        "program": np.array(builder.program, dtype=np.int64).reshape(-1, 6),
        "constants": np.array(builder.constants),
        "rows": builder.rows,
        "e_rows": e_rows,
        "w_rows": w_rows,
        "zero_rows": zero_rows,
        "y_rows": np.array(y_rows, dtype=np.int64),
    }


class StepLoader:
    """``loader(store, i)`` writes step i's Taylor models of the reference-only nodes the
    program reads, and of the outputs at zero error (from ``nodes``, every node's model over
    all steps at zero error), into ``store``; ``loader.store`` is a ``ModelStore`` for the
    program."""

    def __init__(self, tape, nodes: list, num_steps: int, m: int, m_q: int, timed: bool):
        compiled = tape.taylor_program()
        dep = tape.depends_on_error
        read = set()
        for t, op in enumerate(tape.ops):
            if dep[t] and op[0] in ("add", "mul", "sin", "cos", "atan2"):
                read.update(a for a in op[1] if not dep[a])
        sources = sorted(read) + list(tape.outputs)
        self.rows = np.array(sorted(read) + list(compiled["zero_rows"]), dtype=np.int64)
        self.scalars = np.zeros((num_steps, len(self.rows), tk.NUM_COLUMNS))
        self.linear = np.zeros((num_steps, len(self.rows), m))
        for j, t in enumerate(sources):
            u = nodes[t]
            if u.xi or u.Q is not None or u.T is not None:
                raise ValueError(f"node {t} at zero error has error terms")
            self.scalars[:, j, tk.C] = u.c
            self.scalars[:, j, tk.LO], self.scalars[:, j, tk.HI] = u.lo, u.hi
            if u.S is not None:
                self.scalars[:, j, tk.S] = u.S
            if u.l is not None:
                self.linear[:, j, :] = np.broadcast_to(u.l, (m, num_steps)).T
        self.store = tk.ModelStore(compiled["rows"], m, m_q, timed)

    def __call__(self, store, i: int) -> None:
        store.scalars[self.rows] = self.scalars[i]
        store.l[self.rows] = self.linear[i]
        store.restat(self.rows)


def _write_inputs(store, compiled: dict, M, y_mid, y_rad, e_err, n: int, d: int) -> None:
    """Writes ``e = M (y_mid + y_rad xi) + [-e_err, e_err]`` and ``w_j = y_mid + y_rad xi``
    into the program's input rows."""
    e_rows, w_rows = compiled["e_rows"], compiled["w_rows"]
    s = store.scalars
    store.l[e_rows] = 0.0
    store.l[e_rows, :n] = M * y_rad[None, :n]
    s[e_rows] = 0.0
    s[e_rows, tk.C] = M @ y_mid[:n]
    err = e_err + (n + 2) * _EPS * (np.abs(M) @ (np.abs(y_mid[:n]) + y_rad[:n]))
    err = round_up(err)
    s[e_rows, tk.LO], s[e_rows, tk.HI] = -err, err
    store.l[w_rows] = 0.0
    store.l[w_rows, n + np.arange(d)] = y_rad[n:]
    s[w_rows] = 0.0
    s[w_rows, tk.C] = y_mid[n:]
    s[e_rows, tk.XI] = s[w_rows, tk.XI] = 1.0
    store.restat(np.concatenate([e_rows, w_rows]))


def _subtract_linearisation(store, y_rows, linear, y_rad, p: int):
    """Subtracts ``(AB + tau AB_time) z = L y + tau L_t y`` (``z = Tf y``, ``y = y_mid + y_rad
    xi``; ``linear``: the terms and their rounding) from the result rows, the rounding of the
    differences into the remainder."""
    L, lin_c, lin_err, L_t, lin_t = linear
    s = store.scalars
    l = store.l[y_rows]
    err = lin_err + round_up(
        4 * _EPS * (np.abs(L) @ y_rad + np.abs(lin_c) + np.abs(l[:, :p]).sum(axis=1))
    )
    l[:, :p] -= L * y_rad[None, :]
    if store.timed:
        T = store.T[y_rows]
        old_t = np.abs(l[:, p]) + np.abs(T).sum(axis=1)
        l[:, p] -= lin_t
        store.T[y_rows] = T - L_t * y_rad[None, :]
        err = round_up(err + 4 * _EPS * (np.abs(L_t) @ y_rad + np.abs(lin_t) + old_t))
    store.l[y_rows] = l
    s[y_rows, tk.C] -= lin_c
    s[y_rows, tk.LO] -= err
    s[y_rows, tk.HI] += err
    store.restat(y_rows)


def compiled_remainder_bound(tape, store, load_step, M, y_mid, y_rad, e_err, linear):
    """``RemainderModel``'s bound ``(lo, hi)`` for one step with the compiled program: the
    inputs ``e = M (y_mid + y_rad xi) + [-e_err, e_err]``, ``w_j = y_mid + y_rad xi`` written
    into ``store`` (``load_step(store)`` loads the rest), the program run, then ``linear``
    (the linearisation's terms and their rounding, ``tape_taylor._linearisation``) subtracted
    from the outputs, which are bounded."""
    n, d = tape.n, tape.d
    compiled = tape.taylor_program()
    load_step(store)
    _write_inputs(store, compiled, M, y_mid, y_rad, e_err, n, d)
    store.run(compiled["program"], compiled["constants"])
    y_rows = compiled["y_rows"]
    _subtract_linearisation(store, y_rows, linear, y_rad, n + d)
    return store.bounds(y_rows)
