"""Geometric tracking controller for the quadrotor (Mellinger and Kumar, ICRA 2011), as a
scalar-templated LeafSystem.

Input "x" is the plant state (12, see ``drake_funnels.systems.quadrotor``). Input "reference"
holds the flat outputs ``sigma = (x, y, z, yaw)`` [m, rad] stacked with their first four time
derivatives, order-major (20 numbers: sigma, sigma', ..., sigma''''), exactly what a
``TrajectorySource(..., output_derivative_order=4)`` emits. Output "u" holds the four propeller
commands.

    F_des = -K_p e_p - K_v e_v + m (p_ref'' + g e3)          position PD + feed-forward [N]
    f     = F_des . z_B                                       thrust along the body z axis [N]
    R_des = attitude_from_thrust_and_yaw(F_des, yaw_ref)      z_B,des = F_des / |F_des|
    e_R   = vee(R_des' R - R' R_des) / 2
    e_w   = omega_B - R' R_des omega_ref
    M_B   = -K_R e_R - K_w e_w + omega_B x I omega_B - I (omega_B x R' R_des omega_ref
                                                      - R' R_des alpha_ref)

``omega_ref`` (from jerk, Mellinger and Kumar's ``h_omega``) and ``alpha_ref`` (from snap) are
the body rates and accelerations that differential flatness assigns to the reference
(``drake_funnels.systems.quadrotor.differential_flatness``). The moment's feed-forward and
gyroscopic terms are those of Lee, Leok and McClamroch (CDC 2010): on the reference (e_p = e_v
= 0, R = R_des, omega_B = omega_ref) the command equals the flatness inverse dynamics, so the
reference is tracked exactly with w = 0; off it, the attitude error dynamics are
``I e_w' = -K_R e_R - K_w e_w`` to first order. ``(f, M_B)`` go to the propellers through the
plant's inverse mixer. Only smooth functions (sqrt, sin, cos, division by quantities bounded
away from zero near hover) and no branches on the state: the system converts to AutoDiffXd and
Expression.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.systems.framework import BasicVector_, LeafSystem_
from pydrake.systems.scalar_conversion import TemplateSystem

from drake_funnels.systems.quadrotor import (
    NUM_INPUTS,
    NUM_STATES,
    QuadrotorParams,
    angular_velocity_in_child_from_rpy_dt,
    attitude_from_thrust_and_yaw,
    cross,
    differential_flatness,
    object_arithmetic_guard,
    rotation_matrix_from_rpy,
)

NUM_FLAT_OUTPUTS = 4
REFERENCE_DERIVATIVE_ORDER = 4
NUM_REFERENCE = NUM_FLAT_OUTPUTS * (REFERENCE_DERIVATIVE_ORDER + 1)


@dataclass(frozen=True)
class MellingerGains:
    """Gains as natural frequencies and damping ratios of the linearised error dynamics.

    ``K_p = m wp^2``, ``K_v = 2 zeta_p m wp`` (per axis), ``K_R = I wR^2``,
    ``K_w = 2 zeta_R I wR`` (diagonal of the inertia, per body axis), so every axis has the
    same error dynamics whatever the mass and inertia.

    Why these values: the funnels must stay narrow under the paper's disturbance box, and the
    interval method must be able to certify them. The body moment disturbance (0.025 N m on an
    inertia of 0.0015 kg m^2: 17 rad/s^2) dominates; a static attitude error ``0.025 / K_R``
    tilts the thrust and becomes a lateral acceleration of ``g * 0.025 / (I wR^2)``: 0.045
    m/s^2 with wR = 60 rad/s (0.18 m/s^2 with 30). The position loop wp = 5 rad/s then holds a
    static deviation of about (0.045 + 0.1) / wp^2 = 6 mm; the worst case under bang-bang
    disturbances at the box's corners is measured in ``tests/test_drone_tracking.py``.
    wR = 60 also keeps the attitude errors, and with them the linearisation remainder the
    funnels must bound, small: with the same method and step, the drone's composable library
    reaches four times the fraction of the paper's box that wR = 30 reaches
    (``drone.FUNNEL_DISTURBANCE_FRACTION``); stiffer attitude (90) certifies no more, softer
    position gains (1.5-3) less (docs/results.md, 'The drone's disturbance fraction').

    Attributes:
        position_frequency: wp [rad/s].
        position_damping: zeta_p [-].
        attitude_frequency: wR [rad/s].
        attitude_damping: zeta_R [-].
    """

    position_frequency: float = 5.0
    position_damping: float = 1.0
    attitude_frequency: float = 60.0
    attitude_damping: float = 1.0

    def __post_init__(self):
        for name in (
            "position_frequency",
            "position_damping",
            "attitude_frequency",
            "attitude_damping",
        ):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"MellingerGains.{name} must be positive, got {value!r}")

    def matrices(self, params: QuadrotorParams) -> tuple[np.ndarray, ...]:
        """``(K_p [N/m], K_v [N s/m], K_R [N m/rad], K_w [N m s/rad])`` as 3-vectors."""
        wp, zp = self.position_frequency, self.position_damping
        wR, zR = self.attitude_frequency, self.attitude_damping
        inertia = np.diag(params.inertia)
        m = params.mass
        return (
            np.full(3, m * wp**2),
            np.full(3, 2 * zp * m * wp),
            inertia * wR**2,
            inertia * 2 * zR * wR,
        )


def _vee_skew(A) -> np.ndarray:
    """``vee((A - A') / 2)`` for a 3x3 matrix."""
    return 0.5 * np.array([A[2, 1] - A[1, 2], A[0, 2] - A[2, 0], A[1, 0] - A[0, 1]])


@TemplateSystem.define("MellingerController_")
def MellingerController_(T):
    class Impl(LeafSystem_[T]):
        """Mellinger-Kumar tracking controller. Input ports "x" (12, plant state) and
        "reference" (20: flat outputs and four derivatives, order-major). Output port "u" (4
        propeller commands). See the module docstring."""

        def _construct(
            self,
            gains: MellingerGains | None = None,
            params: QuadrotorParams | None = None,
            converter=None,
        ):
            LeafSystem_[T].__init__(self, converter)
            self.gains = gains if gains is not None else MellingerGains()
            self.params = params if params is not None else QuadrotorParams()
            self._K = self.gains.matrices(self.params)
            self._inverse_mixer = self.params.inverse_mixer()
            self.DeclareVectorInputPort("x", NUM_STATES)
            self.DeclareVectorInputPort("reference", NUM_REFERENCE)
            self.DeclareVectorOutputPort("u", BasicVector_[T](NUM_INPUTS), self._calc_u)

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, other.gains, other.params, converter=converter)

        def _calc_u(self, context, output):
            x = self.get_input_port(0).Eval(context)
            reference = self.get_input_port(1).Eval(context)
            with object_arithmetic_guard(T):
                output.SetFromVector(self.command(x, reference))

        def command(self, x, reference) -> np.ndarray:
            """Propeller commands for plant state ``x`` and ``reference`` (any scalar)."""
            K_p, K_v, K_R, K_w = self._K
            m, g, inertia = self.params.mass, self.params.gravity, self.params.inertia
            flat = np.asarray(reference).reshape(REFERENCE_DERIVATIVE_ORDER + 1, NUM_FLAT_OUTPUTS)
            ref = differential_flatness(flat, self.params)
            p, rpy, v, rpy_dt = x[0:3], x[3:6], x[6:9], x[9:12]
            F_des = (
                -K_p * (p - ref.position)
                - K_v * (v - ref.velocity)
                + m * (ref.acceleration + np.array([0.0, 0.0, g]))
            )
            R = rotation_matrix_from_rpy(rpy, T)
            thrust = F_des.dot(R[:, 2])
            R_des = attitude_from_thrust_and_yaw(F_des, flat[0, 3])
            e_R = _vee_skew(R_des.T @ R)
            omega = angular_velocity_in_child_from_rpy_dt(rpy, rpy_dt, T)
            R_rel = R.T @ R_des
            omega_d = R_rel @ ref.omega_B
            alpha_d = R_rel @ ref.alpha_B
            moment = (
                -K_R * e_R
                - K_w * (omega - omega_d)
                + cross(omega, inertia @ omega)
                + inertia @ (alpha_d - cross(omega, omega_d))
            )
            return self._inverse_mixer @ np.concatenate([[thrust], moment])

    return Impl


MellingerController = MellingerController_[None]  # the float instantiation
__all__ = [
    "NUM_FLAT_OUTPUTS",
    "NUM_REFERENCE",
    "REFERENCE_DERIVATIVE_ORDER",
    "MellingerController",
    "MellingerController_",
    "MellingerGains",
]
