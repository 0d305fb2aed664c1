"""Tracking controller for the kinematic bicycle: a PD-type law on position and heading.

The reference is a flat-output trajectory ``p_r(t) = (x_r, y_r)`` of the car's centre, read with
its first two derivatives: the controller input port "reference" holds
``(x_r, y_r, x_r', y_r', x_r'', y_r'')``. From it, by differential flatness,

    v_r = |p_r'|,  theta_r = atan2(y_r', x_r'),  omega_r = (x_r' y_r'' - y_r' x_r'') / |p_r'|^2.

The tracking errors are expressed in the car's own frame (Kanayama et al., 1990):

    (e_x, e_y) = R(theta)^T (p_r - p),   e_theta = theta_r - theta,

and the law is a proportional (position) plus derivative-like (heading, i.e. the direction of
motion) correction with feed-forward:

    v     = v_r cos(e_theta) + k_x e_x                        [m/s]
    omega = omega_r + v_r (k_y e_y + k_theta sin(e_theta))    [rad/s]
    zeta  = atan(L omega / v)                                 [rad]

so that the plant's yaw rate ``v tan(zeta) / L`` equals ``omega`` whenever the steering limit is
not reached. Linearised along a straight at speed ``v_r`` the error dynamics are

    e_x' = -k_x e_x,   e_y'' + v_r k_theta e_y' + v_r^2 k_y e_y = 0,

so the defaults (k_x = 8 1/s, k_y = 0.64 1/m^2, k_theta = 1.6 1/m at v_r = 10 m/s) put the
closed-loop poles at -8 (longitudinal) and a critically damped double pole at -8 (lateral and
heading). ``linearized_poles`` returns them for any gains.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.math import atan, atan2, cos, sin, sqrt
from pydrake.systems.framework import LeafSystem_
from pydrake.systems.scalar_conversion import TemplateSystem

from drake_funnels.systems.bicycle import BicycleParams


@dataclass(frozen=True)
class CarTrackingGains:
    """Gains of the tracking law (see the module docstring).

    Attributes:
        k_x: longitudinal position gain [1/s].
        k_y: lateral position gain [1/m^2] (multiplied by the reference speed).
        k_theta: heading gain [1/m] (multiplied by the reference speed).
    """

    k_x: float = 8.0
    k_y: float = 0.64
    k_theta: float = 1.6

    def __post_init__(self):
        for name in ("k_x", "k_y", "k_theta"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"CarTrackingGains.{name} must be positive, got {value!r}")

    def linearized_poles(self, speed: float = 10.0) -> np.ndarray:
        """Closed-loop poles of the error dynamics linearised along a straight at ``speed``."""
        lateral = np.roots([1.0, speed * self.k_theta, speed**2 * self.k_y])
        return np.concatenate([[-self.k_x], lateral])


@TemplateSystem.define("CarTrackingController_")
def CarTrackingController_(T):
    class Impl(LeafSystem_[T]):
        """Input ports "x" (3, plant state) and "reference" (6, flat outputs and two
        derivatives); output port "u" = (v, zeta)."""

        def _construct(
            self,
            gains: CarTrackingGains | None = None,
            bicycle: BicycleParams | None = None,
            converter=None,
        ):
            LeafSystem_[T].__init__(self, converter)
            self.gains = gains if gains is not None else CarTrackingGains()
            self.bicycle = bicycle if bicycle is not None else BicycleParams()
            self.DeclareVectorInputPort("x", 3)
            self.DeclareVectorInputPort("reference", 6)
            self.DeclareVectorOutputPort("u", 2, self.CalcControl)

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, other.gains, other.bicycle, converter=converter)

        def CalcControl(self, context, output):
            x, y, theta = self.get_input_port(0).Eval(context)
            px, py, vx, vy, ax, ay = self.get_input_port(1).Eval(context)
            g = self.gains
            speed_sq = vx * vx + vy * vy
            v_r = sqrt(speed_sq)
            theta_r = atan2(vy, vx)
            omega_r = (vx * ay - vy * ax) / speed_sq
            c, s = cos(theta), sin(theta)
            e_x = c * (px - x) + s * (py - y)
            e_y = -s * (px - x) + c * (py - y)
            e_theta = theta_r - theta
            v = v_r * cos(e_theta) + g.k_x * e_x
            omega = omega_r + v_r * (g.k_y * e_y + g.k_theta * sin(e_theta))
            zeta = atan(self.bicycle.length * omega / v)
            output.SetFromVector(np.array([v, zeta]))

    return Impl


CarTrackingController = CarTrackingController_[None]
