"""The drone's seven forward primitives (paper Sec. VI-B, Fig. 4b), by differential flatness.

The flat outputs ``sigma = (x, y, z, yaw)`` in the primitive-local frame (origin at the nominal
start, world axes, z up; the drone flies along +y, so +x is to its right) are

    x(t) = lateral_offset * s(t / duration),   y(t) = forward_speed * t,
    z(t) = 0,                                   yaw(t) = yaw,
    s(u) = 126 u^5 - 420 u^6 + 540 u^7 - 315 u^8 + 70 u^9,

the degree-9 smoothstep whose first four derivatives vanish at u = 0 and u = 1. Every primitive
therefore starts and ends with velocity ``(0, forward_speed, 0)``, zero acceleration, jerk and
snap, level attitude (thrust along +z), zero body rates and accelerations, fixed yaw and
constant altitude: the end state of each equals the start state of every other up to a
translation, so all 49 ordered pairs compose. Snap continuity matters because the controller
feeds the snap forward (body angular acceleration).

Names: ``"x-0.6", "x-0.4", "x-0.2", "x+0.0", "x+0.2", "x+0.4", "x+0.6"`` (lateral end offset in
metres). The reference is the exact polynomial; the nominal state (12) and propeller commands
(4) follow from ``drake_funnels.systems.quadrotor.differential_flatness`` at ``samples`` knots,
stored as a cubic Hermite spline with the exact state derivative at the knots (state) and a
cubic spline with continuous second derivatives (input).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.math import RollPitchYaw, RotationMatrix
from pydrake.polynomial import Polynomial
from pydrake.trajectories import PiecewisePolynomial

from drake_funnels.checks import check_int, check_positive, check_real_values, is_real
from drake_funnels.primitives.base import MotionPrimitive, PrimitiveLibrary
from drake_funnels.systems.mellinger import REFERENCE_DERIVATIVE_ORDER
from drake_funnels.systems.quadrotor import (
    QuadrotorParams,
    differential_flatness,
    rpy_ddt_from_angular_accel_in_child,
)

#: Coefficients of u^0..u^9 of the degree-9 smoothstep.
SMOOTHSTEP9 = np.array([0, 0, 0, 0, 0, 126, -420, 540, -315, 70], dtype=float)


@dataclass(frozen=True)
class DronePrimitiveConfig:
    """Shape of the drone's primitive library.

    Attributes:
        duration: duration of every primitive [s].
        forward_speed: constant velocity along +y [m/s].
        lateral_offsets: lateral end offsets along x [m]; a primitive's name is
            ``f"x{offset:+.1f}"`` (more decimals where the offset needs them,
            :func:`primitive_name`). The peak lateral acceleration is 9.37 times the offset
            [m/s^2] (5.6 m/s^2, 30 degrees of bank, at 0.6). The interval method certifies
            the default seven for 80 % of the paper's disturbance box, turns of at most
            0.24 m for the whole box (``drone.WHOLE_BOX_PRIMITIVES``,
            docs/results.md, 'The drone's disturbance fraction').
        yaw: fixed yaw [rad].
        samples: knots of the stored nominal state and input trajectories.
    """

    duration: float = 1.0
    forward_speed: float = 1.0
    lateral_offsets: tuple[float, ...] = (-0.6, -0.4, -0.2, 0.0, 0.2, 0.4, 0.6)
    yaw: float = 0.0
    samples: int = 201

    def __post_init__(self):
        for name in ("duration", "forward_speed"):
            check_positive(f"DronePrimitiveConfig.{name}", getattr(self, name))
        offsets = self.lateral_offsets
        if isinstance(offsets, str | bytes) or np.ndim(offsets) != 1 or not len(offsets):
            raise ValueError(
                "DronePrimitiveConfig.lateral_offsets must be a non-empty tuple of finite "
                f"numbers, got {offsets!r}"
            )
        labels = [f"lateral_offsets[{i}]" for i in range(len(offsets))]
        check_real_values("DronePrimitiveConfig.lateral_offsets", offsets, labels, " [m]")
        if not (is_real(self.yaw) and np.isfinite(self.yaw)):
            raise ValueError(f"DronePrimitiveConfig.yaw must be finite, got {self.yaw!r}")
        check_int("DronePrimitiveConfig.samples", self.samples, 4)


def primitive_name(lateral_offset: float) -> str:
    """``"x+0.2"``: the lateral end offset [m] with one decimal, or with as many more (up to
    three) as it needs (``"x+0.25"``); offsets that share a name are refused by
    ``PrimitiveLibrary``."""
    for decimals in (1, 2):
        if abs(round(lateral_offset, decimals) - lateral_offset) < 1e-9:
            break
    else:
        decimals = 3
    return f"x{lateral_offset:+.{decimals}f}"


def flat_output_trajectory(
    lateral_offset: float, config: DronePrimitiveConfig
) -> PiecewisePolynomial:
    """The exact flat outputs ``(x, y, z, yaw)`` on ``[0, duration]``: one polynomial segment."""
    T = config.duration
    x_coeffs = lateral_offset * SMOOTHSTEP9 / T ** np.arange(SMOOTHSTEP9.size)
    polys = np.array(
        [
            [Polynomial(x_coeffs)],
            [Polynomial(np.array([0.0, config.forward_speed]))],
            [Polynomial(0.0)],
            [Polynomial(config.yaw)],
        ]
    )
    return PiecewisePolynomial([polys], [0.0, T])


def _flat_derivatives(reference: PiecewisePolynomial, t: float) -> np.ndarray:
    derivs = [reference] + [reference.derivative(k) for k in range(1, 5)]
    return np.stack([np.asarray(d.value(t)).reshape(-1) for d in derivs])


def nominal_from_flat(flat: np.ndarray, params: QuadrotorParams):
    """Nominal state (12), its time derivative (12) and propeller commands (4) from the
    (5, 4) array of flat outputs and their derivatives (floats)."""
    nom = differential_flatness(flat, params)
    rpy = RollPitchYaw(RotationMatrix(nom.R_WB))
    rpy_dt = rpy.CalcRpyDtFromAngularVelocityInChild(nom.omega_B)
    rpy_ddt = rpy_ddt_from_angular_accel_in_child(rpy.vector(), rpy_dt, nom.alpha_B)
    state = np.concatenate([nom.position, rpy.vector(), nom.velocity, rpy_dt])
    state_dt = np.concatenate([nom.velocity, rpy_dt, nom.acceleration, rpy_ddt])
    u = params.inverse_mixer() @ np.concatenate([[nom.thrust], nom.moment_B])
    return state, state_dt, u


def forward_primitive(
    lateral_offset: float,
    config: DronePrimitiveConfig | None = None,
    params: QuadrotorParams | None = None,
) -> MotionPrimitive:
    """One primitive: 1 m along +y (by default) ending ``lateral_offset`` [m] along x."""
    config = config if config is not None else DronePrimitiveConfig()
    params = params if params is not None else QuadrotorParams()
    reference = flat_output_trajectory(lateral_offset, config)
    times = np.linspace(0.0, config.duration, config.samples)
    states, states_dt, inputs = zip(
        *(nominal_from_flat(_flat_derivatives(reference, t), params) for t in times),
        strict=True,
    )
    states = np.array(states).T
    state_trajectory = PiecewisePolynomial.CubicHermite(times, states, np.array(states_dt).T)
    input_trajectory = PiecewisePolynomial.CubicWithContinuousSecondDerivatives(
        times, np.array(inputs).T
    )
    return MotionPrimitive(
        name=primitive_name(lateral_offset),
        duration=config.duration,
        state_trajectory=state_trajectory,
        input_trajectory=input_trajectory,
        reference_trajectory=reference,
        reference_derivative_order=REFERENCE_DERIVATIVE_ORDER,
        end_displacement=states[:, -1] - states[:, 0],
    )


def drone_primitive_library(
    config: DronePrimitiveConfig | None = None, params: QuadrotorParams | None = None
) -> PrimitiveLibrary:
    """The seven forward primitives, in order of increasing lateral offset."""
    config = config if config is not None else DronePrimitiveConfig()
    return PrimitiveLibrary(
        [forward_primitive(dx, config, params) for dx in sorted(config.lateral_offsets)]
    )


__all__ = [
    "SMOOTHSTEP9",
    "DronePrimitiveConfig",
    "drone_primitive_library",
    "flat_output_trajectory",
    "forward_primitive",
    "nominal_from_flat",
    "primitive_name",
]
