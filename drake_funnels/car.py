"""The paper's highway car: kinematic bicycle + tracking controller + lane-change primitives.

    from drake_funnels import car
    library = car.primitive_library()            # "left", "keep", "right"
    diagram = car.closed_loop(library["left"])   # input port "w" (3), output port "x" (3)

States are in the primitive-local frame (origin at the primitive's nominal start, x along the
road, y to the left); see ``drake_funnels.systems.bicycle`` for the reference point.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydrake.systems.framework import Diagram

from drake_funnels.primitives.base import MotionPrimitive, PrimitiveLibrary
from drake_funnels.primitives.lane_change import LaneChangeConfig, lane_change_library
from drake_funnels.systems.bicycle import BicycleParams, BicyclePlant
from drake_funnels.systems.car_tracking import CarTrackingController, CarTrackingGains
from drake_funnels.systems.closed_loop import build_closed_loop

#: The paper's admissible disturbance box: |w_x| <= 0.5 m/s, |w_y| <= 1 m/s,
#: |w_theta| <= 0.25 rad/s.
DISTURBANCE_BOUND = np.array([0.5, 1.0, 0.25])


@dataclass(frozen=True)
class CarParams:
    """Everything that defines the car's closed loops."""

    bicycle: BicycleParams = field(default_factory=BicycleParams)
    gains: CarTrackingGains = field(default_factory=CarTrackingGains)
    primitives: LaneChangeConfig = field(default_factory=LaneChangeConfig)


def primitive_library(params: CarParams | None = None) -> PrimitiveLibrary:
    """The three lane-change primitives, indexable by "left", "keep", "right"."""
    params = params if params is not None else CarParams()
    return lane_change_library(params.primitives, wheelbase=params.bicycle.length)


def closed_loop(
    primitive: MotionPrimitive,
    params: CarParams | None = None,
    reference_as_input: bool = False,
) -> Diagram:
    """The bicycle tracking ``primitive``, as a Diagram.

    Ports: input "w" (w_x [m/s], w_y [m/s], w_theta [rad/s]; unconnected means zero), output
    "x" (x [m], y [m], theta [rad]) in the primitive-local frame. With
    ``reference_as_input=True`` the reference is not generated inside: the diagram exports the
    controller's reference input as port "r" (flat outputs and two derivatives), which makes it
    time-invariant; the funnel methods and the batched twin use this form.
    """
    params = params if params is not None else CarParams()
    return build_closed_loop(
        "car_closed_loop",
        BicyclePlant(params.bicycle),
        CarTrackingController(params.gains, params.bicycle),
        primitive,
        reference_as_input,
        plant_name="bicycle",
    )


def nominal_state_from_reference(r: list) -> list:
    """The nominal state (x, y, theta) as a function of the controller's reference
    (flat outputs and derivatives), in SymPy; used by the interval funnel method."""
    import sympy

    return [r[0], r[1], sympy.atan2(r[3], r[2])]
