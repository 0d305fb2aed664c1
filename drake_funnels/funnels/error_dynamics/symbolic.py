"""The error dynamics of a closed loop from its Diagram's symbolic form: ``F(e, w, rho) =
f(x_nom(r) + e, w, r) - (d x_nom / d r) r'`` built in SymPy, its min/max replaced by their
smooth branches (each recorded as a ``Guard`` to prove over every step), and lambdified for
interval and point evaluation."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import sympy

from drake_funnels.funnels.arithmetic.interval_arithmetic import LAMBDIFY_MODULE
from drake_funnels.funnels.error_dynamics.base import ErrorDynamics, SaturationError
from drake_funnels.funnels.validation import nominal_expressions
from drake_funnels.systems.symbolic_dynamics import ClosedLoopDynamics


@dataclass
class Guard:
    """A smooth branch ``g < limit`` (from a min) or ``g > limit`` (from a max), checked on
    each step with the mean-value form ``g(0) + grad g(0) e + (grad g(T) - grad g(0)) e``, the
    middle term over the zonotope (so correlations between errors are kept)."""

    text: str
    limit: float
    is_upper: bool
    value_interval: Callable  # g over intervals
    grad_interval: Callable  # d g / d(e, w) over intervals
    grad_point: Callable  # d g / d(e, w) at points
    hess_interval: Callable  # d2 g / d(e, w)^2 over intervals


def make_guard(expr, limit, is_upper, sym_args, n_ew: int) -> Guard | None:
    """The guard ``expr < limit`` (``is_upper``) or ``expr > limit`` in the SymPy symbols
    ``sym_args`` (the first ``n_ew`` of them: e and w), or None where it always holds."""
    # Peel monotone outer functions so the mean-value form acts on a milder expression:
    # atan(u) > c  <=>  u > tan(c) (for |c| < pi/2; otherwise the branch always holds).
    while isinstance(expr, sympy.atan):
        if abs(limit) >= 0.5 * np.pi:
            return None
        t = np.tan(limit)
        # round the new limit conservatively (towards the inside of the allowed range)
        slack = 8 * np.spacing(abs(t)) + 1e-300
        limit = t - slack if is_upper else t + slack
        expr = expr.args[0]
    grad = [sympy.diff(expr, a) for a in sym_args[:n_ew]]
    return Guard(
        text=f"{expr} {'<' if is_upper else '>'} {limit}",
        limit=limit,
        is_upper=is_upper,
        value_interval=sympy.lambdify(sym_args, expr, modules=[LAMBDIFY_MODULE], cse=True),
        grad_interval=sympy.lambdify(sym_args, grad, modules=[LAMBDIFY_MODULE], cse=True),
        grad_point=sympy.lambdify(sym_args, grad, modules="numpy", cse=True),
        hess_interval=sympy.lambdify(
            sym_args,
            sympy.hessian(expr, sym_args[:n_ew]).tolist(),
            modules=[LAMBDIFY_MODULE],
            cse=True,
        ),
    )


def choose_branches(expr, guards: list, sym_args, n_ew: int):
    """Replaces Min/Max nodes by their non-constant argument and appends a ``Guard`` for each
    to ``guards`` (see ``make_guard``)."""

    def visit(node):
        if not node.args:
            return node
        args = [visit(a) for a in node.args]
        node = node.func(*args) if args != list(node.args) else node
        if isinstance(node, sympy.Min | sympy.Max):
            numbers = [a for a in node.args if a.is_number]
            others = [a for a in node.args if not a.is_number]
            if len(others) != 1 or len(numbers) < 1:
                raise SaturationError(f"cannot choose a smooth branch of {node}")
            kept = others[0]
            is_min = isinstance(node, sympy.Min)
            limit = float(min(numbers) if is_min else max(numbers))
            guard = make_guard(kept, limit, is_min, sym_args, n_ew)
            if guard is not None:
                guards.append(guard)
            return kept
        return node

    return visit(expr)


def prepare_error_dynamics(
    dynamics: ClosedLoopDynamics, nominal_map: Callable[[list], list]
) -> ErrorDynamics:
    """Builds F(e, w, rho) from the Diagram's symbolic form and lambdifies what the method
    needs. ``nominal_map`` maps a list of SymPy reference symbols to the nominal state."""
    symbols, exprs = dynamics.sympy_form()
    n, d, k = dynamics.num_states, dynamics.num_disturbances, dynamics.num_reference
    if k == 0:
        raise ValueError("the interval method needs the reference as input port 'r'")
    xs, ws, rs = symbols[:n], symbols[n : n + d], symbols[n + d :]
    es = sympy.symbols(f"e0:{n}")
    rdots = sympy.symbols(f"rdot0:{k}")
    xnom = nominal_expressions(nominal_map, rs, n)
    subs = {x: xn + e for x, xn, e in zip(xs, xnom, es, strict=True)}
    guards: list = []
    args = [*es, *ws, *rs, *rdots]
    F, F_natural = [], []
    for i, fi in enumerate(exprs):
        drift = sum(sympy.diff(xnom[i], r) * rd for r, rd in zip(rs, rdots, strict=True))
        Fi = fi.xreplace(subs) - drift
        F_natural.append(Fi)
        F.append(choose_branches(Fi, guards, args, n + d))
    F = sympy.Matrix(F)
    J_ew = F.jacobian([*es, *ws])
    zero = {s: 0 for s in (*es, *ws)}
    F0 = F.xreplace(zero)
    J_rho0 = F0.jacobian([*rs, *rdots])
    ew = [*es, *ws]
    H = [sympy.hessian(F[i], ew).tolist() for i in range(n)]
    J_ew0 = J_ew.xreplace(zero)
    interval = [LAMBDIFY_MODULE]
    return ErrorDynamics(
        n=n,
        d=d,
        k=k,
        jac_ew_interval=sympy.lambdify(args, J_ew.tolist(), modules=interval, cse=True),
        jac_ew_point=sympy.lambdify(args, J_ew.tolist(), modules="numpy", cse=True),
        f0_point=sympy.lambdify(args, list(F0), modules="numpy", cse=True),
        jac_rho0_interval=sympy.lambdify(args, J_rho0.tolist(), modules=interval, cse=True),
        nominal_interval=sympy.lambdify(list(rs), xnom, modules=interval, cse=True),
        f_natural_interval=sympy.lambdify(args, F_natural, modules=interval, cse=True),
        hessian_interval=sympy.lambdify(args, H, modules=interval, cse=True),
        jac_ew0_interval=sympy.lambdify(args, J_ew0.tolist(), modules=interval, cse=True),
        guards=guards,
    )
