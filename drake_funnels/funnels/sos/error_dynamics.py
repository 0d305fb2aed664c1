"""The error dynamics e' = F(e, w, rho) of the SOS method, and their linearisation along a
primitive's reference.

``e = x - x_nom(r)`` [state units], ``w`` the disturbance, ``rho = (r, r')`` the reference
and its rate; ``F`` is built from the closed loop's symbolic form with the smooth branch of
every min/max, in Drake form (for the SDPs) and lambdified numpy and interval forms.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import sympy
from pydrake.symbolic import Expression, Variable, from_sympy, to_sympy

from drake_funnels.funnels.arithmetic.interval_arithmetic import LAMBDIFY_MODULE
from drake_funnels.funnels.error_dynamics.symbolic import choose_branches
from drake_funnels.funnels.validation import nominal_expressions
from drake_funnels.primitives.base import MotionPrimitive
from drake_funnels.systems.symbolic_dynamics import ClosedLoopDynamics


@dataclass
class SosErrorDynamics:
    """e' = F(e, w, rho) in Drake and numpy form, with what the method needs.

    Attributes:
        n, d, k: numbers of states, disturbances and reference entries.
        e, w, r, rdot: Drake variables of F (``F`` is in these).
        F: (n,) Drake ``Expression`` (smooth branch of every min/max).
        constant_input: True when dF/dw depends on neither e nor w (then ``B(rho)``).
        jac_point: (e, w, r, rdot) -> (n, n + d) Jacobian, numpy.
        f_point: (e, w, r, rdot) -> (n,) F, numpy, broadcasting.
        nominal_point, nominal_interval: x_nom(r), numpy and interval.
        remainder_interval: (e, w, r, rdot) intervals -> derivatives of order
            ``taylor_order + 1`` (list per component, one per multi-index).
        multi_indices: those multi-indices (over z = e, or (e, w) if not constant_input).
        guards: min/max branches (``error_dynamics.symbolic.Guard``), proved by
            ``checks.prove_guards``.
    """

    n: int
    d: int
    k: int
    taylor_order: int
    e: np.ndarray
    w: np.ndarray
    r: np.ndarray
    rdot: np.ndarray
    F: np.ndarray
    constant_input: bool
    jac_point: Callable
    f_point: Callable
    nominal_point: Callable
    nominal_interval: Callable
    remainder_interval: Callable
    multi_indices: list
    guards: list = field(default_factory=list)


def prepare_sos_error_dynamics(
    dynamics: ClosedLoopDynamics, nominal_map: Callable[[list], list], taylor_order: int = 3
) -> SosErrorDynamics:
    """Builds F(e, w, rho) from the Diagram's symbolic form (``nominal_map`` maps SymPy
    reference symbols to the nominal state) and lambdifies the pieces the method needs."""
    n, d, k = dynamics.num_states, dynamics.num_disturbances, dynamics.num_reference
    if k == 0:
        raise ValueError("the SOS method needs the reference as input port 'r'")
    memo: dict = {}
    symbols = [to_sympy(v, memo=memo) for v in dynamics.variables()]
    exprs = [to_sympy(e, memo=memo) for e in dynamics.xdot]
    xs, ws, rs = symbols[:n], symbols[n : n + d], symbols[n + d :]
    es = [sympy.Dummy(f"e{i}") for i in range(n)]
    rdots = [sympy.Dummy(f"rdot{i}") for i in range(k)]
    xnom = nominal_expressions(nominal_map, rs, n)
    subs = {x: xn + e for x, xn, e in zip(xs, xnom, es, strict=True)}
    args = [*es, *ws, *rs, *rdots]
    guards: list = []
    F = []
    for i, fi in enumerate(exprs):
        drift = sum(sympy.diff(xnom[i], r) * rd for r, rd in zip(rs, rdots, strict=True))
        F.append(choose_branches(fi.xreplace(subs) - drift, guards, args, n + d))
    Fm = sympy.Matrix(F)
    jac_w = Fm.jacobian(ws)
    constant_input = not (jac_w.free_symbols & set(es + list(ws)))
    zs = list(es) if constant_input else [*es, *ws]
    order = taylor_order + 1
    multi = list(itertools.combinations_with_replacement(range(len(zs)), order))
    remainder = [[sympy.diff(F[i], *[zs[j] for j in a]) for a in multi] for i in range(n)]
    # Drake forms: reverse the to_sympy memo, add variables for e and rdot.
    back = {key: val for key, val in memo.items() if isinstance(key, sympy.Basic)}
    e_vars = np.array([Variable(f"e{i}") for i in range(n)])
    rdot_vars = np.array([Variable(f"rdot{i}") for i in range(k)])
    back |= dict(zip(es, e_vars, strict=True)) | dict(zip(rdots, rdot_vars, strict=True))
    F_drake = np.array([_as_expression(from_sympy(f, memo=back)) for f in F])
    return SosErrorDynamics(
        n=n,
        d=d,
        k=k,
        taylor_order=taylor_order,
        e=e_vars,
        w=np.asarray(dynamics.disturbance),
        r=np.asarray(dynamics.reference),
        rdot=rdot_vars,
        F=F_drake,
        constant_input=constant_input,
        jac_point=sympy.lambdify(args, Fm.jacobian([*es, *ws]).tolist(), "numpy", cse=True),
        f_point=sympy.lambdify(args, F, "numpy", cse=True),
        nominal_point=sympy.lambdify(list(rs), xnom, "numpy", cse=True),
        nominal_interval=sympy.lambdify(list(rs), xnom, modules=[LAMBDIFY_MODULE], cse=True),
        remainder_interval=sympy.lambdify(args, remainder, modules=[LAMBDIFY_MODULE], cse=True),
        multi_indices=multi,
        guards=guards,
    )


def _as_expression(value) -> Expression:
    return value if isinstance(value, Expression) else Expression(value)


def reference_and_rate(primitive: MotionPrimitive, t: np.ndarray) -> tuple:
    """(r (T, k), r' (T, k)) at times t [s]: r' shifts the derivative blocks and adds the
    next."""
    r = primitive.reference(t)
    rows = primitive.reference_trajectory.rows()
    nxt = primitive.reference_trajectory.derivative(primitive.reference_derivative_order + 1)
    top = np.stack([np.asarray(nxt.value(ti)).ravel() for ti in t])
    return r, np.concatenate([r[:, rows:], top], axis=1)


def columns(a: np.ndarray) -> list:
    """The last axis of ``a`` as a list of arrays (the lambdified functions' arguments)."""
    return [a[..., j] for j in range(a.shape[-1])]


def jacobians(ed: SosErrorDynamics, r: np.ndarray, rd: np.ndarray) -> tuple:
    """A (T, n, n), B (T, n, d): the Jacobians of F in e and w at e = w = 0, at the
    references r (T, k) with rates rd (T, k)."""
    num = len(r)
    z = [np.zeros(num)] * (ed.n + ed.d)
    J = ed.jac_point(*z, *columns(r), *columns(rd))
    J = np.stack(
        [np.stack([np.broadcast_to(np.asarray(v, float), (num,)) for v in row], -1) for row in J],
        1,
    )
    return J[:, :, : ed.n], J[:, :, ed.n :]
