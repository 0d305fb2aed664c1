"""The interval-bound funnel method (``method="interval"``, the default).

Given a closed-loop Diagram in reference-as-input form (ports "w", "x", "r"; see
``car.closed_loop(..., reference_as_input=True)``), the primitive's reference trajectory, a map
from reference to nominal state, an inlet box and a disturbance box, this computes boxes that
contain every state the closed loop can reach over each time step.

Method (conservative linearisation, as in CORA / Althoff 2008, with validated steps). In error
coordinates ``e = x - x_nom(r)`` the closed loop reads ``e' = F(e, w, rho)``,
``rho = (r, r')``, with ``F(e, w, rho) = f(x_nom(r) + e, w, r) - (d x_nom / d r) r'``. On each
step ``[t_k, t_k + h]``:

1. ``rho`` is enclosed over the whole step by interval Horner evaluation of the reference
   polynomials (``reference_enclosure``), not sampled.
2. A *tube* box ``T_k`` (containing 0) is guessed; the a-priori enclosure is validated by the
   Picard test ``box(Z_k) + [0, h] F(T_k) subset of T_k`` (then every solution stays in
   ``T_k`` over the step), and tightened to ``P_k = box(Z_k) + [0, h] F(T_k)``.
3. ``F = A e + B w + l`` with ``A, B`` the Jacobians at ``(0, 0, rho(t_k + h/2))`` and the
   Lagrange remainder ``l`` enclosed by the mean-value form
   ``F(0, 0, rho) + (J_{e,w}(hull(T_k, 0), W, R) - [A B]) (P_k x W)``, ``F(0,0,rho)`` itself
   by a mean-value form in ``rho``, intersected with the Lagrange form (interval Hessian,
   quadratic evaluated in the set's shape coordinates) and, where the error dynamics provide
   one (``ErrorDynamics.remainder_model``), with second-order Taylor models in those shape
   coordinates (``funnels/arithmetic/taylor_model.py``: only third-order terms go to intervals). The
   shape coordinates are those of the set over the whole step, a zonotope that keeps the
   step's motion ``e^{A s} e_k`` correlated with ``e_k`` (``_step_set``: the interpolation
   ``(I + e^{A h})/2 + lambda (e^{A h} - I)/2``, its bend bounded analytically, plus ``B w + l``
   as a box); its remainder bound then tightens the set (two passes, Taylor models on the
   last).
4. The error set is a zonotope: the disturbance enters as exact generators
   ``h e^{A h/2} B diag(gamma)`` (or one set per piece of the step,
   ``IntervalFunnelConfig.input_pieces``); the remainder, the variation of ``e^{A s}`` over the
   step (its mean over the step, ``_variation_bound``: half the bound at the step's ends), the
   truncation of the exponential's Taylor series (bounded analytically) and the floating-point
   error of every matrix product (bounded by ``gamma_n |A||x|``) enter as boxes. No generator
   is ever dropped (naive reduction diverges on this system).
5. Time-varying linearisation (``IntervalFunnelConfig.time_varying``; where the remainder
   model supports it, the drone's): the linearisation is ``A + (t - t_mid) A1`` over the step,
   ``A1`` the Jacobian's secant along the reference. Its first-order effect
   ``C = int_0^h e^{A(h-s)} A1 (s - h/2) e^{As} ds`` (Van Loan's block exponential, enclosed)
   acts on the zonotope exactly (``e_{k+1} = (e^{Ah} + C) e_k + ...``); the remainder model
   is made in the step's normalised time ``tau`` (the reference as ``c + a tau + [-b, b]``),
   so that the reference's first-order variation, ``(J(rho(t)) - J(rho_mid)) z``, which the
   frozen linearisation boxes although it integrates to nearly zero over the step, cancels;
   what is left of it, ``int e^{A(h-s)} (s - h/2) A1 (e(s) - e^{As} e_k) ds``, is second order
   in h and bounded as a box. On the drone's sharpest turn this halves the remainder bound.
6. The set over the whole step is ``P_k`` intersected with ``box(Z_{k+1}) - [0, h] F(T_k)``
   and with the box of the step set of 3 (with the last remainder bound): where the vector
   field over the tube is large (a stiff loop's rate rows), ``h F(T_k)`` is wide and the step
   set much tighter. The state box is ``x_nom(R_k) + that``, outward rounded.

Non-smooth pieces (``min``/``max``, e.g. a steering clip) are proved inactive over each tube
by interval arithmetic, and the smooth branch is used; if a branch cannot be decided the
method raises ``SaturationError``.

What is rigorous: every enclosure above, with IEEE-754 outward rounding for ``+ - * /
sqrt``, and libm's transcendental functions assumed accurate to 4 ulps
(``interval_arithmetic.LIBM_ULPS``). The result contains every solution of the closed loop's
ODE (its symbolic form extracted from the Diagram) for every measurable disturbance in the
box and every initial state in the inlet. What is not covered: the model itself (the ODE is the
Diagram's), and the floating-point evaluation of the Diagram by Drake's own integrators.
"""

from __future__ import annotations

import time as _time
from collections.abc import Callable
from dataclasses import dataclass

import numba
import numpy as np
import sympy
from pydrake.systems.framework import Diagram

from drake_funnels.funnels.arithmetic.interval_arithmetic import (
    LAMBDIFY_MODULE,
    Interval,
    check_finite,
    interval_matvec,
)
from drake_funnels.funnels.funnel import Funnel
from drake_funnels.funnels.reference_enclosure import enclose_reference
from drake_funnels.funnels.sets import Box, Parallelotope, Zonotope
from drake_funnels.funnels.validation import (
    check_funnel_problem,
    check_nominal_follows_reference,
    nominal_expressions,
)
from drake_funnels.primitives.base import MotionPrimitive
from drake_funnels.rollouts.disturbances import check_bound
from drake_funnels.systems.symbolic_dynamics import ClosedLoopDynamics

SOUNDNESS = (
    "interval (rigorous): validated conservative linearisation with zonotopes; the reference "
    "is enclosed over each step; Lagrange remainder, exponential truncation and matrix "
    "rounding bounded; IEEE outward rounding for + - * / sqrt and a 4-ulp inflation for libm "
    "transcendental functions; min/max branches proved inactive. Encloses every solution of "
    "the Diagram's symbolic ODE for every disturbance in the box over every whole time step."
)

_U = np.finfo(float).eps / 2  # unit round-off
_SKIP_GUARDS = False  # debugging only
#: Remainder bounds per rigorous step, each over the step set the last one gives (>= 1).
_STEP_SET_PASSES = 2


class SaturationError(RuntimeError):
    """A min/max branch (e.g. a steering clip) could not be proved inactive over a step."""


class FunnelBlowUpError(RuntimeError):
    """The a-priori enclosure could not be validated: the reachable set grows too fast."""


@dataclass(frozen=True)
class IntervalFunnelConfig:
    """Settings of the interval method.

    Attributes:
        step: time step h [s] (dyadic by default, so grid times are exact).
        taylor_order: order of the truncated exponential series (remainder bounded).
        max_passes: tube-refinement passes before giving up.
        tube_margin: relative growth of a tube around the Picard box it must hold.
        prediction_passes: vectorised passes that predict the tubes before the rigorous pass
            (0: grow every tube step by step, slower, same guarantee).
        lookahead: when growing tubes step by step, how many steps' tubes are guessed (the
            last box extrapolated by its last change) and evaluated at once; a step whose
            guess falls short is grown around its Picard box, and the rest of its window by
            the same amounts, all re-evaluated in one call (same guarantee, fewer
            evaluations; the drone's counts: docs/performance.md).
        time_varying: linearise ``A + (t - t_mid) A1`` over each step instead of the frozen
            ``A`` at its midpoint (``A1`` the Jacobian's change along the reference), so that
            the reference's first-order variation over a step, whose effect integrates to
            nearly zero, no longer enters the remainder box. Needs error dynamics whose
            remainder model is made in time (``ErrorDynamics.remainder_in_time``, the
            drone's); None: wherever the error dynamics allow it.
        remainder_lookahead: where the remainder model can bound several steps at once
            (``remainder.steps``, the drone's), bound this many steps in one vectorised
            call, each over its set's box predicted from the first step's (grown by
            ``_REMAINDER_MARGIN``) in the first step's shape coordinates; a step whose set
            falls outside its prediction starts a new batch (same guarantee; 1: one step at
            a time, the default).
        input_pieces: the disturbance and the remainder over a step enter the next error
            set as generators of this many equal pieces of the step (``_input_maps``), each
            with its own ``e^{A (h - s)}``; the box for that map's variation within a piece
            halves with each doubling, the generators grow by ``d + n`` per piece and step.
            1 is the default: on the drone, 2 pieces narrow the outlet by 1 % for 11 % more
            time (docs/results.md, 'What limits the drone').
    """

    step: float = 1.0 / 256.0
    taylor_order: int = 10
    max_passes: int = 40
    tube_margin: float = 0.05
    prediction_passes: int = 3
    lookahead: int = 8
    time_varying: bool | None = None
    remainder_lookahead: int = 1
    input_pieces: int = 1

    def __post_init__(self):
        if not (np.isfinite(self.step) and self.step > 0):
            raise ValueError(f"IntervalFunnelConfig.step must be positive, got {self.step!r}")
        if not (np.isfinite(self.tube_margin) and self.tube_margin > 0):
            raise ValueError(
                f"IntervalFunnelConfig.tube_margin must be positive, got {self.tube_margin!r}"
            )
        for name, least in (("taylor_order", 2), ("max_passes", 1), ("prediction_passes", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not (
                isinstance(value, int | np.integer) and value >= least
            ):
                raise ValueError(f"{name} must be an integer >= {least}, got {value!r}")
        lookahead = self.lookahead
        if isinstance(lookahead, bool) or not (
            isinstance(lookahead, int | np.integer) and lookahead >= 1
        ):
            raise ValueError(f"lookahead must be an integer >= 1, got {self.lookahead!r}")
        value = self.remainder_lookahead
        if isinstance(value, bool) or not (isinstance(value, int | np.integer) and value >= 1):
            raise ValueError(f"remainder_lookahead must be an integer >= 1, got {value!r}")
        value = self.input_pieces
        if isinstance(value, bool) or not (isinstance(value, int | np.integer) and value >= 1):
            raise ValueError(f"input_pieces must be an integer >= 1, got {value!r}")
        if self.time_varying not in (None, True, False):
            raise ValueError(f"time_varying must be True, False or None, got {self.time_varying!r}")


# --------------------------------------------------------------------------------------
# Symbolic preparation
# --------------------------------------------------------------------------------------
@dataclass
class ErrorDynamics:
    """Lambdified pieces of e' = F(e, w, rho) for interval and point evaluation."""

    n: int
    d: int
    k: int
    jac_ew_interval: Callable  # (e, w, r, rdot) intervals -> nested list (n, n+d)
    jac_ew_point: Callable
    f0_point: Callable  # F(0, 0, rho)
    jac_rho0_interval: Callable  # dF(0,0,rho)/drho over intervals (n, 2k)
    nominal_interval: Callable  # x_nom(r) over intervals
    f_natural_interval: Callable  # F with its min/max, natural interval extension
    hessian_interval: Callable  # d2 F / d(e,w)^2 over intervals (n, p, p)
    jac_ew0_interval: Callable  # d F / d(e,w) at e = w = 0 over reference intervals
    guards: list  # Guard records, see _choose_branches
    #: Optional: ``remainder_model(R)`` (R: the reference over each step, (K, k) Interval)
    #: returns ``rem(i, shape, AB)``, an enclosure of ``F(z, rho) - F(0, rho) - AB z`` over
    #: step i's set in the shape coordinates of ``_shape_coordinates`` (e.g. second-order
    #: Taylor models, ``drone._Tape.remainder_model``); intersected with the Hessian forms.
    remainder_model: Callable | None = None
    #: Optional: ``jacobian_hessian_bounds(*args)`` returns ``(J_lo, J_hi, H_lo, H_hi)`` as
    #: arrays (n, n + d, K) and (n, n + d, n + d, K), the same enclosures as
    #: ``jac_ew_interval`` and ``hessian_interval`` without building nested lists.
    jacobian_hessian_bounds: Callable | None = None
    #: Whether ``remainder_model(R, reference_in_time=(c, a, b))`` is supported: the
    #: reference over step i as ``c + a tau + [-b, b]`` (tau in [-1, 1]), and ``rem(i, shape,
    #: AB, AB_time)`` enclosing ``F - (AB + tau AB_time) z`` (the time-varying linearisation).
    remainder_in_time: bool = False


def _choose_branches(expr, guards: list, sym_args, n_ew: int):
    """Replaces Min/Max nodes by their non-constant argument and records guards."""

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
            guard = _make_guard(kept, limit, is_min, sym_args, n_ew)
            if guard is not None:
                guards.append(guard)
            return kept
        return node

    return visit(expr)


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


def _make_guard(expr, limit, is_upper, sym_args, n_ew: int) -> Guard | None:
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
        F.append(_choose_branches(Fi, guards, args, n + d))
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


def _columns(values, num: int) -> Interval:
    """A list of Intervals/numbers (one per component, each scalar or (num,)) -> (num, len)."""
    lifted = [Interval.lift(v) for v in values]
    return check_finite(
        Interval(
            np.stack([np.broadcast_to(v.lo, (num,)) for v in lifted], axis=1),
            np.stack([np.broadcast_to(v.hi, (num,)) for v in lifted], axis=1),
        )
    )


def _stack(nested, shape_k: int) -> tuple[np.ndarray, np.ndarray]:
    """Nested list of Intervals/numbers (rows x cols) -> lo, hi arrays (K, rows, cols)."""
    rows = len(nested)
    cols = len(nested[0])
    lo = np.empty((shape_k, rows, cols))
    hi = np.empty((shape_k, rows, cols))
    for i in range(rows):
        for j in range(cols):
            v = Interval.lift(nested[i][j])
            lo[:, i, j] = np.broadcast_to(v.lo, (shape_k,))
            hi[:, i, j] = np.broadcast_to(v.hi, (shape_k,))
    if np.isnan(lo).any() or np.isnan(hi).any():
        raise ValueError("an interval enclosure is NaN: an operation was undefined over the box")
    return lo, hi


def _steps_first(bounds: np.ndarray, shape_k: int) -> np.ndarray:
    """An array (..., K) -> a new array (K, ...), K broadcast to ``shape_k``; NaN raises."""
    out = np.moveaxis(bounds, -1, 0)
    out = np.array(np.broadcast_to(out, (shape_k, *out.shape[1:])))
    if np.isnan(out).any():
        raise ValueError("an interval enclosure is NaN: an operation was undefined over the box")
    return out


def _point_stack(nested, shape_k: int) -> np.ndarray:
    arr = np.empty((shape_k, len(nested), len(nested[0])))
    for i, row in enumerate(nested):
        for j, v in enumerate(row):
            arr[:, i, j] = np.broadcast_to(np.asarray(v, dtype=float), (shape_k,))
    return arr


# --------------------------------------------------------------------------------------
# Matrix exponential with a rigorous error bound
# --------------------------------------------------------------------------------------
def _balancing_ratio(M: np.ndarray) -> np.ndarray:
    """``D_i / D_j`` (K, n, n) for the diagonal similarities ``D^-1 M_k D`` that balance a
    batch M (``scipy.linalg.matrix_balance``; powers of two, so dividing by it is exact)."""
    from scipy.linalg import matrix_balance

    scale = np.ones(M.shape[:-1])
    for k in range(M.shape[0]):
        _, (scale[k], _) = matrix_balance(M[k], permute=False, separate=True)
    return scale[:, :, None] / scale[:, None, :]


def expm_enclosure(A: np.ndarray, t: float, order: int) -> tuple[np.ndarray, np.ndarray]:
    """exp(A t) for a batch A (K, n, n): (value, elementwise error bound).

    Each ``A t`` is first balanced by a diagonal similarity ``D^-1 (A t) D`` with powers of two
    (``scipy.linalg.matrix_balance``; exact in floating point), which keeps badly scaled
    closed loops (e.g. a quadrotor's fast attitude states) inside the series' radius. Truncated
    Taylor series on the balanced matrix; the truncation error is bounded in the infinity norm
    by ``a^(p+1) / (p+1)! / (1 - a / (p+2))``, ``a = ||D^-1 A t D||_inf``, the floating-point
    error of the series by ``(p + n + 2) u`` times the series of ``|D^-1 A t D|``; both are
    mapped back through the (exact) scaling.
    """
    M = A * t
    n = A.shape[-1]
    ratio = _balancing_ratio(M) if np.abs(M).sum(axis=-1).max() >= 0.5 else np.ones_like(M)
    M = M / ratio  # D^-1 M D
    eye = np.broadcast_to(np.eye(n), A.shape)
    term = eye.copy()
    value = eye.copy()
    absterm = eye.copy()
    absval = eye.copy()
    absM = np.abs(M)
    for i in range(1, order + 1):
        term = term @ M / i
        value = value + term
        absterm = absterm @ absM / i
        absval = absval + absterm
    a = np.abs(M).sum(axis=-1).max(axis=-1)
    p = order
    if np.any(a >= p + 2):
        raise ValueError("time step too large for the exponential enclosure")
    fact = float(np.prod(np.arange(1, p + 2, dtype=float)))
    trunc = a ** (p + 1) / fact / (1.0 - a / (p + 2))
    err = trunc[:, None, None] * np.ones_like(value) + (p + n + 4) * _U * absval * 2
    return value * ratio, err * ratio


# --------------------------------------------------------------------------------------
# The method
# --------------------------------------------------------------------------------------
def compute_interval_funnel(
    primitive: MotionPrimitive,
    closed_loop_with_reference: Diagram,
    nominal_map: Callable[[list], list],
    inlet: Box | Parallelotope,
    disturbance_bound,
    config: IntervalFunnelConfig | None = None,
    error_dynamics: ErrorDynamics | None = None,
    outlet_shape: np.ndarray | None = None,
    tube_guess: Interval | None = None,
) -> Funnel:
    """Rigorous funnel of ``primitive`` from ``inlet`` (state box at t = 0, primitive-local
    frame; a Box or a Parallelotope) under every disturbance with
    ``|w_j| <= disturbance_bound[j]``. The outlet is returned as the tightest parallelotope
    ``{lo <= M x <= hi}`` with ``M = outlet_shape`` (default: the inlet's M, so that the
    composability test against a same-shaped inlet is exact); the full outlet zonotope is kept
    in ``funnel.arrays`` ("outlet_center", "outlet_generators").

    ``error_dynamics`` (from ``prepare_error_dynamics``) can be passed to reuse the symbolic
    preparation across primitives that share one closed-loop structure.
    """
    config = config if config is not None else IntervalFunnelConfig()
    started = _time.perf_counter()
    gamma = check_bound(disturbance_bound)
    if isinstance(inlet, Box):
        inlet = Parallelotope.from_box(inlet)
    if not isinstance(inlet, Parallelotope):
        raise TypeError(
            f"the interval method needs a Box or Parallelotope inlet, got {type(inlet).__name__}"
        )
    if error_dynamics is None:
        dynamics = ClosedLoopDynamics.from_diagram(closed_loop_with_reference)
        error_dynamics = prepare_error_dynamics(dynamics, nominal_map)
    ed = error_dynamics
    n, d, k = ed.n, ed.d, ed.k
    h = config.step
    times = check_funnel_problem(primitive, n, d, k, gamma, inlet.dim, h)
    if nominal_map is not None:
        check_nominal_follows_reference(primitive, nominal_map)
    num_steps = len(times) - 1

    # Reference over each step: (r, r') = entries [0:k] and [rows: rows + k] of the stack.
    order = primitive.reference_derivative_order
    rows = primitive.reference_trajectory.rows()
    stack = enclose_reference(primitive.reference_trajectory, order + 1, times[:-1], times[1:])
    R = stack[:, :k]
    Rdot = stack[:, rows : rows + k]
    rho_mid = _rho_points(primitive, 0.5 * (times[:-1] + times[1:]), k)
    r_cols = [R[:, j] for j in range(k)]
    rdot_cols = [Rdot[:, j] for j in range(k)]
    zeros_e = [0.0] * n
    zeros_w = [0.0] * d

    # Linearisation at (0, 0, rho_mid) and the drift F(0, 0, rho) over each step.
    rm_cols = [rho_mid[:, j] for j in range(2 * k)]
    J_mid = _point_stack(ed.jac_ew_point(*zeros_e, *zeros_w, *rm_cols), num_steps)
    A, B = J_mid[:, :, :n], J_mid[:, :, n:]
    f0_mid = np.stack(
        [np.broadcast_to(v, (num_steps,)) for v in ed.f0_point(*zeros_e, *zeros_w, *rm_cols)],
        axis=1,
    )
    Jr_lo, Jr_hi = _stack(
        ed.jac_rho0_interval(*[Interval(0.0)] * n, *[Interval(0.0)] * d, *r_cols, *rdot_cols),
        num_steps,
    )
    rho_box = Interval(
        np.concatenate([R.lo, Rdot.lo], axis=1), np.concatenate([R.hi, Rdot.hi], axis=1)
    )
    drift = interval_matvec(Jr_lo, Jr_hi, rho_box - rho_mid) + Interval(
        f0_mid - 4 * _U * np.abs(f0_mid), f0_mid + 4 * _U * np.abs(f0_mid)
    )
    Phi, Phi_err = expm_enclosure(A, h, config.taylor_order)
    input_maps, vary = _input_maps(A, h, config.input_pieces, config.taylor_order)
    within_step = _within_step_bounds(A, h, config.taylor_order)
    W = Interval(-gamma, gamma)
    time_varying = config.time_varying
    supported = ed.remainder_model is not None and ed.remainder_in_time
    if time_varying and not supported:
        raise ValueError(
            "time_varying=True needs error dynamics with a remainder model in time "
            "(ErrorDynamics.remainder_in_time); these have none"
        )
    time_varying = supported if time_varying is None else time_varying
    linear_in_time = None
    remainder = None
    if time_varying:
        linear_in_time = _linearisation_in_time(ed, primitive, times, A, config.taylor_order)
        remainder = ed.remainder_model(R, reference_in_time=_reference_in_time(primitive, times, k))
    elif ed.remainder_model is not None:
        remainder = ed.remainder_model(R)

    # Initial error box: inlet minus the nominal at t = 0 (enclosed).
    R0 = enclose_reference(primitive.reference_trajectory, order, np.array([0.0]), np.array([0.0]))
    x0 = _columns(ed.nominal_interval(*[R0[:, j] for j in range(k)]), 1)[0]
    z0 = inlet.as_zonotope()
    # e(0) = x(0) - x_nom(0): the inlet zonotope shifted by the enclosed nominal start.
    e_center = z0.center - x0.mid
    e_generators = np.hstack(
        [z0.generators, np.diag(x0.rad + 4 * _U * (np.abs(z0.center) + np.abs(x0.mid)) + 1e-300)]
    )
    e_init = (e_center, e_generators)

    args = (
        ed,
        None,
        e_init,
        W,
        r_cols,
        rdot_cols,
        drift,
        A,
        B,
        Phi,
        Phi_err,
        input_maps,
        vary,
        within_step,
        h,
        num_steps,
    )
    tube = _initial_tube(e_init, gamma, B, h, num_steps) if tube_guess is None else tube_guess
    # Prediction passes: every step's bounds at once over the current tubes (not validated),
    # then tubes grown around the Picard boxes they produced.
    predicted_ok = tube_guess is not None
    passes = 1
    for _ in range(config.prediction_passes):
        try:
            predicted = _propagate(
                *_with_tube(args, tube),
                tube_margin=config.tube_margin,
                tube_given=True,
                predict=True,
            )
        except (ValueError, FloatingPointError):
            break  # an unvalidated prediction went undefined: grow tubes step by step instead
        grown = predicted["picard"].hull(0.0)
        if not (np.all(np.isfinite(grown.lo)) and np.all(np.isfinite(grown.hi))):
            break
        tube = Interval(
            grown.lo - config.tube_margin * grown.rad - 1e-9,
            grown.hi + config.tube_margin * grown.rad + 1e-9,
        )
        predicted_ok = True
        passes += 1
    if not predicted_ok:
        tube = _initial_tube(e_init, gamma, B, h, num_steps)
    # The rigorous pass: validates every step (refining a tube where the prediction was short;
    # without a prediction, every step's tube is grown from the previous step's).
    try:
        result = _propagate(
            *_with_tube(args, tube),
            tube_margin=config.tube_margin,
            tube_given=predicted_ok,
            remainder=remainder,
            lookahead=config.lookahead,
            remainder_lookahead=config.remainder_lookahead,
            linear_in_time=linear_in_time,
        )
    except ValueError as error:
        raise FunnelBlowUpError(
            f"the enclosure of primitive {primitive.name!r} became undefined ({error}): the "
            "reachable set grows too fast; try a smaller step, inlet or disturbance bound"
        ) from error
    if np.any(result["failed"]):
        first = int(np.flatnonzero(result["failed"])[0])
        raise FunnelBlowUpError(
            f"could not validate the enclosure of step {first} (t = {times[first]:.4f} s) of "
            f"primitive {primitive.name!r}: the reachable set grows too fast; try a smaller "
            "step, a smaller inlet or a smaller disturbance bound"
        )

    # State boxes over each step: x_nom(R_k) + E_k.
    xn = _columns(ed.nominal_interval(*r_cols), num_steps)
    state = xn + result["interval"]
    nominal = primitive.nominal_state(times)
    # Outlet: x_nom(T) + box(Z_K), enclosed.
    RT = enclose_reference(primitive.reference_trajectory, order, times[-1:], times[-1:])
    xT = _columns(ed.nominal_interval(*[RT[:, j] for j in range(k)]), 1)[0]
    shape = inlet.M if outlet_shape is None else np.asarray(outlet_shape, dtype=float)
    out_center = result["final_center"] + xT.mid
    out_generators = np.hstack(
        [
            result["final_generators"],
            np.diag(xT.rad + 4 * _U * (np.abs(out_center) + np.abs(xT.mid)) + 1e-300),
        ]
    )
    out_zonotope = Zonotope(out_center, out_generators)
    out_lo, out_hi = out_zonotope.support_bounds(shape)
    outlet = Parallelotope(shape, out_lo, out_hi)
    elapsed = _time.perf_counter() - started
    return Funnel(
        primitive=primitive.name,
        times=times,
        interval_lo=state.lo,
        interval_hi=state.hi,
        nominal=nominal,
        inlet=inlet,
        outlet=outlet,
        method="interval",
        soundness=SOUNDNESS,
        disturbance_bound=gamma,
        metadata={
            "step": h,
            "passes": passes,
            "compute_time_s": elapsed,
            "num_generators": int(result["num_generators"]),
            "refined_steps": int((result["refined"] > 0).sum()),
            # evaluations of the interval bounds over tubes in the rigorous pass (each one
            # vectorised over the steps it covers)
            "tube_evaluations": int(result["tube_evaluations"]),
            # smallest distance between a proved smooth-branch bound and its limit (e.g. the
            # steering argument L omega / v against tan(pi/3)); <= 0 never happens (it raises)
            "guard_slack_min": float(result["guard_slack"].min()),
            "taylor_order": config.taylor_order,
            "time_varying": bool(time_varying),
        },
        arrays={
            "tube_lo": result["tube"].lo,
            "tube_hi": result["tube"].hi,
            "outlet_center": out_center,
            "outlet_generators": out_generators,
            "error_lo": result["interval"].lo,
            "error_hi": result["interval"].hi,
            "point_error_lo": result["points"].lo,
            "point_error_hi": result["points"].hi,
        },
    )


def _shape_coordinates(c, G, step_box, W, n):
    """Coordinates y = T^-1 e in which the step's error set (zonotope c + G beta plus the
    step's motion box, hull 0) is nearly a box, T from the zonotope's shape G G'. Returns
    (Tf, yz, delta, zz): Tf = blockdiag(T, I) acting on z = (e, w), the box yz of (y, w), the
    bound delta on the residual e - T y of the computed inverse, and yz's outer products."""
    return _shape_with_box(_shape_basis(c, G, n), step_box, W, n)


def _shape_basis(c, G, n, fixed=None) -> dict:
    """The part of ``_shape_coordinates`` that depends on the zonotope only; ``fixed``: the
    ``(T, T^-1)`` of an earlier basis to use instead of the zonotope's own."""
    if fixed is None:
        lam, V = np.linalg.eigh(G @ G.T + 1e-24 * np.eye(n))
        scale = np.sqrt(np.maximum(lam, 1e-24))
        T = V * scale[None, :]
        Tinv = (V / scale[None, :]).T
    else:
        T, Tinv = fixed
    cy, abs_Gy, resid, magnitude = _generator_sums(
        np.ascontiguousarray(T), np.ascontiguousarray(Tinv), G, np.ascontiguousarray(c)
    )
    return {
        "T": T,
        "Tinv": Tinv,
        "abs_T": np.abs(T),
        "abs_Tinv": np.abs(Tinv),
        "cy": cy,
        "abs_Gy": abs_Gy,
        "m": G.shape[1],
        "resid": resid,
        "inverse_resid": np.abs(np.eye(n) - T @ Tinv),
        "magnitude": magnitude,
    }


def _generator_sums(T, Tinv, G, c):
    """``cy = T^-1 c`` and, with ``Gy = T^-1 G`` (as computed), ``sum_j |Gy_j|``,
    ``sum_j |G_j - T Gy_j| + |c - T cy|`` and ``sum_j |G_j| + |c|`` (floating point;
    ``_shape_with_box`` adds the bound on their rounding, which holds for any order of
    summation). The products by BLAS, the sums in one compiled pass (numpy's would make
    three temporaries the size of G)."""
    Gy = Tinv @ G
    cy = Tinv @ c
    abs_Gy, resid, magnitude = _row_sums(G, Gy, T @ Gy)
    return cy, abs_Gy, resid + np.abs(c - T @ cy), magnitude + np.abs(c)


@numba.njit(cache=True)
def _row_sums(G, Gy, TGy):
    """Per row a: ``sum_j |Gy[a, j]|``, ``sum_j |G[a, j] - TGy[a, j]|``, ``sum_j |G[a, j]|``."""
    n, m = G.shape
    abs_Gy, resid, magnitude = np.zeros(n), np.zeros(n), np.zeros(n)
    for a in range(n):
        s1, s2, s3 = 0.0, 0.0, 0.0
        for j in range(m):
            s1 += abs(Gy[a, j])
            s2 += abs(G[a, j] - TGy[a, j])
            s3 += abs(G[a, j])
        abs_Gy[a], resid[a], magnitude[a] = s1, s2, s3
    return abs_Gy, resid, magnitude


def _shape_with_box(basis: dict, step_box, W, n):
    """``_shape_coordinates`` from its ``_shape_basis`` and the step's box."""
    p = n + len(W.lo)
    cy, abs_Gy = basis["cy"], basis["abs_Gy"]
    ry = (abs_Gy + basis["abs_Tinv"] @ step_box) * (1 + (basis["m"] + 4) * 2 * _U) + 1e-300
    resid = (
        basis["resid"]
        + basis["inverse_resid"] @ step_box
        + 4 * (n + 2) * _U * (basis["abs_T"] @ (abs_Gy + np.abs(cy) + ry) + basis["magnitude"])
        + 1e-300
    )
    yz = Interval(
        np.concatenate([np.minimum(cy - ry, 0.0), W.lo]),
        np.concatenate([np.maximum(cy + ry, 0.0), W.hi]),
    )
    Tf = np.eye(p)
    Tf[:n, :n] = basis["T"]
    delta = np.concatenate([resid, np.zeros(p - n)])
    return Tf, yz, delta, _outer_interval(yz)


def _input_maps(A, h: float, pieces: int, order: int):
    """How an input ``v(s)`` over step ``[0, h]`` enters: ``int_0^h e^{A (h-s)} v(s) ds`` lies in
    ``sum_q maps[:, q] int_{piece q} v ds`` plus a box ``h vary |v|``, for any measurable ``v``
    bounded by ``|v|`` (``maps``: (K, pieces, n, n), ``e^{A (h - s_q)}`` at the midpoints
    ``s_q`` of the ``pieces`` equal pieces; ``vary``: (K, n, n)). Over piece q,
    ``e^{A (h-s)} = e^{A lead_q} e^{A (end_q - s)}`` with ``lead_q = h - end_q``; the second
    factor's variation about its midpoint value is :func:`_variation_bound` of the piece, the
    first is bounded by its enclosure, and the products' enclosure errors are added."""
    sub = h / pieces
    mid_map, mid_err = expm_enclosure(A, 0.5 * sub, order)  # e^{A sub/2}
    V_sub = _variation_bound(A, mid_map, mid_err, sub, order)
    n = A.shape[-1]
    maps, total = [], np.zeros_like(A)
    for q in range(pieces):
        lead = (pieces - q - 1) * sub
        if lead == 0.0:
            maps.append(mid_map)
            total = total + V_sub
            continue
        value, err = expm_enclosure(A, lead + 0.5 * sub, order)
        lead_map, lead_err = expm_enclosure(A, lead, order)
        abs_lead = np.abs(lead_map) + lead_err  # >= |e^{A lead}|
        maps.append(value)
        total = total + (abs_lead @ (V_sub + mid_err)) * (1 + 4 * (n + 2) * _U) + err
    vary = np.nextafter((total / pieces) * (1 + 4 * (pieces + 2) * _U) + 1e-300, np.inf)
    return np.stack(maps, axis=1), vary


def _variation_bound(A, Phi_half, Phi_half_err, h: float, order: int) -> np.ndarray:
    """``V`` (K, n, n) with ``int_0^h |e^{A (h - s)} - Phi_half| ds <= h V`` entrywise, for
    ``Phi_half`` the computed ``e^{A h/2}`` (error ``Phi_half_err``): the variation of the
    step's input map, which ``_propagate`` adds as a box ``h V |v|`` for inputs ``|v|``.

    ``|e^{A (h-s)} - e^{A h/2}| <= |e^{A h/2}| (e^{|A| |s - h/2|} - I)``, whose mean over the
    step is ``S = sum_{j >= 1} X^j / (j + 1)!`` with ``X = |A| h / 2`` (half the pointwise
    bound ``e^X - I`` at the step's ends, to first order). ``S`` is summed to ``order`` terms
    (all non-negative, rounding inflated), its tail bounded by ``X^(order+1) e^X / (order+2)!``
    with ``e^X`` enclosed by :func:`expm_enclosure`."""
    n = A.shape[-1]
    X = np.abs(A) * (0.5 * h)
    if not np.all(np.isfinite(X)):
        raise ValueError("the linearisation has non-finite entries")
    eX, eX_err = expm_enclosure(np.abs(A), 0.5 * h, order)
    term = np.broadcast_to(np.eye(n), A.shape).copy()
    total = np.zeros_like(X)
    for j in range(1, order + 1):
        term = term @ X / (j + 1)  # X^j / (j + 1)!
        total = total + term
    power = term @ X / (order + 2)  # X^(order+1) / (order+2)!
    tail = power @ (eX + eX_err)
    # Every operation above is on non-negative numbers: term j is computed to a relative
    # (j + 1)(n + 2) u (X itself, then a product of n terms and a division per power), the
    # tail to (order + 3)(n + 2) u, their sum to (order + 2) u more.
    mean = (total + tail) * (1 + 2 * (order + 4) * (n + 3) * _U) + 1e-300
    absPhi = np.abs(Phi_half) + Phi_half_err  # >= |e^{A h/2}|
    vary = (absPhi @ mean) * (1 + 4 * (n + 2) * _U) + Phi_half_err
    return np.nextafter(vary, np.inf)


def _within_step_bounds(A: np.ndarray, h: float, order: int):
    """``(E, U)``, entrywise bounds for s in [0, h] on a step's motion (``A``: (K, n, n)):
    ``|e^{A s} - I - (s / h)(e^{A h} - I)| <= E`` and ``|e^{A s}| <= U``. In the balanced
    coordinates of ``expm_enclosure`` (``B = D^-1 A D``, D powers of two) the series terms of
    order j >= 2 differ by at most ``h^j |B|^j / j!``, so ``E = D (e^{|B| h} - I - h |B|)
    D^-1`` and ``U = D e^{|B| h} D^-1`` (balancing keeps these near the true sizes)."""
    n = A.shape[-1]
    ratio = _balancing_ratio(A * h)
    absB = np.abs(A / ratio)
    value, err = expm_enclosure(absB, h, order)
    U = np.nextafter((value + err) * (1 + 4 * _U), np.inf)
    E = U - np.eye(n) - h * absB
    E = np.maximum(np.nextafter(E + (n + 4) * _U * (U + h * absB + 1.0), np.inf), 0.0)
    return E * ratio, U * ratio


def _step_set(c, G, Phi, Phi_err, within_step, i, h):
    """The error set over step i, ``e(s) = e^{A s} e_k + int_0^s e^{A (s-u)} v(u) du`` for s
    in [0, h] and ``e_k`` in the zonotope (c, G), as a zonotope with a box:
    ``e^{A s} = (I + Phi) / 2 + lambda (Phi - I) / 2 + D(s)``, lambda in [-1, 1],
    ``|D| <= E + Phi_err`` (``_within_step_bounds``; ``lambda beta_j`` are new factors); the
    integral lies in ``h U |v|``. Returns (centre, generators, box, hU): the box without the
    integral, which ``_step_box(box, hU, v_mag)`` adds for ``|v| <= v_mag`` (``v = B w + l``,
    the disturbance and the linearisation remainder over the step's tube)."""
    E, U = within_step
    n = len(c)
    eye = np.eye(n)
    plus, minus = 0.5 * (eye + Phi), 0.5 * (Phi - eye)
    centre = plus @ c
    generators = np.hstack([plus @ G, minus @ G, (minus @ c)[:, None]])
    mag = np.abs(c) + np.abs(G).sum(axis=1)
    box = (
        (E[i] + Phi_err) @ mag
        + (n + 4) * 2 * _U * ((np.abs(Phi) + eye) @ mag)  # rounding of the products
        + 1e-300
    )
    return centre, generators, np.nextafter(box * (1 + 8 * _U), np.inf), h * U[i]


def _step_box(box, hU, v_mag):
    """The step set's box with the integral ``h U v_mag`` added, rounded up."""
    n = len(box)
    return np.nextafter((box + hU @ v_mag) * (1 + 4 * (n + 2) * _U), np.inf)


def _quadratic_in_shape_coordinates(H_lo, H_hi, shape) -> Interval:
    """Encloses z' H z / 2 (one value per component of H: (m, p, p)) over the step's error
    set, evaluated in the shape coordinates of ``_shape_coordinates`` so that correlated errors
    are not combined as if independent; the inverse's residual enters as cross terms."""
    Tf, yz, delta, zz = shape
    p = H_lo.shape[-1]
    Hc, Hr = 0.5 * (H_lo + H_hi), 0.5 * (H_hi - H_lo)
    absTf = np.abs(Tf)
    Hy_c = Tf.T @ Hc @ Tf  # broadcast over the components
    Hy_r = absTf.T @ (Hr + 4 * (p + 2) * _U * (np.abs(Hc) + Hr)) @ absTf + 1e-300
    quad = Interval(Hy_c - Hy_r, Hy_c + Hy_r) * zz[None]
    q_lo, q_hi = quad.lo.sum(axis=(1, 2)), quad.hi.sum(axis=(1, 2))
    Hmag = np.maximum(np.abs(H_lo), np.abs(H_hi))
    cross = (Hmag @ (2 * (absTf @ yz.mag) + delta)) @ delta
    slack = p * p * 2 * _U * np.maximum(np.abs(q_lo), np.abs(q_hi)) + 1e-300
    return Interval(0.5 * (q_lo - slack - cross), 0.5 * (q_hi + slack + cross))


def _outer_interval(v: Interval) -> Interval:
    """Interval enclosure of z_j z_k for z in the box v (squares are non-negative)."""
    a = v.lo[:, None] * v.lo[None, :]
    b = v.lo[:, None] * v.hi[None, :]
    c = v.hi[:, None] * v.lo[None, :]
    d = v.hi[:, None] * v.hi[None, :]
    lo = np.minimum(np.minimum(a, b), np.minimum(c, d))
    hi = np.maximum(np.maximum(a, b), np.maximum(c, d))
    diag = np.arange(len(v.lo))
    lo[diag, diag] = np.where((v.lo <= 0) & (v.hi >= 0), 0.0, lo[diag, diag])
    return Interval(np.nextafter(lo, -np.inf), np.nextafter(hi, np.inf))


def _prove_guards_on_step(
    ed, guard_data, tb, i, c, G, step_box, vec, W, region, r_cols, rdot_cols, shape
):
    """Proves each smooth branch over the convex hull of {0} and the step's reachable set.

    First with the mean-value form about the nominal, whose linear part is evaluated over the
    zonotope (so correlated errors are not treated as independent):
    ``g(0) + grad g(0) e + (grad g(T) - grad g(0)) e``; where that fails, on the step's box
    split into sub-boxes (``check_guards``). Raises ``SaturationError`` if both fail.
    """
    n = ed.n
    slacks = []
    for q, (g, g0, gp, dr_lo, dr_hi) in enumerate(guard_data):
        a_e, a_w = gp[i, :n], gp[i, n:]
        spread = np.abs(a_e @ G).sum() + np.abs(a_e) @ step_box
        centre = a_e @ c
        slack = 8 * _U * (np.abs(a_e) @ (np.abs(c) + np.abs(G).sum(axis=1)) + spread)
        lin_hi = max(0.0, centre + spread + slack) + np.abs(a_w) @ W.hi
        lin_lo = min(0.0, centre - spread - slack) - np.abs(a_w) @ W.hi
        d_lo = np.nextafter(tb[f"g{q}_lo"][i] - gp[i], -np.inf)
        d_hi = np.nextafter(tb[f"g{q}_hi"][i] - gp[i], np.inf)
        rest = interval_matvec(d_lo[None, :], d_hi[None, :], vec)
        lo = g0.lo[i] + lin_lo + rest.lo[0]
        hi = g0.hi[i] + lin_hi + rest.hi[0]
        # Second-order form: g(0) + grad g(0, rho_mid) e + (grad g(0, rho) - ...) z
        #                    + z' H_g z / 2, the quadratic in the zonotope's shape coordinates.
        quad = _quadratic_in_shape_coordinates(
            tb[f"g{q}_H_lo"][i][None], tb[f"g{q}_H_hi"][i][None], shape
        )
        drho = interval_matvec(dr_lo[i][None, :], dr_hi[i][None, :], vec)
        lo2 = g0.lo[i] + lin_lo + drho.lo[0] + quad.lo[0]
        hi2 = g0.hi[i] + lin_hi + drho.hi[0] + quad.hi[0]
        lo, hi = max(lo, lo2), min(hi, hi2)
        lo, hi = lo - 8 * _U * abs(lo) - 1e-300, hi + 8 * _U * abs(hi) + 1e-300
        slack = (g.limit - hi) if g.is_upper else (lo - g.limit)
        slacks.append(slack)
        if slack > 0:
            continue
        check_guards(
            ed,
            region[None] if region.lo.ndim == 1 else region,
            W,
            [col[i : i + 1] for col in r_cols],
            [col[i : i + 1] for col in rdot_cols],
            step_offset=i,
            only=[q],
            mean_value_range=(lo, hi),
        )
    return min(slacks) if slacks else np.inf


def check_guards(
    ed: ErrorDynamics,
    region: Interval,
    W: Interval,
    r_cols,
    rdot_cols,
    splits=(4, 8, 16),
    step_offset: int = 0,
    only=None,
    mean_value_range=None,
) -> None:
    """Proves every smooth branch over each step's region (K, n) x W x R_k.

    Each region is split into ``m^n`` sub-boxes and the guard enclosed on each by the
    mean-value form ``g(centre) + grad g(sub-box) (e - centre)`` (the centre value itself in
    interval arithmetic); steps that fail are retried with finer splits. Raises
    ``SaturationError`` when a branch cannot be proved at the finest split.
    """
    n, d = ed.n, ed.d
    pending = np.arange(region.lo.shape[0])
    for m in splits:
        if not ed.guards or pending.size == 0:
            return
        # sub-box offsets in [0, 1]^n
        grid = np.stack(np.meshgrid(*[np.arange(m)] * n, indexing="ij"), -1).reshape(-1, n)
        lo = region.lo[pending][:, None, :]
        width = (region.hi - region.lo)[pending][:, None, :] / m
        sub_lo = lo + grid[None] * width
        sub_hi = sub_lo + width
        sub_lo = np.nextafter(sub_lo, -np.inf) if m > 1 else sub_lo
        sub_hi = np.minimum(np.nextafter(sub_hi, np.inf), region.hi[pending][:, None, :] + 0)
        sub_hi = np.maximum(sub_hi, sub_lo)
        centre = 0.5 * (sub_lo + sub_hi)
        shape = sub_lo.shape[:2]
        e_box = [Interval(sub_lo[..., i], sub_hi[..., i]) for i in range(n)]
        e_mid = [Interval(centre[..., i]) for i in range(n)]
        w_box = [Interval(np.full(shape, W.lo[j]), np.full(shape, W.hi[j])) for j in range(d)]
        refs = [
            Interval(
                np.broadcast_to(c.lo[pending][:, None], shape),
                np.broadcast_to(c.hi[pending][:, None], shape),
            )
            for c in (*r_cols, *rdot_cols)
        ]
        ok = np.ones(shape[0], dtype=bool)
        for q, g in enumerate(ed.guards):
            if only is not None and q not in only:
                continue
            value = Interval.lift(g.value_interval(*e_mid, *w_box, *refs))
            grad = g.grad_interval(*e_box, *w_box, *refs)
            total = value
            for i in range(n):
                total = total + Interval.lift(grad[i]) * (e_box[i] - e_mid[i])
            # w enters through its own gradient over the whole box
            for j in range(d):
                total = total + Interval.lift(grad[n + j]) * w_box[j]
            lo_all = np.broadcast_to(total.lo, shape).min(axis=1)
            hi_all = np.broadcast_to(total.hi, shape).max(axis=1)
            ok &= (hi_all < g.limit) if g.is_upper else (lo_all > g.limit)
        pending = pending[~ok]
    if pending.size:
        g = ed.guards[only[0] if only else 0]
        extra = ""
        if mean_value_range is not None:
            extra = f" (mean-value range [{mean_value_range[0]:.4g}, {mean_value_range[1]:.4g}]"
            extra += f", limit {g.limit:.4g})"
        raise SaturationError(
            f"cannot prove the smooth branch '{g.text}' on step {int(pending[0]) + step_offset}"
            f"{extra}: a saturation may be active inside the funnel (lower the gains or the "
            "inlet)"
        )


#: Relative growth of a step's set box (in the batch's shape coordinates) over the first
#: step's, allowed for the later steps of a batch of remainder bounds.
_REMAINDER_MARGIN = 0.02


def _remainder_batch(batch, remainder, i, shape, basis, AB, AB_time, until):
    """The batch of remainder bounds that covers step i: the current one if step i's set
    (its box ``shape[1]`` and residual bound ``shape[2]`` in the batch's coordinates) lies in
    the box the batch was bounded over (None if it does not: the step is bounded alone, and
    the next one in its own coordinates); without a current batch, a new one for steps
    i..until-1 bounded over step i's box (exactly, for step i; grown by ``_REMAINDER_MARGIN``
    about its centre, and the residual bound doubled, for the later ones) in step i's
    coordinates."""
    Tf, yz, delta, _ = shape
    if batch is not None:
        j = i - batch["start"]
        inside = (
            np.all(yz.lo >= batch["lo"][j])
            and np.all(yz.hi <= batch["hi"][j])
            and np.all(delta <= batch["delta"][j])
        )
        return batch if inside else None
    L = until - i
    mid, rad = yz.mid, yz.rad
    grown = rad * (1 + _REMAINDER_MARGIN) + 1e-300
    lo = np.tile(np.nextafter(mid - grown, -np.inf), (L, 1))
    hi = np.tile(np.nextafter(mid + grown, np.inf), (L, 1))
    lo[0], hi[0] = yz.lo, yz.hi
    deltas = np.tile(2 * delta + 1e-300, (L, 1))
    deltas[0] = delta
    steps = np.arange(i, until)
    bounds = remainder.steps(
        steps, Tf, lo, hi, deltas, AB[i:until], None if AB_time is None else AB_time[i:until]
    )
    return {
        "start": i,
        "until": until,
        "T": (basis["T"], basis["Tinv"]),
        "lo": lo,
        "hi": hi,
        "delta": deltas,
        "bounds": bounds,
    }


def _widened(v: Interval, r: np.ndarray) -> Interval:
    """``v + [-r, r]``, rounded outward."""
    return Interval(np.nextafter(v.lo - r, -np.inf), np.nextafter(v.hi + r, np.inf))


def _rho_points(primitive: MotionPrimitive, t: np.ndarray, k: int) -> np.ndarray:
    """``rho = (r, r')`` at times t (point values), (len(t), 2 k)."""
    order = primitive.reference_derivative_order
    rows = primitive.reference_trajectory.rows()
    stack = np.concatenate(
        [primitive.reference(t), _derivative_block(primitive, t, order + 1)], axis=1
    )
    return np.concatenate([stack[:, :k], stack[:, rows : rows + k]], axis=1)


def _linearisation_in_time(ed, primitive, times, A, order):
    """The time-varying linearisation ``A + (t - t_mid) A1`` of each step and its exact
    first-order effect: ``(A1, C, C_err, AB_time)``, with A1 (K, n, n) the secant of the
    Jacobian ``d F / d e`` at (0, 0, rho) between the step's ends (any matrix is sound: what
    it misses stays in the remainder), ``C = int_0^h e^{A (h - s)} A1 (s - h/2) e^{A s} ds``
    enclosed (``|C - C_exact| <= C_err``) from the exponential of the block matrix
    ``[[A, A1, 0], [0, A, I], [0, 0, A]]`` (Van Loan), and ``AB_time = (h/2) [A1, 0]``
    (the linearisation's change over half a step, in the remainder model's ``tau``)."""
    n, d, k = ed.n, ed.d, ed.k
    num_steps = len(times) - 1
    h = float(times[1] - times[0])
    rho = _rho_points(primitive, times, k)
    cols = [rho[:, j] for j in range(2 * k)]
    J = _point_stack(ed.jac_ew_point(*[0.0] * n, *[0.0] * d, *cols), num_steps + 1)
    A1 = (J[1:, :, :n] - J[:-1, :, :n]) / h
    eye = np.broadcast_to(np.eye(n), A.shape)
    block = np.zeros((num_steps, 3 * n, 3 * n))
    block[:, :n, :n] = block[:, n : 2 * n, n : 2 * n] = block[:, 2 * n :, 2 * n :] = A
    block[:, :n, n : 2 * n] = A1
    block[:, n : 2 * n, 2 * n :] = eye
    E, E_err = expm_enclosure(block, h, order)
    E12, E13 = E[:, :n, n : 2 * n], E[:, :n, 2 * n :]
    C = E13 - (0.5 * h) * E12
    C_err = E_err[:, :n, 2 * n :] + 0.5 * h * E_err[:, :n, n : 2 * n]
    C_err = np.nextafter(
        (C_err + 4 * _U * (np.abs(E13) + 0.5 * h * np.abs(E12))) * (1 + 4 * _U), np.inf
    )
    AB_time = np.zeros((num_steps, n, n + d))
    AB_time[:, :, :n] = (0.5 * h) * A1
    return A1, C, C_err, AB_time


def _reference_in_time(primitive: MotionPrimitive, times: np.ndarray, k: int):
    """``(c, a, b)``, (K, k) each: over step i of the uniform grid ``times`` the reference lies
    in ``c + a tau + [-b, b]``, tau in [-1, 1] the normalised time: Taylor's formula about the
    midpoint, ``r(t) = r(t_mid) + r'(t_mid) s + r''(zeta) s^2 / 2``, |s| <= h/2, every term enclosed
    (the values at the midpoint and r'' over the step by interval Horner evaluation). A step
    that straddles a break of the piecewise-polynomial reference (where r need not be twice
    differentiable) gets ``a = 0`` and the box of r over the step."""
    order = primitive.reference_derivative_order
    rows = primitive.reference_trajectory.rows()
    traj = primitive.reference_trajectory
    h = float(times[1] - times[0])
    mid = 0.5 * (times[:-1] + times[1:])
    at_mid = enclose_reference(traj, order + 1, mid, mid)
    r_mid, rdot_mid = at_mid[:, :k], at_mid[:, rows : rows + k]
    rddot = enclose_reference(traj, order + 2, times[:-1], times[1:])[:, 2 * rows : 2 * rows + k]
    c = r_mid.mid
    a = (0.5 * h) * rdot_mid.mid
    spread = np.maximum(r_mid.hi - c, c - r_mid.lo)
    slope_spread = (0.5 * h) * np.maximum(rdot_mid.hi - rdot_mid.mid, rdot_mid.mid - rdot_mid.lo)
    b = spread + slope_spread + (0.125 * h * h) * rddot.mag + 4 * _U * (np.abs(a) + np.abs(c))
    b = np.nextafter(b * (1 + 8 * _U), np.inf) + 1e-300
    breaks = np.asarray(traj.get_segment_times())[1:-1]
    straddle = np.any((times[:-1, None] < breaks) & (breaks < times[1:, None]), axis=1)
    if np.any(straddle):
        box = enclose_reference(traj, order, times[:-1][straddle], times[1:][straddle])[:, :k]
        c[straddle], a[straddle] = box.mid, 0.0
        b[straddle] = np.nextafter(
            np.maximum(box.hi - box.mid, box.mid - box.lo) * (1 + 8 * _U), np.inf
        )
    return c, a, b


def _derivative_block(primitive: MotionPrimitive, t: np.ndarray, order: int) -> np.ndarray:
    """The derivative of order ``order`` of the flat outputs at times t (point values)."""
    traj = primitive.reference_trajectory.derivative(order)
    return np.stack([np.asarray(traj.value(ti)).ravel() for ti in t])


def _with_tube(args, tube):
    return (args[0], tube, *args[2:])


def _initial_tube(e_init, gamma, B, h, num_steps) -> Interval:
    """A first tube guess: the inlet, slightly grown; failed steps are grown step by step."""
    lo, hi = Zonotope(*e_init).bounding_box()
    base = Interval(lo, hi).hull(0.0)
    margin = 0.1 * base.rad + 1e-3
    lo = np.broadcast_to(base.lo - margin, (num_steps, len(base.lo))).copy()
    hi = np.broadcast_to(base.hi + margin, (num_steps, len(base.hi))).copy()
    return Interval(lo, hi)


def _tube_bounds(ed, tube: Interval, W: Interval, r_cols, rdot_cols, AB) -> dict:
    """Interval Jacobian, Hessian and vector field of F over tube x W x R, for K steps."""
    n, d = ed.n, ed.d
    num = tube.lo.shape[0]
    t_cols = [tube[:, i] for i in range(n)]
    w_cols = [W[j] for j in range(d)]
    args = (*t_cols, *w_cols, *r_cols, *rdot_cols)
    p = n + d
    if ed.jacobian_hessian_bounds is not None:
        J_lo, J_hi, H_lo, H_hi = (_steps_first(b, num) for b in ed.jacobian_hessian_bounds(*args))
    else:
        J_lo, J_hi = _stack(ed.jac_ew_interval(*args), num)
        Hn = ed.hessian_interval(*args)
        H_lo = np.empty((num, n, p, p))
        H_hi = np.empty((num, n, p, p))
        for a in range(n):
            H_lo[:, a], H_hi[:, a] = _stack(Hn[a], num)
    F_nat = _columns(ed.f_natural_interval(*t_cols, *w_cols, *r_cols, *rdot_cols), num)
    F_lo, F_hi = F_nat.lo, F_nat.hi
    out = {}
    for q, g in enumerate(ed.guards):
        grad = _columns(g.grad_interval(*t_cols, *w_cols, *r_cols, *rdot_cols), num)
        out[f"g{q}_lo"], out[f"g{q}_hi"] = grad.lo, grad.hi
        out[f"g{q}_H_lo"], out[f"g{q}_H_hi"] = _stack(
            g.hess_interval(*t_cols, *w_cols, *r_cols, *rdot_cols), num
        )
    return out | {
        "JA_lo": np.nextafter(J_lo - AB, -np.inf),
        "JA_hi": np.nextafter(J_hi - AB, np.inf),
        "H_lo": H_lo,
        "H_hi": H_hi,
        "F_lo": F_lo,
        "F_hi": F_hi,
    }


def _propagate(
    ed,
    tube,
    e_init,
    W,
    r_cols,
    rdot_cols,
    drift,
    A,
    B,
    Phi,
    Phi_err,
    input_maps,
    vary,
    within_step,
    h,
    num_steps,
    max_refinements=40,
    tube_given=False,
    predict=False,
    tube_margin=0.25,
    remainder=None,
    lookahead=1,
    linear_in_time=None,
    remainder_lookahead=1,
):
    n, d = ed.n, ed.d
    p = n + d
    AB = np.concatenate([A, B], axis=2)
    zc = [Interval(np.zeros(num_steps))] * n
    J0_lo, J0_hi = _stack(
        ed.jac_ew0_interval(*zc, *[Interval(0.0)] * d, *r_cols, *rdot_cols), num_steps
    )
    J0_lo, J0_hi = np.nextafter(J0_lo - AB, -np.inf), np.nextafter(J0_hi - AB, np.inf)
    tube = Interval(tube.lo.copy(), tube.hi.copy())
    if tube_given:
        tb = _tube_bounds(ed, tube, W, r_cols, rdot_cols, AB)
    else:  # only step 0's tube is known; the others are guessed on the way
        tb = _tube_bounds(
            ed,
            tube[0:1],
            W,
            [col[0:1] for col in r_cols],
            [col[0:1] for col in rdot_cols],
            AB[0:1],
        )
        tb = {key: np.repeat(value, num_steps, axis=0) for key, value in tb.items()}
    failed = np.zeros(num_steps, dtype=bool)
    refined = np.zeros(num_steps, dtype=int)
    guard_slack = np.full(num_steps, np.inf)
    guard_data = []
    rho_mid = [np.broadcast_to(np.asarray(col.mid), (num_steps,)) for col in (*r_cols, *rdot_cols)]
    for g in ed.guards:
        g0 = Interval.lift(g.value_interval(*zc, *[Interval(0.0)] * d, *r_cols, *rdot_cols))
        g0 = Interval(np.broadcast_to(g0.lo, (num_steps,)), np.broadcast_to(g0.hi, (num_steps,)))
        gp = g.grad_point(*[np.zeros(num_steps)] * p, *rho_mid)
        gp = np.stack([np.broadcast_to(np.asarray(v, dtype=float), (num_steps,)) for v in gp], 1)
        gr = _columns(g.grad_interval(*zc, *[Interval(0.0)] * d, *r_cols, *rdot_cols), num_steps)
        gr_lo, gr_hi = gr.lo, gr.hi
        guard_data.append(
            (g, g0, gp, np.nextafter(gr_lo - gp, -np.inf), np.nextafter(gr_hi - gp, np.inf))
        )

    pieces = input_maps.shape[1]
    sub = h / pieces
    n_gen = n + num_steps * (pieces * (d + n) + n)
    c = e_init[0].copy()
    m0 = e_init[1].shape[1]
    n_gen += m0 - n
    G = np.zeros((n, n_gen))
    G[:, :m0] = e_init[1]
    used = m0
    interval_lo = np.empty((num_steps, n))
    interval_hi = np.empty((num_steps, n))
    points_lo = np.empty((num_steps + 1, n))
    points_hi = np.empty((num_steps + 1, n))
    picard_lo = np.empty((num_steps, n))
    picard_hi = np.empty((num_steps, n))
    hw = np.abs(G[:, :used]).sum(axis=1)
    points_lo[0], points_hi[0] = np.nextafter(c - hw, -np.inf), np.nextafter(c + hw, np.inf)
    # the disturbance's generators, per step: sub * maps_q B diag(gamma) for each piece q
    dist_gen = sub * np.einsum("kqij,kjl->kiql", input_maps, B * W.hi[None, None, :])
    dist_gen = dist_gen.reshape(num_steps, n, pieces * d)
    abs_maps = np.abs(input_maps).sum(axis=1)  # (K, n, n)
    timed = linear_in_time is not None and not predict
    batched = remainder_lookahead > 1 and hasattr(remainder, "steps")
    batch = None  # the remainder bounds of a batch of steps over their predicted sets
    if timed:
        A1, C, C_err, AB_time = linear_in_time
        absA1 = np.abs(A1)
        U_step = within_step[1]

    def _refresh_steps(i, j):
        """Re-evaluates the interval bounds of steps i..j-1 over their (changed) tubes."""
        some = _tube_bounds(
            ed,
            tube[i:j],
            W,
            [col[i:j] for col in r_cols],
            [col[i:j] for col in rdot_cols],
            AB[i:j],
        )
        for key, value in some.items():
            tb[key][i:j] = value
        evaluations[0] += 1

    def _refresh_step(i):
        _refresh_steps(i, i + 1)

    Fi = Interval(tb["F_lo"][0], tb["F_hi"][0])
    evaluations = [1]  # of the bounds over tubes (the costly part of growing them)
    guessed_until = 1  # steps before it have their tubes
    for i in range(num_steps):
        Zbox = Interval(points_lo[i], points_hi[i])
        if i >= guessed_until and not tube_given:
            # Guess: the box moved by the last rate bound, grown; for the ``lookahead - 1``
            # steps after, the box extrapolated by its last change. One evaluation for all.
            guessed_until = min(num_steps, i + lookahead)
            move = Interval(np.minimum(0.0, h * Fi.lo), np.maximum(0.0, h * Fi.hi))
            d_lo, d_hi = points_lo[i] - points_lo[i - 1], points_hi[i] - points_hi[i - 1]
            for j in range(i, guessed_until):
                ahead_lo, ahead_hi = Zbox.lo + (j - i) * d_lo, Zbox.hi + (j - i) * d_hi
                ahead = Interval(np.minimum(ahead_lo, ahead_hi), np.maximum(ahead_lo, ahead_hi))
                guess = (ahead + move).hull(0.0)
                tube.lo[j] = guess.lo - tube_margin * guess.rad - 1e-9
                tube.hi[j] = guess.hi + tube_margin * guess.rad + 1e-9
            _refresh_steps(i, guessed_until)
        for _attempt in range(max_refinements):
            Fi = Interval(tb["F_lo"][i], tb["F_hi"][i])
            picard = Zbox + Interval(np.minimum(0.0, h * Fi.lo), np.maximum(0.0, h * Fi.hi))
            picard = Interval(np.nextafter(picard.lo, -np.inf), np.nextafter(picard.hi, np.inf))
            if np.all(picard.subset_of(tube[i])):
                break
            if predict:  # prediction pass: record the failure, carry on unvalidated
                failed[i] = True
                break
            # Grow this step's tube around the Picard image and re-evaluate the bounds. The
            # later steps of a guessed window were extrapolated alike and tend to fall short
            # alike: they grow by the same amounts and are re-evaluated in the same call.
            grown = picard.hull(0.0)
            new_lo = np.minimum(tube.lo[i], grown.lo - tube_margin * grown.rad - 1e-9)
            new_hi = np.maximum(tube.hi[i], grown.hi + tube_margin * grown.rad + 1e-9)
            window = not tube_given and i + 1 < guessed_until
            if window:
                later = slice(i + 1, guessed_until)
                tube.lo[later] -= tube.lo[i] - new_lo
                tube.hi[later] += new_hi - tube.hi[i]
            tube.lo[i], tube.hi[i] = new_lo, new_hi
            if window:
                _refresh_steps(i, guessed_until)
            else:
                _refresh_step(i)
        else:
            failed[i] = True
            break
        picard_lo[i], picard_hi[i] = picard.lo, picard.hi
        refined[i] = _attempt
        # Remainder l = drift + (J - [A B]) (P x W), with P the tightened enclosure.
        region = picard.hull(0.0)
        vec = Interval(np.concatenate([region.lo, W.lo]), np.concatenate([region.hi, W.hi]))
        # Lagrange form: F = F(0) + J(0, rho) z + z' H(xi) z / 2, z = (e, w).
        zz = _outer_interval(vec)
        quad = Interval(tb["H_lo"][i], tb["H_hi"][i]) * zz[None]
        quad_lo = quad.lo.sum(axis=(1, 2))
        quad_hi = quad.hi.sum(axis=(1, 2))
        slack = p * p * 2 * _U * np.maximum(np.abs(quad_lo), np.abs(quad_hi))
        half_quad = Interval(0.5 * (quad_lo - slack) - 1e-300, 0.5 * (quad_hi + slack) + 1e-300)
        rem_mean = drift[i] + interval_matvec(tb["JA_lo"][i], tb["JA_hi"][i], vec)
        lagrange_linear = drift[i] + interval_matvec(J0_lo[i], J0_hi[i], vec)
        rem = (lagrange_linear + half_quad).intersect(rem_mean)
        shape = None
        # Rigorous pass: the set over the step as a zonotope (its motion e^{A s} kept
        # correlated, ``_step_set``), which needs a bound on v = B w + l over the step; each
        # remainder bound over that set gives a tighter set for the next (every one valid).
        # The Taylor models (the costly bound) only on the last: on the drone's "x+0.6" at 10 %
        # the outlet came within 1 % of Taylor models on both passes.
        passes = 0 if predict else _STEP_SET_PASSES
        for set_pass in range(passes):
            if set_pass == 0:
                step_c, step_G, box_0, hU = _step_set(
                    c, G[:, :used], Phi[i], Phi_err[i], within_step, i, h
                )
                if batch is not None and i < batch["until"]:  # the batch's coordinates
                    basis = _shape_basis(step_c, step_G, n, batch["T"])
                else:
                    batch = None
                    basis = _shape_basis(step_c, step_G, n)
            step_box = _step_box(box_0, hU, np.abs(B[i]) @ W.hi + rem.mag)
            shape = _shape_with_box(basis, step_box, W, n)
            quad_shape = _quadratic_in_shape_coordinates(tb["H_lo"][i], tb["H_hi"][i], shape)
            rem = rem.intersect(lagrange_linear + quad_shape)
            if remainder is not None and set_pass == passes - 1:
                if batched:
                    batch = _remainder_batch(
                        batch, remainder, i, shape, basis, AB, AB_time if timed else None,
                        min(num_steps, i + remainder_lookahead),
                    )  # fmt: skip
                if batch is not None:
                    model_bound = batch["bounds"][i - batch["start"]]
                elif timed:
                    model_bound = remainder(i, shape, AB[i], AB_time[i])
                else:
                    model_bound = remainder(i, shape, AB[i])
                if timed:
                    # l = (t - t_mid) A1 e + l2: the model bounds l2; |(t - t_mid) A1 e| <=
                    # (h/2) |A1| |e| converts between the two bounds.
                    e_mag = region.mag
                    tv_mag = (0.5 * h) * (absA1[i] @ e_mag) * (1 + 4 * n * _U)
                    rem2 = drift[i] + model_bound
                    rem2 = rem2.intersect(_widened(rem, tv_mag))
                    rem = rem.intersect(_widened(rem2, tv_mag))
                else:
                    rem = rem.intersect(drift[i] + model_bound)
        step_hull = None
        if passes:
            # The set over the whole step with the last remainder bound (which holds along
            # every solution: they stay in the last pass's set), as a box. Tighter than the
            # Picard box where the vector field over the tube is large (stiff rate rows).
            v_mag = rem.mag
            if timed:
                # |int_0^s e^{A(s-u)} (u - h/2) A1 e(u) du| <= h U (h/4) |A1| |e|: as if
                # |l| <= |l2| + (h/4) |A1| |e| (half the bound on l itself)
                v_mag = np.minimum(v_mag, np.nextafter(rem2.mag + 0.5 * tv_mag, np.inf))
            final_box = _step_box(box_0, hU, np.abs(B[i]) @ W.hi + v_mag)
            m = step_G.shape[1]
            step_hw = (np.abs(step_G).sum(axis=1) + final_box) * (1 + (m + 4) * 2 * _U)
            step_hull = (
                np.nextafter(step_c - step_hw, -np.inf),
                np.nextafter(step_c + step_hw, np.inf),
            )
        if not (_SKIP_GUARDS or predict):
            guard_slack[i] = _prove_guards_on_step(
                ed,
                guard_data,
                tb,
                i,
                step_c,
                step_G,
                step_box,
                vec,
                W,
                picard.hull(0.0),
                r_cols,
                rdot_cols,
                shape,
            )
        # Propagate: e+ = Phi e + int_0^h e^{A(h-s)} (B w + l) ds. Time-varying: l = (s - h/2)
        # A1 e(s) + l2, whose first part is C e_k (exactly, on the zonotope) plus
        # N = int e^{A(h-s)} (s - h/2) A1 (e(s) - e^{As} e_k) ds, second order in h:
        # |N| <= U |A1| U (|A1| |e| h^4/16 + (|B| gamma + |l2|) h^3/8).
        Gu = G[:, :used]
        step_map, step_map_err, lrem, extra = Phi[i], Phi_err[i], rem, 0.0
        if timed:
            step_map = Phi[i] + C[i]
            step_map_err = Phi_err[i] + C_err[i] + 2 * _U * np.abs(step_map)
            lrem = rem2
            v2 = np.abs(B[i]) @ W.hi + rem2.mag
            inner = (h**4 / 16) * (absA1[i] @ e_mag) + (h**3 / 8) * v2
            extra = U_step[i] @ (absA1[i] @ (U_step[i] @ inner))
            extra = np.nextafter(extra * (1 + 8 * (n + 2) * _U), np.inf)
        cnew = step_map @ c + sub * (input_maps[i].sum(axis=0) @ lrem.mid)
        Gnew = step_map @ Gu
        absPhi = np.abs(step_map)
        v_step = np.abs(B[i]) @ W.hi + lrem.mag
        box = (
            step_map_err @ (np.abs(c) + np.abs(Gu).sum(axis=1))  # exponential truncation
            + (n + 3) * _U * 2 * (absPhi @ (np.abs(c) + np.abs(Gu).sum(axis=1)))  # rounding
            + h * vary[i] @ v_step  # variation of e^{As} on the step
            + (n + 3 + pieces) * _U * 2 * sub * (abs_maps[i] @ v_step)
            + extra
            + 1e-300
        )
        G[:, :used] = Gnew
        G[:, used : used + pieces * d] = dist_gen[i]
        used += pieces * d
        for q in range(pieces):
            G[:, used : used + n] = sub * input_maps[i, q] * lrem.rad[None, :]
            used += n
        G[:, used : used + n] = np.diag(box)
        used += n
        c = cnew
        hw = np.abs(G[:, :used]).sum(axis=1) * (1 + (used + 2) * _U)
        points_lo[i + 1] = np.nextafter(c - hw, -np.inf)
        points_hi[i + 1] = np.nextafter(c + hw, np.inf)
        # e(t) = e(t_{k+1}) - int_t^{t_{k+1}} F: in box(Z_{k+1}) - [0, h] F(T_k).
        back = Interval(points_lo[i + 1], points_hi[i + 1]) - Interval(
            np.minimum(0.0, h * Fi.lo), np.maximum(0.0, h * Fi.hi)
        )
        lo = np.maximum(picard.lo, np.nextafter(back.lo, -np.inf))
        hi = np.minimum(picard.hi, np.nextafter(back.hi, np.inf))
        if step_hull is not None:
            lo, hi = np.maximum(lo, step_hull[0]), np.minimum(hi, step_hull[1])
        if np.any(lo > hi):  # cannot happen for valid enclosures; fall back to Picard
            lo, hi = picard.lo, picard.hi
        interval_lo[i], interval_hi[i] = lo, hi
    return {
        "guard_slack": guard_slack,
        "refined": refined,
        "final_center": c,
        "final_generators": G[:, :used].copy(),
        "tube": tube,
        "failed": failed,
        "picard": Interval(picard_lo, picard_hi),
        "interval": Interval(interval_lo, interval_hi),
        "points": Interval(points_lo, points_hi),
        "final": Interval(points_lo[-1], points_hi[-1]),
        "num_generators": used,
        "tube_evaluations": evaluations[0],
    }
