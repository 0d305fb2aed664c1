"""A funnel problem for your own closed loop: a Diagram with ports "w" and "x", a box, an inlet.

    from drake_funnels.funnels import from_diagram, interval
    problem = from_diagram.funnel_problem(diagram, disturbance=[0.2], inlet=inlet, duration=2.0)
    funnel = interval.compute_interval_funnel(problem)

The Diagram must convert to ``Expression`` (write its systems as ``TemplateSystem``s) and
be time-invariant, with input port ``"w"`` (the disturbance) and output port ``"x"`` (its
continuous state). The nominal is the undisturbed solution from the inlet's centre, simulated
with Drake's error-controlled integrator, or the trajectory you pass (a Drake ``Trajectory``
or samples ``(times, states)``), as a cubic Hermite spline whose slopes are the closed loop's
vector field. The funnel method encloses ``f(x_nom + e, w) - x_nom'`` rigorously, so the
nominal's own accuracy affects only how tight the funnel is, never whether it holds.
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.analysis import ResetIntegratorFromFlags, Simulator
from pydrake.systems.framework import Diagram, DiagramBuilder, System
from pydrake.systems.primitives import PassThrough
from pydrake.trajectories import PiecewisePolynomial, Trajectory

from drake_funnels.checks import check_positive
from drake_funnels.funnels.problem import FunnelProblem, as_disturbance_box, reference_is_nominal
from drake_funnels.funnels.sets import Box, Ellipsoid, Parallelotope
from drake_funnels.primitives.base import MotionPrimitive
from drake_funnels.systems.symbolic_dynamics import ClosedLoopDynamics

#: Sample spacing of a simulated nominal [s].
NOMINAL_SAMPLE_STEP = 1.0 / 128.0


def with_reference_port(closed_loop: System) -> Diagram:
    """``closed_loop`` with an extra input port ``"r"`` (the nominal state, read by nothing):
    the form the funnel methods take, where the nominal enters as the reference."""
    for port in ("w", "r"):
        if port == "w" and not closed_loop.HasInputPort("w"):
            raise ValueError(
                f"diagram {closed_loop.get_name()!r} has no input port 'w'; export the "
                "disturbance input as 'w' (builder.ExportInput(plant.GetInputPort('w'), 'w'))"
            )
        if port == "r" and closed_loop.HasInputPort("r"):
            raise ValueError(
                f"diagram {closed_loop.get_name()!r} already has an input port 'r'; a tracking "
                "closed loop with a reference input needs a FunnelProblem with its nominal_map "
                "(see drake_funnels.robots.car.funnel_problem)"
            )
    if not closed_loop.HasOutputPort("x"):
        raise ValueError(
            f"diagram {closed_loop.get_name()!r} has no output port 'x'; export the state as 'x'"
        )
    n = closed_loop.CreateDefaultContext().num_continuous_states()
    builder = DiagramBuilder()
    loop = builder.AddNamedSystem("closed_loop", closed_loop)
    nominal = builder.AddNamedSystem("nominal", PassThrough(n))
    builder.ExportInput(loop.GetInputPort("w"), "w")
    builder.ExportInput(nominal.get_input_port(), "r")
    builder.ExportOutput(loop.GetOutputPort("x"), "x")
    diagram = builder.Build()
    diagram.set_name(closed_loop.get_name() or "closed_loop")
    return diagram


def simulate_nominal(closed_loop: System, x0: np.ndarray, duration: float, accuracy=1e-10):
    """(times, states) of the undisturbed closed loop from ``x0`` over ``duration`` [s]
    (Drake's error-controlled RK3 at ``accuracy``, sampled every NOMINAL_SAMPLE_STEP)."""
    times = np.linspace(0.0, duration, max(2, int(np.ceil(duration / NOMINAL_SAMPLE_STEP)) + 1))
    simulator = Simulator(closed_loop)
    integrator = ResetIntegratorFromFlags(simulator, "runge_kutta3", NOMINAL_SAMPLE_STEP)
    integrator.set_target_accuracy(accuracy)
    context = simulator.get_mutable_context()
    closed_loop.GetInputPort("w").FixValue(context, np.zeros(closed_loop.GetInputPort("w").size()))
    context.SetContinuousState(x0)
    states = np.empty((times.size, x0.size))
    for k, t in enumerate(times):
        simulator.AdvanceTo(t)
        states[k] = context.get_continuous_state_vector().CopyToVector()
    return times, states


def nominal_spline(dynamics: ClosedLoopDynamics, times, states) -> PiecewisePolynomial:
    """The cubic Hermite spline through ``states`` at ``times`` with slopes ``f(x, 0)``."""
    times = np.asarray(times, dtype=float)
    states = np.asarray(states, dtype=float)
    n = dynamics.num_states
    if times.ndim != 1 or times.size < 2 or np.any(np.diff(times) <= 0):
        raise ValueError(f"nominal times must increase, with at least 2 samples, got {times!r}")
    if states.shape != (times.size, n):
        raise ValueError(
            f"nominal states must have shape ({times.size}, {n}) (times x states), got "
            f"{states.shape}"
        )
    if not np.all(np.isfinite(states)):
        raise ValueError("nominal states must be finite")
    f = dynamics.numpy_function()
    slopes = f(states, np.zeros((times.size, dynamics.num_disturbances)))
    return PiecewisePolynomial.CubicHermite(times, states.T, slopes.T)


def _inlet_set(inlet, x0) -> Box | Parallelotope | Ellipsoid:
    if isinstance(inlet, Box | Parallelotope | Ellipsoid):
        return inlet
    return Box.from_center(np.asarray(x0, dtype=float), np.asarray(inlet, dtype=float))


def _inlet_center(inlet) -> np.ndarray:
    if isinstance(inlet, Ellipsoid):
        return np.asarray(inlet.center, dtype=float)
    lo, hi = inlet.bounding_box()
    return 0.5 * (lo + hi)


def funnel_problem(
    closed_loop: System,
    disturbance,
    inlet,
    duration: float | None = None,
    nominal: Trajectory | tuple | None = None,
    x0=None,
    name: str = "nominal",
) -> FunnelProblem:
    """The funnel problem of a time-invariant closed loop (ports "w", "x"; module docstring).

    Args:
        closed_loop: the closed loop (a Diagram or one LeafSystem); it must convert to
            ``Expression``.
        disturbance: a ``DisturbanceBox`` or its half widths (one per entry of port "w").
        inlet: the initial-state set (Box, Parallelotope, Ellipsoid), or half widths of a box
            about ``x0``.
        duration: the funnel's horizon [s] (default: the nominal trajectory's end).
        nominal: the nominal state trajectory (a Drake ``Trajectory``, or ``(times, states)``
            samples); default: simulated without disturbance from the inlet's centre.
        x0: the nominal start when ``inlet`` is given as half widths.
        name: the funnel's name.
    """
    if not isinstance(closed_loop, System):
        raise TypeError(
            f"closed_loop must be a Drake System or Diagram, got {type(closed_loop).__name__}"
        )
    diagram = with_reference_port(closed_loop)
    dynamics = ClosedLoopDynamics.from_diagram(diagram)
    n = dynamics.num_states
    if not isinstance(inlet, Box | Parallelotope | Ellipsoid) and x0 is None:
        raise ValueError("inlet given as half widths needs x0, the nominal start state")
    inlet = _inlet_set(inlet, x0)
    if inlet.dim != n:
        raise ValueError(f"inlet has {inlet.dim} dimensions, the closed loop has {n} states")
    if nominal is None:
        if duration is None:
            raise ValueError("pass duration [s] (or a nominal trajectory)")
        duration = check_positive("duration", duration)
        trajectory = nominal_spline(
            dynamics, *simulate_nominal(closed_loop, _inlet_center(inlet), duration)
        )
    elif isinstance(nominal, Trajectory):
        if nominal.rows() != n or nominal.cols() != 1:
            raise ValueError(f"nominal trajectory must be {n}x1, got {nominal.rows()}x1")
        times = np.linspace(nominal.start_time(), nominal.end_time(), 257)
        samples = np.stack([nominal.value(t).ravel() for t in times])
        trajectory = nominal_spline(dynamics, times, samples)
    else:
        trajectory = nominal_spline(dynamics, *nominal)
    duration = trajectory.end_time() if duration is None else check_positive("duration", duration)
    start = trajectory.value(0.0).ravel()
    primitive = MotionPrimitive(
        name=name,
        duration=float(duration),
        state_trajectory=trajectory,
        input_trajectory=PiecewisePolynomial.ZeroOrderHold([0.0, duration], np.zeros((1, 2))),
        reference_trajectory=trajectory,
        reference_derivative_order=0,
        end_displacement=trajectory.value(duration).ravel() - start,
    )
    return FunnelProblem(
        closed_loop=diagram,
        primitive=primitive,
        nominal_map=reference_is_nominal,
        disturbance=as_disturbance_box(disturbance),
        inlet=inlet,
        prepared={"dynamics": dynamics},
    )
