"""The interval tape's straight-line program: a closed loop's SymPy DAG in error coordinates.

:func:`error_graph` substitutes ``x = x_nom(r) + e`` into the closed loop's expressions (on the
DAG, so shared subexpressions stay shared) and lists the result's nodes in topological order as
operations (:func:`operation`): ``("input", "e" | "w" | "r", i)``, ``("const", value)``,
``("rational", p, q)``, ``("add", args)``, ``("mul", args)``, ``("pow", base, p, q)`` (exponent
``p / q``, q in (1, 2)), ``("sin", args)``, ``("cos", args)``, ``("atan2", args)``; ``args``
are indices of earlier operations.
"""

from __future__ import annotations

import sympy


def post_order(root, done: dict, children, visit) -> None:
    """Calls ``visit(node)`` on every node under ``root`` not yet in ``done``, children first
    (iteratively: a closed loop's expression graph can be too deep for recursion); ``visit``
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


def operation(node, inputs: dict, index: dict) -> tuple:
    """The operation of one SymPy node (see the module docstring); ``inputs`` maps the input
    symbols to ``(kind, i)``, ``index`` the nodes already listed to their positions."""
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


def substitute_nominal(exprs: list, xs, xnom, es) -> list:
    """``exprs`` with every state ``x_i`` replaced by ``xnom_i + e_i``, on the DAG (memoised,
    so shared nodes stay shared)."""
    memo = {x: xn + e for x, xn, e in zip(xs, xnom, es, strict=True)}

    def build(top):
        memo[top] = top.func(*[memo[a] for a in top.args]) if top.args else top

    for e in exprs:
        post_order(e, memo, lambda top: top.args, build)
    return [memo[e] for e in exprs]


def error_graph(exprs: list, xs, xnom, es, ws, rs) -> tuple[list, list]:
    """``(ops, outputs)``: the operations of ``exprs`` with ``x = xnom + e`` substituted, in
    topological order, and the outputs' indices in ``ops``; ``es``, ``ws``, ``rs`` (the state
    error, disturbance and reference symbols) are the inputs."""
    outputs = substitute_nominal(exprs, xs, xnom, es)
    index: dict = {}
    ops: list = []
    inputs = {s: ("e", i) for i, s in enumerate(es)}
    inputs |= {s: ("w", j) for j, s in enumerate(ws)}
    inputs |= {s: ("r", j) for j, s in enumerate(rs)}

    def children(top):  # a power's exponent is a constant of the op, not a node
        return [top.base] if isinstance(top, sympy.Pow) else top.args

    def emit(top):
        index[top] = len(ops)
        ops.append(operation(top, inputs, index))

    for out in outputs:
        post_order(out, index, children, emit)
    return ops, [index[o] for o in outputs]


def depends_on_error(ops: list) -> list:
    """Per operation: whether it depends on e or w (else on the reference only)."""
    dep = []
    for op in ops:
        if op[0] == "input":
            dep.append(op[1] in ("e", "w"))
        elif op[0] in ("const", "rational"):
            dep.append(False)
        elif op[0] == "pow":
            dep.append(dep[op[1]])
        else:
            dep.append(any(dep[a] for a in op[1]))
    return dep
