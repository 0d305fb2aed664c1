"""Wiring shared by every closed loop: plant + tracking controller + the primitive's reference.

Conventions: the plant has ports "u", "w", "x"; the controller has "x", "reference", "u".
The Diagram exports "w" and "x"; with ``reference_as_input=True`` it also exports the
controller's reference as "r" instead of generating it with a ``TrajectorySource`` (which makes
it time-invariant: the form the funnel methods and the batched twin read).
"""

from __future__ import annotations

from pydrake.systems.framework import Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import TrajectorySource

from drake_funnels.primitives.base import MotionPrimitive


def build_closed_loop(
    name: str,
    plant: LeafSystem,
    controller: LeafSystem,
    primitive: MotionPrimitive,
    reference_as_input: bool = False,
    plant_name: str = "plant",
) -> Diagram:
    """Connects ``controller`` to ``plant`` around ``primitive``; see the module docstring."""
    if not isinstance(primitive, MotionPrimitive):
        raise TypeError(f"closed_loop expects a MotionPrimitive, got {type(primitive).__name__}")
    builder = DiagramBuilder()
    plant = builder.AddNamedSystem(plant_name, plant)
    controller = builder.AddNamedSystem("controller", controller)
    builder.Connect(plant.GetOutputPort("x"), controller.GetInputPort("x"))
    builder.Connect(controller.GetOutputPort("u"), plant.GetInputPort("u"))
    if reference_as_input:
        builder.ExportInput(controller.GetInputPort("reference"), "r")
    else:
        source = builder.AddNamedSystem(
            "reference",
            TrajectorySource(
                primitive.reference_trajectory,
                output_derivative_order=primitive.reference_derivative_order,
            ),
        )
        builder.Connect(source.get_output_port(), controller.GetInputPort("reference"))
    builder.ExportInput(plant.GetInputPort("w"), "w")
    builder.ExportOutput(plant.GetOutputPort("x"), "x")
    diagram = builder.Build()
    diagram.set_name(f"{name}[{primitive.name}]")
    return diagram
