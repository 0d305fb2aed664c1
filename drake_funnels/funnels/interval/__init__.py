"""The interval-bound funnel method (``method="interval"``, the default).

Given a ``FunnelProblem`` (closed loop, nominal, disturbance box, inlet),
``compute_interval_funnel(problem, config)`` computes boxes that contain every state the closed
loop can reach over each time step. It prepares the problem's error dynamics once per closed
loop (lambdified SymPy derivatives, ``error_dynamics.symbolic``, or the interval tape,
``error_dynamics.tape``) and runs ``integrate_interval_funnel`` on them, in the problem's linear
error coordinates if it has some (``coordinates``).

Method (conservative linearisation, as in CORA / Althoff 2008, with validated steps). In error
coordinates ``e = x - x_nom(r)`` the closed loop reads ``e' = F(e, w, rho)``,
``rho = (r, r')``, with ``F(e, w, rho) = f(x_nom(r) + e, w, r) - (d x_nom / d r) r'``. On each
step ``[t_k, t_k + h]``:

1. ``rho`` is enclosed over the whole step by interval Horner evaluation of the reference
   polynomials (``funnels.reference_enclosure``), not sampled.
2. A *tube* box ``T_k`` (containing 0) is guessed; the a-priori enclosure is validated by the
   Picard test ``box(Z_k) + [0, h] F(T_k) subset of T_k`` (then every solution stays in
   ``T_k`` over the step), and tightened to ``P_k = box(Z_k) + [0, h] F(T_k)`` (``tube``).
3. ``F = A e + B w + l`` with ``A, B`` the Jacobians at ``(0, 0, rho(t_k + h/2))``
   (``linearisation``) and the Lagrange remainder ``l`` enclosed by the mean-value form
   ``F(0, 0, rho) + (J_{e,w}(hull(T_k, 0), W, R) - [A B]) (P_k x W)``, ``F(0,0,rho)`` itself
   by a mean-value form in ``rho``, intersected with the Lagrange form (interval Hessian,
   quadratic evaluated in the set's shape coordinates, ``shape``) and, where the error
   dynamics provide one (``ErrorDynamics.remainder_model``), with second-order Taylor models
   in those shape coordinates (``funnels/arithmetic/taylor_model.py``: only third-order terms
   go to intervals) (``remainder``). The shape coordinates are those of the set over the
   whole step, a zonotope that keeps the step's motion ``e^{A s} e_k`` correlated with
   ``e_k`` (``linear.step_set``: the interpolation ``(I + e^{A h})/2 + lambda (e^{A h} -
   I)/2``, its bend bounded analytically, plus ``B w + l`` as a box); its remainder bound
   then tightens the set (two passes, Taylor models on the last).
4. The error set is a zonotope (``propagate``): the disturbance enters as exact generators
   ``h e^{A h/2} B diag(gamma)`` (or one set per piece of the step,
   ``IntervalFunnelConfig.input_pieces``); the remainder, the variation of ``e^{A s}`` over
   the step (its mean over the step, ``linear.variation_bound``: half the bound at the
   step's ends), the truncation of the exponential's Taylor series (bounded analytically,
   ``linear.expm_enclosure``) and the floating-point error of every matrix product (bounded
   by ``gamma_n |A||x|``) enter as boxes. No generator is ever dropped (naive reduction
   diverges on this system).
5. Time-varying linearisation (``IntervalFunnelConfig.time_varying``; where the remainder
   model supports it, the drone's): the linearisation is ``A + (t - t_mid) A1`` over the step,
   ``A1`` the Jacobian's secant along the reference. Its first-order effect
   ``C = int_0^h e^{A(h-s)} A1 (s - h/2) e^{As} ds`` (Van Loan's block exponential, enclosed,
   ``linear.linearisation_in_time``) acts on the zonotope exactly (``e_{k+1} = (e^{Ah} + C)
   e_k + ...``); the remainder model is made in the step's normalised time ``tau`` (the
   reference as ``c + a tau + [-b, b]``, ``reference.reference_in_time``), so that the
   reference's first-order variation, ``(J(rho(t)) - J(rho_mid)) z``, which the frozen
   linearisation boxes although it integrates to nearly zero over the step, cancels; what is
   left of it, ``int e^{A(h-s)} (s - h/2) A1 (e(s) - e^{As} e_k) ds``, is second order in h
   and bounded as a box. On the drone's sharpest turn this halves the remainder bound.
6. The set over the whole step is ``P_k`` intersected with ``box(Z_{k+1}) - [0, h] F(T_k)``
   and with the box of the step set of 3 (with the last remainder bound): where the vector
   field over the tube is large (a stiff loop's rate rows), ``h F(T_k)`` is wide and the step
   set much tighter. The state box is ``x_nom(R_k) + that``, outward rounded (``engine``).

Non-smooth pieces (``min``/``max``, e.g. a steering clip) are proved inactive over each tube
by interval arithmetic (``guards``), and the smooth branch is used; if a branch cannot be
decided the method raises ``SaturationError``.

What is rigorous: every enclosure above, with IEEE-754 outward rounding for ``+ - * /
sqrt``, and libm's transcendental functions assumed accurate to 4 ulps
(``interval_arithmetic.LIBM_ULPS``). The result contains every solution of the closed loop's
ODE (its symbolic form extracted from the Diagram) for every measurable disturbance in the
box and every initial state in the inlet. What is not covered: the model itself (the ODE is the
Diagram's), and the floating-point evaluation of the Diagram by Drake's own integrators.
"""

from drake_funnels.funnels.error_dynamics.base import ErrorDynamics, SaturationError
from drake_funnels.funnels.error_dynamics.symbolic import prepare_error_dynamics
from drake_funnels.funnels.interval.compute import (
    compute_interval_funnel,
    interval_error_dynamics,
)
from drake_funnels.funnels.interval.config import (
    SOUNDNESS,
    FunnelBlowUpError,
    IntervalFunnelConfig,
)
from drake_funnels.funnels.interval.engine import integrate_interval_funnel
from drake_funnels.funnels.interval.guards import check_guards
from drake_funnels.funnels.interval.linear import expm_enclosure
from drake_funnels.funnels.interval.shape import (
    quadratic_in_shape_coordinates,
    shape_coordinates,
)

__all__ = [
    "SOUNDNESS",
    "ErrorDynamics",
    "FunnelBlowUpError",
    "IntervalFunnelConfig",
    "SaturationError",
    "check_guards",
    "compute_interval_funnel",
    "expm_enclosure",
    "integrate_interval_funnel",
    "interval_error_dynamics",
    "prepare_error_dynamics",
    "quadratic_in_shape_coordinates",
    "shape_coordinates",
]
