"""The error dynamics linearised on each step of the time grid (``linearise_steps``): the
reference enclosed over each step, ``F = A e + B w + l`` with ``A, B`` the Jacobians at
``(0, 0, rho(t_k + h/2))``, the drift ``F(0, 0, rho)`` enclosed over the step, the
exponentials and input maps of ``linear``, the remainder model where the error dynamics have
one, and the initial error set."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from drake_funnels.funnels.arithmetic.interval_arithmetic import Interval, interval_matvec
from drake_funnels.funnels.error_dynamics.base import ErrorDynamics
from drake_funnels.funnels.interval.config import UNIT_ROUNDOFF as _U
from drake_funnels.funnels.interval.config import IntervalFunnelConfig
from drake_funnels.funnels.interval.evaluation import columns, nested_bounds, point_stack
from drake_funnels.funnels.interval.linear import (
    expm_enclosure,
    input_maps,
    linearisation_in_time,
    within_step_bounds,
)
from drake_funnels.funnels.interval.reference import reference_in_time, rho_points
from drake_funnels.funnels.reference_enclosure import enclose_reference
from drake_funnels.funnels.sets import Parallelotope
from drake_funnels.primitives.base import MotionPrimitive


@dataclass(frozen=True)
class LinearInTime:
    """The time-varying linearisation ``A + (t - t_mid) A1`` of each step
    (``linear.linearisation_in_time``): ``A1`` (K, n, n), its first-order effect over the step
    ``C`` (K, n, n) with error bound ``C_err``, and ``AB_time = (h/2) [A1, 0]`` (K, n, n + d)."""

    A1: np.ndarray
    C: np.ndarray
    C_err: np.ndarray
    AB_time: np.ndarray


@dataclass(frozen=True)
class LinearisedSteps:
    """The error dynamics linearised on each of the K steps, and what propagating needs.

    Attributes:
        error_dynamics: the error dynamics F(e, w, rho).
        initial_center, initial_generators: the error set at t = 0, a zonotope (n,), (n, m).
        W: the disturbance box [-gamma, gamma], (d,).
        r_cols, rdot_cols: the reference and its rate over each step, one (K,) Interval per
            entry.
        drift: F(0, 0, rho) over each step, (K, n).
        A, B: d F / d e and d F / d w at (0, 0, rho(t_k + h/2)), (K, n, n) and (K, n, d).
        Phi, Phi_err: e^{A h} and its error bound, (K, n, n) each.
        input_maps, vary: how an input over a step enters the next error set
            (``linear.input_maps``), (K, pieces, n, n) and (K, n, n).
        within_step: ``linear.within_step_bounds`` (E, U), (K, n, n) each.
        step: the time step h [s].
        num_steps: K.
        remainder: the error dynamics' remainder model over the steps
            (``ErrorDynamics.remainder_model``), or None.
        in_time: the time-varying linearisation, or None (frozen ``A`` on each step).
    """

    error_dynamics: ErrorDynamics
    initial_center: np.ndarray
    initial_generators: np.ndarray
    W: Interval
    r_cols: list
    rdot_cols: list
    drift: Interval
    A: np.ndarray
    B: np.ndarray
    Phi: np.ndarray
    Phi_err: np.ndarray
    input_maps: np.ndarray
    vary: np.ndarray
    within_step: tuple
    step: float
    num_steps: int
    remainder: Callable | None = None
    in_time: LinearInTime | None = None


def linearise_steps(
    primitive: MotionPrimitive,
    ed: ErrorDynamics,
    times: np.ndarray,
    inlet: Parallelotope,
    gamma: np.ndarray,
    config: IntervalFunnelConfig,
) -> LinearisedSteps:
    """The error dynamics ``ed`` of ``primitive`` linearised on each step of the uniform grid
    ``times`` [s], from the error set of ``inlet`` at t = 0 under ``|w| <= gamma``."""
    k = ed.k
    h = config.step
    num_steps = len(times) - 1
    # Reference over each step: (r, r') = entries [0:k] and [rows: rows + k] of the stack.
    order = primitive.reference_derivative_order
    rows = primitive.reference_trajectory.rows()
    stack = enclose_reference(primitive.reference_trajectory, order + 1, times[:-1], times[1:])
    R = stack[:, :k]
    Rdot = stack[:, rows : rows + k]
    r_cols = [R[:, j] for j in range(k)]
    rdot_cols = [Rdot[:, j] for j in range(k)]
    A, B, drift = _linearise_at_midpoints(primitive, ed, times, R, Rdot)
    Phi, Phi_err = expm_enclosure(A, h, config.taylor_order)
    maps, vary = input_maps(A, h, config.input_pieces, config.taylor_order)
    within_step = within_step_bounds(A, h, config.taylor_order)
    W = Interval(-gamma, gamma)
    remainder, in_time = _remainder_model(primitive, ed, times, R, A, config)
    initial_center, initial_generators = _initial_error(primitive, ed, inlet)
    return LinearisedSteps(
        error_dynamics=ed,
        initial_center=initial_center,
        initial_generators=initial_generators,
        W=W,
        r_cols=r_cols,
        rdot_cols=rdot_cols,
        drift=drift,
        A=A,
        B=B,
        Phi=Phi,
        Phi_err=Phi_err,
        input_maps=maps,
        vary=vary,
        within_step=within_step,
        step=h,
        num_steps=num_steps,
        remainder=remainder,
        in_time=in_time,
    )


def _linearise_at_midpoints(primitive, ed: ErrorDynamics, times, R: Interval, Rdot: Interval):
    """``(A, B, drift)``: the Jacobians of F at (0, 0, rho_mid) of each step and the drift
    ``F(0, 0, rho)`` over the step (``R``, ``Rdot``: the reference and its rate over each
    step, (K, k)), by the mean-value form in rho about rho_mid."""
    n, d, k = ed.n, ed.d, ed.k
    num_steps = len(times) - 1
    rho_mid = rho_points(primitive, 0.5 * (times[:-1] + times[1:]), k)
    r_cols = [R[:, j] for j in range(k)]
    rdot_cols = [Rdot[:, j] for j in range(k)]
    zeros_e = [0.0] * n
    zeros_w = [0.0] * d
    rm_cols = [rho_mid[:, j] for j in range(2 * k)]
    J_mid = point_stack(ed.jac_ew_point(*zeros_e, *zeros_w, *rm_cols), num_steps)
    A, B = J_mid[:, :, :n], J_mid[:, :, n:]
    f0_mid = np.stack(
        [np.broadcast_to(v, (num_steps,)) for v in ed.f0_point(*zeros_e, *zeros_w, *rm_cols)],
        axis=1,
    )
    Jr_lo, Jr_hi = nested_bounds(
        ed.jac_rho0_interval(*[Interval(0.0)] * n, *[Interval(0.0)] * d, *r_cols, *rdot_cols),
        num_steps,
    )
    rho_box = Interval(
        np.concatenate([R.lo, Rdot.lo], axis=1), np.concatenate([R.hi, Rdot.hi], axis=1)
    )
    drift = interval_matvec(Jr_lo, Jr_hi, rho_box - rho_mid) + Interval(
        f0_mid - 4 * _U * np.abs(f0_mid), f0_mid + 4 * _U * np.abs(f0_mid)
    )
    return A, B, drift


def _remainder_model(primitive, ed: ErrorDynamics, times, R: Interval, A, config):
    """``(remainder, in_time)``: the error dynamics' remainder model over the steps (None
    without one) and the time-varying linearisation (None where ``config.time_varying`` is
    off or, when None, where the remainder model is not made in time)."""
    time_varying = config.time_varying
    supported = ed.remainder_model is not None and ed.remainder_in_time
    if time_varying and not supported:
        raise ValueError(
            "time_varying=True needs error dynamics with a remainder model in time "
            "(ErrorDynamics.remainder_in_time); these have none"
        )
    time_varying = supported if time_varying is None else time_varying
    if time_varying:
        in_time = LinearInTime(*linearisation_in_time(ed, primitive, times, A, config.taylor_order))
        in_ref = reference_in_time(primitive, times, ed.k)
        return ed.remainder_model(R, reference_in_time=in_ref), in_time
    if ed.remainder_model is not None:
        return ed.remainder_model(R), None
    return None, None


def _initial_error(primitive, ed: ErrorDynamics, inlet: Parallelotope):
    """The error set at t = 0, ``e(0) = x(0) - x_nom(0)``: the inlet zonotope shifted by the
    enclosed nominal start, as (centre, generators)."""
    k = ed.k
    order = primitive.reference_derivative_order
    R0 = enclose_reference(primitive.reference_trajectory, order, np.array([0.0]), np.array([0.0]))
    x0 = columns(ed.nominal_interval(*[R0[:, j] for j in range(k)]), 1)[0]
    z0 = inlet.as_zonotope()
    e_center = z0.center - x0.mid
    e_generators = np.hstack(
        [z0.generators, np.diag(x0.rad + 4 * _U * (np.abs(z0.center) + np.abs(x0.mid)) + 1e-300)]
    )
    return e_center, e_generators
