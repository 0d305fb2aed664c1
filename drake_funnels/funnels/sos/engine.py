"""The SOS method's driver: the shape P(t) along the nominal, one SDP per certificate sample
for the level rho(t), the output grid's boxes and the checks, assembled into a ``Funnel``."""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from drake_funnels.funnels.arithmetic.interval_arithmetic import Interval
from drake_funnels.funnels.funnel import Funnel
from drake_funnels.funnels.reference_enclosure import enclose_reference
from drake_funnels.funnels.sets import Box, Ellipsoid
from drake_funnels.funnels.sos.checks import between_samples_check, prove_guards, remainder_rate
from drake_funnels.funnels.sos.config import SosCertificateError, SosFunnelConfig
from drake_funnels.funnels.sos.error_dynamics import (
    SosErrorDynamics,
    columns,
    jacobians,
    reference_and_rate,
)
from drake_funnels.funnels.sos.program import SampleCertificate, SosProgramBuilder
from drake_funnels.funnels.sos.shape import integrate_shape, search_shape_weights, shape_rhs
from drake_funnels.funnels.validation import (
    check_funnel_problem,
    check_nominal_follows_reference,
)
from drake_funnels.primitives.base import MotionPrimitive
from drake_funnels.rollouts.disturbances import check_bound

SOUNDNESS = (
    "sos (not rigorous): time-varying quadratic Lyapunov funnel; the SOS condition is imposed "
    "only at certificate samples (rho interpolated exponentially between them), on the "
    "dynamics Taylor-truncated in the error (the Lagrange remainder is bounded by interval "
    "arithmetic and added to the rate), SDPs solved to a tolerance (each Gram matrix checked "
    "PSD beyond its coefficient residual after the solve); the box over an output interval is "
    "the hull of the ellipsoids' boxes at its two ends plus the nominal's enclosure (sampled); "
    "the exact dynamics are checked between samples on sampled boundary points only; min/max "
    "branches proved inactive by interval arithmetic."
)


def _inlet_shape(inlet, x_nom0: np.ndarray) -> tuple[np.ndarray, float]:
    """(P0, rho0) with {e : e'P0^-1 e <= rho0} containing inlet - x_nom(0)."""
    if isinstance(inlet, Box):
        n = inlet.dim
        if np.any(inlet.half_width <= 0):
            raise ValueError("the SOS method needs an inlet box with positive half widths")
        S, rho, center = np.diag(1.0 / (n * inlet.half_width**2)), 1.0, inlet.center
    elif isinstance(inlet, Ellipsoid):
        S, rho, center = inlet.S, inlet.rho, inlet.center
    else:
        raise TypeError(
            f"the SOS method needs a Box or Ellipsoid inlet, got {type(inlet).__name__}"
        )
    offset = center - x_nom0
    # ||e||_{S/rho} <= 1 + ||offset||_{S/rho} on the inlet (triangle inequality).
    rho0 = (1.0 + math.sqrt(offset @ S @ offset / rho)) ** 2
    return np.linalg.inv(S / rho), rho0


def _check_problem(primitive, ed, inlet, gamma, config, nominal_map) -> np.ndarray:
    """The output grid times [s], after the checks of the problem's sizes and settings."""
    if ed.taylor_order != config.taylor_order:
        raise ValueError("error_dynamics was prepared for another taylor_order")
    times = check_funnel_problem(primitive, ed.n, ed.d, ed.k, gamma, inlet.dim, config.step)
    if nominal_map is not None:
        check_nominal_follows_reference(primitive, nominal_map)
    if np.any(gamma <= 0):
        raise ValueError("the SOS method needs a disturbance bound with positive entries")
    num_steps, stride = len(times) - 1, config.certificate_stride
    if num_steps % stride:
        raise ValueError(f"{num_steps} steps are not a multiple of certificate_stride {stride}")
    return times


def _stage_jacobians(ed, primitive, times, step) -> tuple:
    """A3 (K, 3, n, n), B3 (K, 3, n, d) at the start, middle and end of each step of length
    ``step`` [s] between ``times`` (the RK4 stages of the shape ODE)."""
    t3 = np.stack([times[:-1], times[:-1] + step / 2, times[1:]], axis=1).ravel()
    A3, B3 = jacobians(ed, *reference_and_rate(primitive, t3))
    K = len(times) - 1
    return A3.reshape(K, 3, ed.n, ed.n), B3.reshape(K, 3, ed.n, ed.d)


def _shape(ed, primitive, times, ref, ref_rate, gamma, P0, rho0, config) -> tuple:
    """(P (K+1, n, n), P' (K+1, n, n), log-weights of W, shape objective): W searched on the
    certificate grid (or fixed by ``config``), then the shape ODE integrated on the output
    grid."""
    h, stride = config.step, config.certificate_stride
    A3, B3 = _stage_jacobians(ed, primitive, times, h)
    if config.search_shape:
        H = h * stride
        A3c, B3c = _stage_jacobians(ed, primitive, times[::stride], H)
        log_w, shape_objective = search_shape_weights(
            A3c, B3c, gamma, P0, rho0, H, A3c[:, 1], B3c[:, 1]
        )
    else:
        log_w = np.zeros(ed.n) if config.shape_weights is None else np.asarray(config.shape_weights)
        shape_objective = float("nan")
    weights = np.exp(log_w)
    P = integrate_shape(P0, A3, B3, gamma, weights, h)
    A0, B0 = jacobians(ed, ref, ref_rate)
    Pdot = np.stack([shape_rhs(P[i], A0[i], B0[i], gamma, weights) for i in range(len(times))])
    return P, Pdot, log_w, shape_objective


def _levels(ed, primitive, times, P, Pdot, rho0, ref, ref_rate, gamma, builder, config) -> tuple:
    """(rho (K+1,), rate (K,) [1/s], certificates): one SDP per certificate sample, forward;
    rho grows as ``rho(t_c) exp((sigma_c + remainder rate) (t - t_c))`` up to the next
    sample. Raises ``SosCertificateError`` where a sample misses the post-solve check."""
    k, stride = ed.k, config.certificate_stride
    num_steps = len(times) - 1
    samples = np.arange(0, num_steps, stride)
    enc = enclose_reference(
        primitive.reference_trajectory,
        primitive.reference_derivative_order + 1,
        times[samples],
        times[samples + stride],
    )
    rows = primitive.reference_trajectory.rows()
    R_enc, Rd_enc = enc[:, :k], enc[:, rows : rows + k]
    rho = np.empty(len(times))
    rate = np.empty(num_steps)
    rho[0] = rho0
    certificates = []
    for c, i in enumerate(samples):
        L = np.linalg.cholesky(P[i])
        taylor = builder.taylor(ref[i], ref_rate[i])
        sigma, lam_min, res, elapsed = builder.solve(taylor, L, Pdot[i], rho[i], gamma)
        rem = remainder_rate(ed, P[i], rho[i], gamma, R_enc[c], Rd_enc[c])
        cert = SampleCertificate(sigma, rem, lam_min, res, elapsed)
        if not cert.checked:
            raise SosCertificateError(
                f"post-solve check failed at t = {times[i]:.4f} s of {primitive.name!r}: "
                f"lambda_min(Q) + eps = {lam_min:.3e} < residual bound {res:.3e}"
            )
        certificates.append(cert)
        total = sigma + rem
        for j in range(i, i + stride):
            rho[j + 1] = rho[i] * math.exp(total * (times[j + 1] - times[i]))
            rate[j] = total
    return rho, rate, certificates


def _boxes(ed, primitive, times, P, rho) -> tuple:
    """(lo, hi (K, n), half widths (K, n) of the error box): the nominal enclosed over each
    output step plus the hull of the ellipsoids' boxes at both ends (sampled)."""
    num_steps = len(times) - 1
    enc_steps = enclose_reference(
        primitive.reference_trajectory, primitive.reference_derivative_order, times[:-1], times[1:]
    )
    xn_int = ed.nominal_interval(*[enc_steps[:, j] for j in range(ed.k)])
    xn_lo = np.stack([np.broadcast_to(Interval.lift(v).lo, (num_steps,)) for v in xn_int], 1)
    xn_hi = np.stack([np.broadcast_to(Interval.lift(v).hi, (num_steps,)) for v in xn_int], 1)
    half = np.sqrt(rho[:, None] * np.diagonal(P, axis1=1, axis2=2))
    step_half = np.maximum(half[:-1], half[1:])
    lo = np.nextafter(xn_lo - step_half, -np.inf)
    hi = np.nextafter(xn_hi + step_half, np.inf)
    return lo, hi, step_half


def _guard_slack(ed, primitive, times, P, rho, step_half, gamma) -> float:
    """The smallest slack of the min/max branches over every output step (``prove_guards``,
    with the reference enclosed over each step); inf without branches."""
    if not ed.guards:
        return float("inf")
    k, rows = ed.k, primitive.reference_trajectory.rows()
    full = enclose_reference(
        primitive.reference_trajectory,
        primitive.reference_derivative_order + 1,
        times[:-1],
        times[1:],
    )
    r_cols = [full[:, j] for j in range(k)]
    rdot_cols = [full[:, rows + j] for j in range(k)]
    return prove_guards(ed, P, rho, step_half, gamma, r_cols, rdot_cols)


def integrate_sos_funnel(
    primitive: MotionPrimitive,
    error_dynamics: SosErrorDynamics,
    inlet: Box | Ellipsoid,
    disturbance_bound,
    config: SosFunnelConfig | None = None,
    nominal_map: Callable[[list], list] | None = None,
) -> Funnel:
    """SOS funnel of ``primitive`` from ``inlet`` (state set at t = 0, primitive-local frame;
    an Ellipsoid, or a Box it circumscribes) under ``|w_j| <= disturbance_bound[j]``.

    ``error_dynamics`` comes from ``prepare_sos_error_dynamics`` with
    ``config.taylor_order``; ``nominal_map``, when given, is checked to follow the
    primitive's nominal. The outlet is the ellipsoid at the final time in state coordinates;
    ``funnel.arrays`` holds the shapes ``P`` (K+1, n, n), levels ``rho`` (K+1,) and
    per-sample certificate data.
    """
    config = config if config is not None else SosFunnelConfig()
    started = time.perf_counter()
    gamma = check_bound(disturbance_bound)
    ed = error_dynamics
    times = _check_problem(primitive, ed, inlet, gamma, config, nominal_map)
    ref, ref_rate = reference_and_rate(primitive, times)
    x_nom = np.stack(
        [
            np.broadcast_to(np.asarray(v, float), (len(times),))
            for v in ed.nominal_point(*columns(ref))
        ],
        axis=1,
    )
    P0, rho0 = _inlet_shape(inlet, x_nom[0])
    P, Pdot, log_w, shape_objective = _shape(
        ed, primitive, times, ref, ref_rate, gamma, P0, rho0, config
    )
    builder = SosProgramBuilder(ed, config)
    rho, rate, certificates = _levels(
        ed, primitive, times, P, Pdot, rho0, ref, ref_rate, gamma, builder, config
    )
    lo, hi, step_half = _boxes(ed, primitive, times, P, rho)
    guard_slack = _guard_slack(ed, primitive, times, P, rho, step_half, gamma)
    between = between_samples_check(ed, P, Pdot, rho, rate, ref, ref_rate, gamma, config)
    elapsed = time.perf_counter() - started
    samples = np.arange(0, len(times) - 1, config.certificate_stride)
    return Funnel(
        primitive=primitive.name,
        times=times,
        interval_lo=lo,
        interval_hi=hi,
        nominal=primitive.nominal_state(times),
        inlet=inlet,
        outlet=Ellipsoid(x_nom[-1], np.linalg.inv(P[-1]), rho[-1]),
        method="sos",
        soundness=SOUNDNESS,
        disturbance_bound=gamma,
        metadata={
            "step": config.step,
            "certificate_step": config.step * config.certificate_stride,
            "taylor_order": config.taylor_order,
            "solver": config.solver,
            "num_samples": len(samples),
            "compute_time_s": elapsed,
            "solve_time_s": sum(c.solve_time for c in certificates),
            "shape_log_weights": log_w.tolist(),
            "shape_objective": shape_objective,
            "basis_size": len(builder.basis),
            "gram_check_passed": all(c.checked for c in certificates),
            "smallest_gram_margin": min(
                c.gram_min_eigenvalue - c.residual_bound for c in certificates
            ),
            "largest_remainder_rate": max(c.remainder_rate for c in certificates),
            "between_samples": between,
            "guard_slack": guard_slack,
        },
        arrays={
            "P": P,
            "rho": rho,
            "sample_times": times[samples],
            "sigma": np.array([c.sigma for c in certificates]),
            "remainder_rate": np.array([c.remainder_rate for c in certificates]),
            "gram_min_eigenvalue": np.array([c.gram_min_eigenvalue for c in certificates]),
            "residual_bound": np.array([c.residual_bound for c in certificates]),
        },
    )
