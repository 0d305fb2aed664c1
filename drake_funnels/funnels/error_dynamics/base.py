"""The error dynamics ``e' = F(e, w, rho)`` of a closed loop about its reference, as the
funnel methods evaluate them: ``e = x - x_nom(r)`` the error from the nominal state, ``w`` the
disturbance, ``rho = (r, r')`` the reference and its rate."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass


class SaturationError(RuntimeError):
    """A min/max branch (e.g. a steering clip) could not be proved inactive over a step."""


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
    guards: list  # ``error_dynamics.symbolic.Guard`` records, see ``choose_branches``
    #: Optional: ``remainder_model(R)`` (R: the reference over each step, (K, k) Interval)
    #: returns ``rem(i, shape, AB)``, an enclosure of ``F(z, rho) - F(0, rho) - AB z`` over
    #: step i's set in the shape coordinates of ``interval.shape_coordinates`` (e.g.
    #: second-order Taylor models, ``IntervalTape.remainder_model``); intersected with the
    #: Hessian forms.
    remainder_model: Callable | None = None
    #: Optional: ``jacobian_hessian_bounds(*args)`` returns ``(J_lo, J_hi, H_lo, H_hi)`` as
    #: arrays (n, n + d, K) and (n, n + d, n + d, K), the same enclosures as
    #: ``jac_ew_interval`` and ``hessian_interval`` without building nested lists.
    jacobian_hessian_bounds: Callable | None = None
    #: Whether ``remainder_model(R, reference_in_time=(c, a, b))`` is supported: the
    #: reference over step i as ``c + a tau + [-b, b]`` (tau in [-1, 1]), and ``rem(i, shape,
    #: AB, AB_time)`` enclosing ``F - (AB + tau AB_time) z`` (the time-varying linearisation).
    remainder_in_time: bool = False
