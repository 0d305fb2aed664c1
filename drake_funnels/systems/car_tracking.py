"""Tracking controller for the kinematic bicycle: a PD-type law on position and heading.

The reference is a flat-output trajectory ``p_r(t) = (x_r, y_r)`` of the car's centre, read with
its first two derivatives: the controller input port "reference" holds
``(x_r, y_r, x_r', y_r', x_r'', y_r'')``. From it, by differential flatness,

    theta_r = atan2(y_r', x_r'),  omega_r = (x_r' y_r'' - y_r' x_r'') / |p_r'|^2.

The errors are taken in the road frame (x along the road), which is what the highway needs:
the speed makes the *forward* velocity track the reference with a proportional correction, and
the yaw rate is a PD law on the lateral position and the heading:

    v     = (x_r' + k_x (x_r - x)) / cos(theta)                        [m/s]
    omega = omega_r + k_y (y_r - y) + k_theta sin(theta_r - theta)     [rad/s]
    zeta  = atan(L omega / v)                                          [rad]

so ``x' = x_r' + k_x (x_r - x) + w_x`` exactly (the longitudinal error is linear and
decoupled), and the plant's yaw rate ``v tan(zeta) / L`` equals ``omega`` whenever the steering
limit is not reached. Linearised along a straight at forward speed ``v_r`` the error dynamics are

    e_x' = -k_x e_x,   e_y'' + k_theta e_y' + v_r k_y e_y = 0.

The defaults (k_x = 6 1/s, k_y = 6.4 1/(m s), k_theta = 12.8 1/s) put the poles at -6
(longitudinal) and -6.4 +- 4.8j (lateral/heading: natural frequency 8 rad/s, damping 0.8) at
v_r = 10 m/s; ``linearized_poles`` returns them for any gains. At 8 rad/s the interval
library composes, the steering clip (pi/3) is proved inactive and the lane fit stays under half
a lane (docs/results.md, 'The car's funnels').
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.math import atan, atan2, cos, sin
from pydrake.systems.framework import LeafSystem_
from pydrake.systems.scalar_conversion import TemplateSystem

from drake_funnels.systems.bicycle import BicycleParams


@dataclass(frozen=True)
class CarTrackingGains:
    """Gains of the tracking law (see the module docstring).

    Attributes:
        k_x: longitudinal position gain [1/s].
        k_y: lateral position gain [1/(m s)].
        k_theta: heading gain [1/s].
    """

    k_x: float = 6.0
    k_y: float = 6.4
    k_theta: float = 12.8

    def __post_init__(self):
        for name in ("k_x", "k_y", "k_theta"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"CarTrackingGains.{name} must be positive, got {value!r}")

    def linearized_poles(self, speed: float = 10.0) -> np.ndarray:
        """Closed-loop poles of the error dynamics linearised along a straight at ``speed``."""
        lateral = np.roots([1.0, self.k_theta, speed * self.k_y])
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
            theta_r = atan2(vy, vx)
            omega_r = (vx * ay - vy * ax) / (vx * vx + vy * vy)
            v = (vx + g.k_x * (px - x)) / cos(theta)
            omega = omega_r + g.k_y * (py - y) + g.k_theta * sin(theta_r - theta)
            zeta = atan(self.bicycle.length * omega / v)
            output.SetFromVector(np.array([v, zeta]))

    return Impl


CarTrackingController = CarTrackingController_[None]
