"""The paper's drone: 12-state quadrotor + Mellinger-Kumar controller + seven forward primitives.

    from drake_funnels import drone
    library = drone.primitive_library()             # "x-0.6", ..., "x+0.0", ..., "x+0.6"
    diagram = drone.closed_loop(library["x+0.2"])   # input port "w" (6), output port "x" (12)

States are ``(p, rpy, p', rpy')`` in the primitive-local frame (origin at the primitive's
nominal start, world axes, z up, flight along +y); see ``drake_funnels.systems.quadrotor``.
The disturbance ``w`` is a linear acceleration [m/s^2] (world frame) and a body moment [N m]
(body frame); the paper's admissible box is :data:`DISTURBANCE_BOUND`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydrake.systems.analysis import ResetIntegratorFromFlags, Simulator
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, TrajectorySource
from pydrake.trajectories import PiecewisePolynomial, Trajectory

from drake_funnels.primitives.base import MotionPrimitive, PrimitiveLibrary
from drake_funnels.primitives.drone_primitives import DronePrimitiveConfig, drone_primitive_library
from drake_funnels.systems.closed_loop import build_closed_loop
from drake_funnels.systems.mellinger import MellingerController, MellingerGains
from drake_funnels.systems.quadrotor import (
    NUM_DISTURBANCES,
    NUM_STATES,
    QuadrotorParams,
    QuadrotorPlant,
)

#: The paper's admissible disturbance box (Sec. VI-B): |w[0:3]| <= 0.1 m/s^2 (linear
#: acceleration, world frame), |w[3:6]| <= 0.025 N m (body moment, body frame).
DISTURBANCE_BOUND = np.array([0.1, 0.1, 0.1, 0.025, 0.025, 0.025])

#: Largest integrator step in :func:`simulate` [s].
MAX_STEP = 0.01


@dataclass(frozen=True)
class DroneParams:
    """Everything that defines the drone's closed loops."""

    quadrotor: QuadrotorParams = field(default_factory=QuadrotorParams)
    gains: MellingerGains = field(default_factory=MellingerGains)
    primitives: DronePrimitiveConfig = field(default_factory=DronePrimitiveConfig)


def primitive_library(params: DroneParams | None = None) -> PrimitiveLibrary:
    """The seven forward primitives, in order of lateral offset."""
    params = params if params is not None else DroneParams()
    return drone_primitive_library(params.primitives, params.quadrotor)


def closed_loop(
    primitive: MotionPrimitive,
    params: DroneParams | None = None,
    reference_as_input: bool = False,
) -> Diagram:
    """The quadrotor tracking ``primitive`` with the Mellinger-Kumar controller, as a Diagram.

    Ports: input "w" (6; see the module docstring), output "x" (12) in the primitive-local
    frame. With ``reference_as_input=True`` the diagram exports the controller's reference
    input as port "r" (20: flat outputs (x, y, z, yaw) and four derivatives, order-major)
    instead of generating it, which makes it time-invariant; the funnel methods build
    ``f(x, w, r)`` from this form.
    """
    params = params if params is not None else DroneParams()
    return build_closed_loop(
        "drone_closed_loop",
        QuadrotorPlant(params.quadrotor),
        MellingerController(params.gains, params.quadrotor),
        primitive,
        reference_as_input,
        plant_name="quadrotor",
    )


def piecewise_constant_disturbance(
    breaks: np.ndarray, values: np.ndarray, bound: np.ndarray = DISTURBANCE_BOUND
) -> PiecewisePolynomial:
    """A zero-order-hold disturbance: ``values[:, k]`` (6) holds on ``[breaks[k], breaks[k+1])``.

    ``values`` has shape (6, len(breaks) - 1), inside the box ``|w| <= bound``.
    """
    breaks = np.asarray(breaks, dtype=float)
    values = np.asarray(values, dtype=float)
    if breaks.ndim != 1 or breaks.size < 2 or np.any(np.diff(breaks) <= 0):
        raise ValueError(f"breaks must be increasing with at least 2 entries, got {breaks!r}")
    if values.shape != (NUM_DISTURBANCES, breaks.size - 1):
        raise ValueError(
            f"values must have shape ({NUM_DISTURBANCES}, {breaks.size - 1}), got {values.shape}"
        )
    excess = np.abs(values) - np.asarray(bound)[:, None]
    if np.any(excess > 1e-12 * np.abs(values).max()):
        i, k = np.unravel_index(np.argmax(excess), excess.shape)
        raise ValueError(
            f"disturbance values[{i}, {k}] = {float(values[i, k])!r} exceeds {float(bound[i])!r}"
        )
    # ZeroOrderHold takes one sample per break; the last one is never used.
    return PiecewisePolynomial.ZeroOrderHold(breaks, np.hstack([values, values[:, -1:]]))


def simulate(
    primitive: MotionPrimitive,
    disturbance: Trajectory | np.ndarray | None = None,
    x0: np.ndarray | None = None,
    params: DroneParams | None = None,
    times: np.ndarray | None = None,
    accuracy: float = 1e-6,
) -> tuple[np.ndarray, np.ndarray]:
    """Simulate the closed loop over the primitive; returns ``(times, states)``, states (N, 12).

    ``disturbance`` is None (zero), a constant 6-vector, or a 6-row Trajectory of time.
    ``x0`` defaults to the nominal start. Integration: Drake's error-controlled
    ``RungeKutta3Integrator`` at target accuracy ``accuracy`` (steps <= MAX_STEP); ``times``
    (default 101 points on [0, duration]) are hit exactly.
    """
    times = np.linspace(0, primitive.duration, 101) if times is None else np.asarray(times)
    x0 = primitive.nominal_state(0.0) if x0 is None else np.asarray(x0, dtype=float)
    if x0.shape != (NUM_STATES,):
        raise ValueError(f"x0 must have shape ({NUM_STATES},), got {x0.shape}")
    builder = DiagramBuilder()
    loop = builder.AddSystem(closed_loop(primitive, params))
    if disturbance is None:
        disturbance = np.zeros(NUM_DISTURBANCES)
    if isinstance(disturbance, Trajectory):
        if disturbance.rows() != NUM_DISTURBANCES or disturbance.cols() != 1:
            raise ValueError(
                f"disturbance trajectory must be {NUM_DISTURBANCES}x1, got "
                f"{disturbance.rows()}x{disturbance.cols()}"
            )
        source = builder.AddSystem(TrajectorySource(disturbance))
    else:
        w = np.asarray(disturbance, dtype=float)
        if w.shape != (NUM_DISTURBANCES,):
            raise ValueError(f"disturbance must have shape ({NUM_DISTURBANCES},), got {w!r}")
        source = builder.AddSystem(ConstantVectorSource(w))
    builder.Connect(source.get_output_port(), loop.GetInputPort("w"))
    diagram = builder.Build()
    simulator = Simulator(diagram)
    integrator = ResetIntegratorFromFlags(simulator, "runge_kutta3", MAX_STEP)
    integrator.set_target_accuracy(accuracy)
    context = simulator.get_mutable_context()
    context.SetTime(times[0])
    context.SetContinuousState(x0)
    simulator.Initialize()
    output = loop.GetOutputPort("x")
    loop_context = loop.GetMyContextFromRoot(context)
    states = np.empty((times.size, NUM_STATES))
    for k, t in enumerate(times):
        simulator.AdvanceTo(t)
        states[k] = output.Eval(loop_context)
    return times, states


__all__ = [
    "DISTURBANCE_BOUND",
    "DroneParams",
    "closed_loop",
    "piecewise_constant_disturbance",
    "primitive_library",
    "simulate",
]
