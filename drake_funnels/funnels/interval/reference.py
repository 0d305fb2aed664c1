"""The reference ``rho = (r, r')`` of a primitive on the method's time grid: point values
(``rho_points``) and, over each step, the reference as ``c + a tau + [-b, b]`` in the step's
normalised time (``reference_in_time``, for the time-varying linearisation)."""

from __future__ import annotations

import numpy as np

from drake_funnels.funnels.interval.config import UNIT_ROUNDOFF as _U
from drake_funnels.funnels.reference_enclosure import enclose_reference
from drake_funnels.primitives.base import MotionPrimitive


def rho_points(primitive: MotionPrimitive, t: np.ndarray, k: int) -> np.ndarray:
    """``rho = (r, r')`` at times t (point values), (len(t), 2 k)."""
    order = primitive.reference_derivative_order
    rows = primitive.reference_trajectory.rows()
    stack = np.concatenate(
        [primitive.reference(t), _derivative_block(primitive, t, order + 1)], axis=1
    )
    return np.concatenate([stack[:, :k], stack[:, rows : rows + k]], axis=1)


def reference_in_time(primitive: MotionPrimitive, times: np.ndarray, k: int):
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
