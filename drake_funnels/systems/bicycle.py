"""Kinematic bicycle plant with an additive disturbance, as a scalar-templated LeafSystem.

Frame and reference point: the state ``(x, y, theta)`` is the pose of the car's *geometric
centre* in the road frame (x along the road, y to the left, theta counter-clockwise from +x),
the same point highway-env's vehicles use. The velocity of that point is idealised as lying
along the heading (the paper's kinematic bicycle; no slip angle), and the yaw rate is
``v tan(zeta) / L`` with ``L`` the vehicle length used as the wheelbase, as in the paper. The
footprint is the ``length x width`` rectangle centred on ``(x, y)`` and aligned with theta.

    x'     = v cos(theta) + w_x        [m/s]
    y'     = v sin(theta) + w_y        [m/s]
    theta' = v tan(zeta) / L + w_theta [rad/s]

``zeta`` is clipped to ``[-max_steering, max_steering]`` (highway-env's
``ControlledVehicle.MAX_STEERING_ANGLE``). The clip is written with ``min``/``max`` so it converts
to every scalar type; funnel methods must prove it inactive (a Taylor expansion through it is
undefined).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.math import cos, max, min, sin, tan
from pydrake.systems.framework import LeafSystem_
from pydrake.systems.scalar_conversion import TemplateSystem

# highway-env's vehicle dimensions (Vehicle.LENGTH, Vehicle.WIDTH) and steering limit
# (ControlledVehicle.MAX_STEERING_ANGLE); see tests/test_bicycle.py for the cross-check.
HIGHWAY_ENV_LENGTH = 5.0
HIGHWAY_ENV_WIDTH = 2.0
HIGHWAY_ENV_MAX_STEERING = np.pi / 3


@dataclass(frozen=True)
class BicycleParams:
    """Geometry of the car.

    Attributes:
        length: vehicle length, also the wheelbase of the kinematic model [m].
        width: vehicle width [m].
        max_steering: steering limit, in (0, pi/2) [rad].
    """

    length: float = HIGHWAY_ENV_LENGTH
    width: float = HIGHWAY_ENV_WIDTH
    max_steering: float = HIGHWAY_ENV_MAX_STEERING

    def __post_init__(self):
        for name in ("length", "width"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"BicycleParams.{name} must be positive, got {value!r}")
        if not (0 < self.max_steering < np.pi / 2):
            raise ValueError(
                f"BicycleParams.max_steering must lie in (0, pi/2) rad, got {self.max_steering!r}"
            )


@TemplateSystem.define("BicyclePlant_")
def BicyclePlant_(T):
    class Impl(LeafSystem_[T]):
        """Kinematic bicycle. Input ports "u" = (v, zeta), "w" = (w_x, w_y, w_theta), optional
        (unconnected means zero). Output port "x" = (x, y, theta)."""

        def _construct(self, params: BicycleParams | None = None, converter=None):
            LeafSystem_[T].__init__(self, converter)
            self.params = params if params is not None else BicycleParams()
            self.DeclareVectorInputPort("u", 2)
            self.DeclareVectorInputPort("w", 3)
            state_index = self.DeclareContinuousState(3)
            self.DeclareStateOutputPort("x", state_index)

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, other.params, converter=converter)

        def DoCalcTimeDerivatives(self, context, derivatives):
            _, _, theta = context.get_continuous_state_vector().CopyToVector()
            v, zeta = self.get_input_port(0).Eval(context)
            w_port = self.get_input_port(1)
            w = w_port.Eval(context) if w_port.HasValue(context) else np.zeros(3)
            limit = self.params.max_steering
            zeta = min(max(zeta, -limit), limit)
            xdot = np.array(
                [
                    v * cos(theta) + w[0],
                    v * sin(theta) + w[1],
                    v * tan(zeta) / self.params.length + w[2],
                ]
            )
            derivatives.get_mutable_vector().SetFromVector(xdot)

    return Impl


BicyclePlant = BicyclePlant_[None]  # the float instantiation
__all__ = ["BicycleParams", "BicyclePlant", "BicyclePlant_"]
