"""The SOS / Lyapunov funnel method (``method="sos"``): sampled in time, Taylor-truncated.

In error coordinates ``e = x - x_nom(t)`` (``x_nom`` from the primitive's reference through
``nominal_map``; state units m, m, rad for the car) the closed loop reads
``e' = F(e, w, rho(t))``, ``rho = (r, r')``. The funnel is the time-varying ellipsoid

    E(t) = {e : e' P(t)^-1 e <= rho(t)},   V(e, t) = e' S(t) e,  S = P^-1.

Shape (``shape``). ``P`` solves the closed loop's Lyapunov (ellipsoidal reachability)
differential equation along the nominal,
``P' = A P + P A' + sum_j (pi_j P + gamma_j^2 b_j b_j' / pi_j)`` with ``A, B = [b_j]`` the
Jacobians of ``F`` at ``e = w = 0`` and ``pi_j = sqrt(gamma_j^2 b_j' W b_j / tr(W P))`` (the
rate that minimises ``d tr(W P)/dt``). For the linearisation with ``rho = 1`` this is an exact
invariant; the diagonal weight ``W`` (the scaling of the shape) is searched (a batched grid
search in its log-weights, refined around the best) to minimise, over state dimensions, the
ratio between the ellipsoid's box and the linearisation's exact reachable box (support
functions through the state-transition matrices): that is what makes the boxes tight, ``rho``
only absorbs the nonlinearity.

Level (``program``, driven by ``engine``). At every certificate sample ``t_c`` (every
``certificate_stride`` output steps) one SDP (``MathematicalProgram``, ``AddSosConstraint``
with an explicit ``MonomialBasis``, Clarabel by default) finds the smallest rate
``sigma = rho'/rho`` such that, in normalised coordinates ``e = sqrt(rho) L y``
(``P = L L'``), ``w = diag(gamma) v``,

    sigma - V'(y, v)/rho - lambda(y) (1 - y'y) - sum_j mu_j (1 - v_j^2) - eps m'm   is SOS,

with ``V'`` built from the order-``taylor_order`` Taylor expansion of ``F`` in ``e``
(``pydrake.symbolic.TaylorExpand``) at ``rho(t_c)``; ``lambda`` free (degree 2), ``mu_j >= 0``
(the S-procedure for the disturbance box); ``rho`` is fixed at the sample, so the program is
linear. ``rho`` then grows as ``rho(t) = rho(t_c) exp(sigma_c (t - t_c))`` up to the next sample.
When ``F`` is affine in ``w`` with a ``B`` that does not depend on ``e`` (the car), ``w`` enters
the basis only linearly (13 monomials for 3 states); otherwise the full degree-2 basis in
``(y, v)`` is used with SOS multipliers ``mu_j(y, v)``.

Gaps closed, as far as they go (``checks``, and the post-solve check in ``program``):

* Taylor remainder: the Lagrange remainder of order ``taylor_order + 1`` is bounded by interval
  arithmetic over the ellipsoid's box and the reference enclosed over the certificate interval,
  and enters the rate as ``2 sqrt(delta' |S| delta / rho)`` (Cauchy-Schwarz on ``2 e'S delta``).
* SDP tolerance: after each solve the Gram matrix ``Q`` of the identity ``p = m'Qm`` is
  checked: with the coefficient residual ``r = p - m'Qm`` written as a symmetric matrix ``R``,
  ``lambda_min(Q) + eps >= ||R||_F`` proves ``p + eps m'm = m'(Q + eps I + R) m`` SOS
  (``mu_j`` clipped at 0 first). The check is in floating point (errors ~1e-15, not bounded).
  A sample whose Gram matrix misses it is solved again with 10x, then 100x the margin.
* Between samples: at every output grid time the exact (not Taylor) ``V'`` is evaluated on
  sampled boundary points and every disturbance corner and compared with the rate in use;
  ``metadata["between_samples"]`` records the smallest slack and the count of violations.
  This is a falsification check, not a proof.
* The steering clip (any min/max) is proved inactive over every output interval by interval
  arithmetic, with the error in the hull of the ellipsoids at both ends: mean-value forms
  over the ellipsoids (inside their boxes), and where those fall short
  ``interval.guards.check_guards`` (box splitting) over the box of the ellipsoids at both ends.

Gaps that remain (``soundness`` says so): the SOS condition holds only at the certificate
samples; ``rho`` between samples is an exponential interpolation; the box over an output
interval is the hull of the ellipsoids' boxes at both ends (plus the nominal's rigorous
enclosure over the interval), not an enclosure of the ellipsoids in between; the remainder
bound assumes the error at the sample lies in the ellipsoid's box.

Modules: ``config`` (settings, solvers, the error), ``error_dynamics`` (F and its
linearisation), ``shape``, ``program`` (one sample's SDP and its check), ``checks``,
``engine`` (``integrate_sos_funnel``), ``library`` (composable libraries).
"""

from drake_funnels.funnels.sos.compute import compute_sos_funnel, sos_error_dynamics
from drake_funnels.funnels.sos.config import SOLVERS, SosCertificateError, SosFunnelConfig
from drake_funnels.funnels.sos.engine import SOUNDNESS, integrate_sos_funnel
from drake_funnels.funnels.sos.error_dynamics import SosErrorDynamics, prepare_sos_error_dynamics
from drake_funnels.funnels.sos.library import compute_sos_library, enclosing_ellipsoid
from drake_funnels.funnels.sos.program import SampleCertificate, SosProgramBuilder
from drake_funnels.funnels.sos.shape import (
    expm_series,
    integrate_shape,
    linear_reachable_half_widths,
    search_shape_weights,
    shape_rhs,
)

__all__ = [
    "SOLVERS",
    "SOUNDNESS",
    "SampleCertificate",
    "SosCertificateError",
    "SosErrorDynamics",
    "SosFunnelConfig",
    "SosProgramBuilder",
    "compute_sos_funnel",
    "sos_error_dynamics",
    "compute_sos_library",
    "enclosing_ellipsoid",
    "expm_series",
    "integrate_sos_funnel",
    "integrate_shape",
    "linear_reachable_half_widths",
    "prepare_sos_error_dynamics",
    "search_shape_weights",
    "shape_rhs",
]
