"""Wiring shared by every closed loop: plant + tracking controller + the reference.

Conventions: the plant has ports "u", "w", "x"; the controller has "x", "reference", "u".
The Diagram exports "w" and "x"; without a reference trajectory it exports the controller's
reference as "r" instead of generating it with a ``TrajectorySource`` (which makes it
time-invariant: the form the funnel methods and the batched twin read).
"""

from __future__ import annotations

from pydrake.systems.framework import Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import TrajectorySource
from pydrake.trajectories import Trajectory


def build_closed_loop(
    name: str,
    plant: LeafSystem,
    controller: LeafSystem,
    reference: Trajectory | None = None,
    derivative_order: int = 0,
    plant_name: str = "plant",
) -> Diagram:
    """Connects ``controller`` to ``plant``, its reference input fed by ``reference`` and its
    first ``derivative_order`` derivatives (a ``TrajectorySource``), or exported as input port
    "r" when ``reference`` is None; see the module docstring."""
    if reference is not None and not isinstance(reference, Trajectory):
        raise TypeError(
            f"reference must be a pydrake Trajectory or None, got {type(reference).__name__}"
        )
    builder = DiagramBuilder()
    plant = builder.AddNamedSystem(plant_name, plant)
    controller = builder.AddNamedSystem("controller", controller)
    builder.Connect(plant.GetOutputPort("x"), controller.GetInputPort("x"))
    builder.Connect(controller.GetOutputPort("u"), plant.GetInputPort("u"))
    if reference is None:
        builder.ExportInput(controller.GetInputPort("reference"), "r")
    else:
        source = builder.AddNamedSystem(
            "reference", TrajectorySource(reference, output_derivative_order=derivative_order)
        )
        builder.Connect(source.get_output_port(), controller.GetInputPort("reference"))
    builder.ExportInput(plant.GetInputPort("w"), "w")
    builder.ExportOutput(plant.GetOutputPort("x"), "x")
    diagram = builder.Build()
    diagram.set_name(name)
    return diagram
