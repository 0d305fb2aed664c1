"""The paper's drone: 12-state quadrotor + Mellinger-Kumar controller + seven forward primitives.

    from drake_funnels.robots import drone
    library = drone.primitive_library()             # "x-0.6", ..., "x+0.0", ..., "x+0.6"
    diagram = drone.closed_loop(library["x+0.2"])   # input port "w" (6), output port "x" (12)
    funnels = drone.funnel_library(workers=2)        # ~3 min, cached

States are ``(p, rpy, p', rpy')`` in the primitive-local frame (origin at the primitive's
nominal start, world axes, z up, flight along +y); see ``drake_funnels.systems.quadrotor``.
The disturbance ``w`` is a linear acceleration [m/s^2] (world frame) and a body moment [N m]
(body frame); the paper's admissible box is :data:`DISTURBANCE_BOX`.

Funnels: the interval method (``funnels.interval``) on the interval tape
(``funnels.error_dynamics.tape``), in power-of-two scaled error coordinates. Limitation: the
seven default primitives' funnels (turns up to 0.6 m) validate and compose only for
``FUNNEL_DISTURBANCE_FRACTION`` (80 %) of the paper's disturbance box; the whole box holds for
seven gentler turns, up to 0.24 m (:data:`WHOLE_BOX_PRIMITIVES`):

    params = drone.DroneParams(primitives=drone.WHOLE_BOX_PRIMITIVES)
    library = drone.funnel_library(params=params, disturbance_fraction=1.0)  # ~3 min, cached
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import sympy
from pydrake.systems.analysis import ResetIntegratorFromFlags, Simulator
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import (
    ConstantVectorSource,
    FirstOrderTaylorApproximation,
    TrajectorySource,
)
from pydrake.trajectories import PiecewisePolynomial, Trajectory
from scipy.linalg import matrix_balance

from drake_funnels.checks import check_positive
from drake_funnels.funnels import cache
from drake_funnels.funnels.interval import IntervalFunnelConfig, compute_interval_funnel
from drake_funnels.funnels.library import (
    FunnelLibrary,
    check_workers,
    compute_funnel_library,
    enclose_in_inlet_shape,
)
from drake_funnels.funnels.problem import DisturbanceBox, FunnelProblem
from drake_funnels.funnels.sets import Parallelotope
from drake_funnels.primitives.base import MotionPrimitive, PrimitiveLibrary, check_primitive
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
DISTURBANCE_BOX = DisturbanceBox(
    [0.1, 0.1, 0.1, 0.025, 0.025, 0.025],
    names=("a_x", "a_y", "a_z", "M_x", "M_y", "M_z"),
    units=("m/s^2", "m/s^2", "m/s^2", "N m", "N m", "N m"),
)

#: Largest integrator step in :func:`simulate` [s].
MAX_STEP = 0.01

#: Step of the batched twin when verifying the drone's funnels [s]. The attitude loop (wR =
#: 60 rad/s) is stiff for RK3 at the twin's default 1/256 s; at 1/1024 s the verifier's
#: error-controlled reruns agree within its 1e-4 (docs/soundness.md, 'The twin's step').
VERIFICATION_STEP = 1.0 / 1024.0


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
    check_primitive(primitive)
    return build_closed_loop(
        f"drone_closed_loop[{primitive.name}]",
        QuadrotorPlant(params.quadrotor),
        MellingerController(params.gains, params.quadrotor),
        None if reference_as_input else primitive.reference_trajectory,
        primitive.reference_derivative_order,
        plant_name="quadrotor",
    )


def piecewise_constant_disturbance(
    breaks: np.ndarray, values: np.ndarray, bound: np.ndarray = DISTURBANCE_BOX.half_widths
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


# -- funnels ----------------------------------------------------------------------------------
def nominal_state_from_reference(r: list, gravity: float = 9.81) -> list:
    """The nominal state (12) as a function of the controller's reference (20: flat outputs
    and four derivatives, order-major), in SymPy; used by the interval funnel method.

    Differential flatness exactly as the controller's feed-forward
    (``quadrotor.differential_flatness``): ``t = p'' + g e3``, ``z_B = t / |t|``, ``x_B``
    perpendicular to ``y_C = (-sin yaw, cos yaw, 0)``. In the yaw frame ``t`` reads
    ``|t| (sin(pitch) cos(roll), -sin(roll), cos(pitch) cos(roll))``, so
    ``roll = atan2(-t . y_C, sqrt((t . x_C)^2 + t_z^2))``, ``pitch = atan2(t . x_C, t_z)``
    (valid for |roll|, |pitch| < pi/2, i.e. ``t_z > 0``), and ``rpy' = N(rpy)^-1 omega_B``
    with ``omega_B`` from the jerk. At ``x = nominal(r)`` the closed loop's vector field equals
    the nominal's time derivative, so ``F(0, 0, rho(t)) = 0`` along every reference.
    """
    if len(r) != 20:
        raise ValueError(f"the drone's reference has 20 entries, got {len(r)}")
    yaw, yaw_d = r[3], r[7]
    t = sympy.Matrix([r[8], r[9], r[10] + gravity])
    t_d = sympy.Matrix([r[12], r[13], r[14]])
    cy, sy = sympy.cos(yaw), sympy.sin(yaw)
    x_C = sympy.Matrix([cy, sy, 0])
    y_C = sympy.Matrix([-sy, cy, 0])
    tau = sympy.sqrt(t.dot(t))
    z_B = t / tau
    x_B = y_C.cross(z_B)
    x_B = x_B / sympy.sqrt(x_B.dot(x_B))
    y_B = z_B.cross(x_B)
    a, b = t.dot(x_C), t.dot(y_C)
    roll = sympy.atan2(-b, sympy.sqrt(a**2 + t[2] ** 2))
    pitch = sympy.atan2(a, t[2])
    w1 = -y_B.dot(t_d) / tau
    w2 = x_B.dot(t_d) / tau
    w3 = (w2 * z_B.dot(y_C) + yaw_d * x_B.dot(x_C)) / y_B.dot(y_C)
    sr, cr = sympy.sin(roll), sympy.cos(roll)
    sp, cp = sympy.sin(pitch), sympy.cos(pitch)
    roll_d = w1 + sr * sp / cp * w2 + cr * sp / cp * w3
    pitch_d = cr * w2 - sr * w3
    yaw_rate = sr / cp * w2 + cr / cp * w3
    return [*r[0:3], roll, pitch, yaw, *r[4:7], roll_d, pitch_d, yaw_rate]


#: Reference (20) of straight, level flight at 1 m/s along +y: where the error coordinates'
#: linear change of variables is designed (``error_transform``).
CRUISE_REFERENCE = np.zeros(20)
CRUISE_REFERENCE[5] = 1.0


def error_transform(
    params: DroneParams | None = None, rate_coordinates: bool = False
) -> np.ndarray:
    """The linear change of error coordinates ``y = P e`` of the drone's interval funnels.

    In state-error coordinates the reachable set is a thin, strongly correlated sliver (the
    attitude follows the tilt the position loop asks for, the velocity error follows the
    position error), so every box-shaped bound of the method (a-priori tube, Hessian over
    the tube, quadratic remainder over a box) is far wider than the set. ``P`` names the
    controller's own error variables, from the closed loop linearised in cruise:

    * ``y_p = e_p`` (position: unchanged, so the position bounds come back exactly);
    * ``y_v = e_v + (K_p / K_v) e_p`` (the commanded-force error ``K_p e_p + K_v e_v``);
    * ``y_rpy = e_rpy + A_wr^-1 (A_wp e_p + A_wv e_v)``: the attitude error relative to the
      attitude the position loop commands (A_wr, A_wp, A_wv: the angular-acceleration rows of
      the linearisation), which the attitude loop keeps small;
    * ``y_rate = e_rate`` (or, with ``rate_coordinates``, plus ``wR / (2 zeta_R) y_rpy``),

    then balanced by powers of two (``scipy.linalg.matrix_balance`` of the linearisation in
    ``y``). The change of variables is an exact identity on the ODE (``P^-1`` is enclosed
    rigorously, see ``IntervalTape.set_transform``); only the shape of the sets changes.
    """
    params = params if params is not None else DroneParams()
    A = cruise_linearisation(params)
    P = _controller_rows(A, params, rate_coordinates)
    A_y = P @ A @ np.linalg.inv(P)
    _, (scale, _) = matrix_balance(np.abs(A_y), permute=False, separate=True)
    return P / scale[:, None]  # y_scaled = D^-1 y; D powers of two


def _controller_rows(A: np.ndarray, params: DroneParams, rate_coordinates: bool) -> np.ndarray:
    """The rows of :func:`error_transform` (before balancing) from the cruise Jacobian A."""
    K_p, K_v, _, _ = params.gains.matrices(params.quadrotor)
    P = np.eye(NUM_STATES)
    p, rpy, v, rate = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)
    P[v, p] = np.diag(K_p / K_v)
    A_wr = A[rate, rpy]
    P[rpy, p] = np.linalg.solve(A_wr, A[rate, p])
    P[rpy, v] = np.linalg.solve(A_wr, A[rate, v])
    if rate_coordinates:
        g = params.gains
        P[rate] += g.attitude_frequency / (2 * g.attitude_damping) * P[rpy]
    P[np.abs(P) < 1e-12] = 0.0
    return P


def cruise_linearisation(params: DroneParams | None = None) -> np.ndarray:
    """``A = df/dx`` (12 x 12) of the closed loop in straight, level cruise (1 m/s along +y,
    ``w = 0``): Drake's ``FirstOrderTaylorApproximation`` of ``closed_loop(...,
    reference_as_input=True)`` with the reference held at that cruise."""
    params = params if params is not None else DroneParams()
    diagram = closed_loop(primitive_library(params)[0], params, reference_as_input=True)
    context = diagram.CreateDefaultContext()
    g = params.quadrotor.gravity
    context.SetContinuousState(nominal_state_from_reference(list(CRUISE_REFERENCE), g))
    diagram.GetInputPort("r").FixValue(context, CRUISE_REFERENCE)
    diagram.GetInputPort("w").FixValue(context, np.zeros(NUM_DISTURBANCES))
    linear = FirstOrderTaylorApproximation(
        diagram,
        context,
        input_port_index=diagram.GetInputPort("w").get_index(),
        output_port_index=diagram.GetOutputPort("x").get_index(),
    )
    return np.array(linear.A())


def inlet_shape(params: DroneParams | None = None) -> np.ndarray:
    """The matrix ``M`` of the library's common inlet ``{lo <= M x <= hi}``: the controller's
    error variables of :func:`error_transform` (rows 0-2 position; 3-5 attitude relative to the
    attitude the position loop commands; 6-8 the commanded-force error, position plus
    ``2 zeta_p / wp`` = 0.4 s times velocity; 9-11 rpy rates), each row scaled to unit
    max-norm, from :func:`cruise_linearisation`.

    Why not a box: the reachable set is a correlated sliver, and its axis-aligned box holds
    states no trajectory reaches (a tilt the position loop does not ask for, with a position
    error that asks for the opposite), from which the stiff attitude loop swings the rates to
    ~1.8 rad/s within the first steps; that transient's nonlinearity is what the funnels then
    carry (measured: docs/results.md, 'The drone's disturbance fraction')."""
    params = params if params is not None else DroneParams()
    M = _controller_rows(cruise_linearisation(params), params, rate_coordinates=False)
    return M / np.abs(M).max(axis=1, keepdims=True)


#: Diagonal error scaling (per position, rpy, velocity, rpy rate; powers of two): the error
#: coordinates ``coordinates="diagonal"`` of :func:`funnel_problem`.
STATE_SCALE = 2.0 ** np.repeat([0.0, -4.0, -2.0, -8.0], 3)


#: Fraction of :data:`DISTURBANCE_BOX` (0.08 m/s^2, 0.02 N m per axis) at which the seven
#: default turns validate and compose, with the default gains, step :data:`LIBRARY_STEP` and the
#: inlet of :func:`inlet_shape` (the frontier and the probes behind it: docs/results.md, 'The
#: drone's disturbance fraction').
FUNNEL_DISTURBANCE_FRACTION = 0.8

#: Seven gentler primitives (lateral end offsets -0.24 ... 0.24 m, 0.08 m apart; peak lateral
#: acceleration 2.2 m/s^2) whose funnels compose at the paper's whole disturbance box:
#: ``funnel_library(params=DroneParams(primitives=WHOLE_BOX_PRIMITIVES),
#: disturbance_fraction=1.0)``; 0.24 m is below the sharpest turn that composes there
#: (docs/results.md, 'The drone's disturbance fraction').
WHOLE_BOX_PRIMITIVES = DronePrimitiveConfig(
    lateral_offsets=(-0.24, -0.16, -0.08, 0.0, 0.08, 0.16, 0.24)
)

#: Time step of the drone's funnel library [s] (dyadic; at 1/512 s the default library is
#: undefined at FUNNEL_DISTURBANCE_FRACTION: docs/performance.md, 'The step').
LIBRARY_STEP = 1.0 / 1024.0

#: First guess of the common inlet's half widths at INLET_GUESS_FRACTION of the box, in the
#: coordinates ``M x`` of :func:`inlet_shape` (rows: position [m]; attitude relative to the
#: commanded attitude, each row scaled to unit max-norm: roll and pitch rows in m, yaw in rad;
#: position + 0.4 s times velocity [m]; rpy rate [rad/s]); scaled with the fraction
#: (:func:`inlet_guess`). The fixed point of "x+0.6" composed with itself at 0.75 with the
#: variation of ``e^{A (h - s)}`` bounded at the step's ends, grown 3 %; scaled to 0.8, it holds
#: the default library's outlets (docs/results.md, 'The drone's disturbance fraction').
INITIAL_INLET_HALF_WIDTHS = np.array(
    [0.0062, 0.0071, 0.0053, 0.0062, 0.0053, 0.0031, 0.0084, 0.0091, 0.0057, 0.552, 0.461, 0.1335]
)
#: The disturbance fraction INITIAL_INLET_HALF_WIDTHS was measured at.
INLET_GUESS_FRACTION = 0.75


def inlet_guess(disturbance_fraction: float = FUNNEL_DISTURBANCE_FRACTION) -> np.ndarray:
    """The library's first inlet guess: half widths in the coordinates ``M x`` of
    :func:`inlet_shape` for a disturbance box of ``disturbance_fraction`` of the paper's
    (INITIAL_INLET_HALF_WIDTHS scaled linearly)."""
    fraction = float(disturbance_fraction)
    if not (np.isfinite(fraction) and 0 < fraction <= 1):
        raise ValueError(f"disturbance_fraction must lie in (0, 1], got {disturbance_fraction!r}")
    return INITIAL_INLET_HALF_WIDTHS * (fraction / INLET_GUESS_FRACTION)


def initial_inlet(
    params: DroneParams | None = None,
    disturbance_fraction: float = FUNNEL_DISTURBANCE_FRACTION,
    shape: np.ndarray | None = None,
):
    """The library's first inlet guess as a set: ``{|M (x - x0)| <= inlet_guess(fraction)}``,
    ``x0`` the primitives' common start state, ``M`` :func:`inlet_shape` (or ``shape``, to
    skip recomputing it)."""
    params = params if params is not None else DroneParams()
    half_widths = inlet_guess(disturbance_fraction)
    M = inlet_shape(params) if shape is None else np.asarray(shape, dtype=float)
    if M.shape != (NUM_STATES, NUM_STATES):
        raise ValueError(f"shape must be a {NUM_STATES}x{NUM_STATES} matrix, got {M.shape}")
    center = M @ primitive_library(params)[0].nominal_state(0.0)
    return Parallelotope(M, center - half_widths, center + half_widths)


#: The error coordinates of :func:`funnel_problem`.
COORDINATES = ("diagonal", "controller", "state")


def error_coordinates(coordinates: str = "diagonal", params: DroneParams | None = None):
    """The matrix P of the interval method's error coordinates ``y = P e``: ``"diagonal"``
    (:data:`STATE_SCALE`, the library's), ``"controller"`` (:func:`error_transform`) or
    ``"state"`` (the identity)."""
    if coordinates == "diagonal":
        return np.diag(STATE_SCALE)
    if coordinates == "controller":
        return error_transform(params)
    if coordinates == "state":
        return np.eye(NUM_STATES)
    raise ValueError(f"coordinates must be one of {COORDINATES}, got {coordinates!r}")


def interval_config(step: float = LIBRARY_STEP, **options) -> IntervalFunnelConfig:
    """The drone's interval-method settings: Taylor order 12, tubes guessed 32 steps at a time,
    no prediction pass (with wR = 60 rad/s the unvalidated prediction predicts tubes over
    which the dynamics are undefined on most primitives; docs/performance.md, 'The drone's
    interval funnel: where the time goes'); ``options`` override any field."""
    settings = {"step": step, "taylor_order": 12, "prediction_passes": 0, "lookahead": 32}
    return IntervalFunnelConfig(**(settings | options))


def box_fraction(disturbance: DisturbanceBox) -> float:
    """The largest ratio of ``disturbance``'s half widths to the paper's box, in (0, 1]: the
    fraction the library's first inlet guess is scaled to."""
    if not isinstance(disturbance, DisturbanceBox) or disturbance.dim != NUM_DISTURBANCES:
        raise ValueError(
            f"the drone's disturbance must be a 6-axis DisturbanceBox, got {disturbance!r}"
        )
    fraction = float(np.max(disturbance.half_widths / DISTURBANCE_BOX.half_widths))
    if not 0 < fraction <= 1:
        raise ValueError(
            f"the drone's disturbance box must lie inside the paper's ({DISTURBANCE_BOX!r}) and "
            f"not be zero, got {disturbance!r}"
        )
    return fraction


def funnel_problem(
    primitive: MotionPrimitive | None = None,
    params: DroneParams | None = None,
    disturbance: DisturbanceBox | None = None,
    inlet=None,
    coordinates: str = "diagonal",
) -> FunnelProblem:
    """The drone's funnel problem: the closed loop with its reference as port "r",
    ``primitive`` (default the first), ``disturbance`` (default
    ``DISTURBANCE_BOX.scaled(FUNNEL_DISTURBANCE_FRACTION)``), ``inlet`` (default
    :func:`initial_inlet` for that box) and the error ``coordinates`` of
    :func:`error_coordinates`. Verify its funnels with ``funnels.verify.verify_problem`` and
    ``VerificationConfig(step=VERIFICATION_STEP)`` (the attitude loop is stiff for the twin's
    default step)."""
    params = params if params is not None else DroneParams()
    primitive = primitive if primitive is not None else primitive_library(params)[0]
    if disturbance is None:
        fraction = FUNNEL_DISTURBANCE_FRACTION
        disturbance = DISTURBANCE_BOX.scaled(fraction)
    else:
        fraction = box_fraction(disturbance)
    g = params.quadrotor.gravity
    return FunnelProblem(
        closed_loop=closed_loop(primitive, params, reference_as_input=True),
        primitive=primitive,
        nominal_map=functools.partial(nominal_state_from_reference, gravity=g),
        disturbance=disturbance,
        inlet=inlet if inlet is not None else initial_inlet(params, fraction),
        coordinates=error_coordinates(coordinates, params),
        evaluator="tape",
    )


def _settings(method, params, step, disturbance, disturbance_fraction, config):
    """The library's settings, defaults filled in: (params, box, fraction, config)."""
    if method == "sos":
        raise NotImplementedError("the drone's SOS funnels are not implemented")
    if method != "interval":
        raise ValueError(f"unknown funnel method {method!r}; available: 'interval'")
    params = params if params is not None else DroneParams()
    if disturbance is None:
        inlet_guess(disturbance_fraction)  # refuses a fraction outside (0, 1]
        disturbance = DISTURBANCE_BOX.scaled(disturbance_fraction)
        fraction = float(disturbance_fraction)
    elif disturbance_fraction != FUNNEL_DISTURBANCE_FRACTION:
        raise ValueError("pass either disturbance or disturbance_fraction, not both")
    else:
        fraction = box_fraction(disturbance)
    if config is None:
        config = interval_config(LIBRARY_STEP)
    if step is not None:
        config = dataclasses.replace(config, step=check_positive("step", step))
    return params, disturbance, fraction, config


def library_cache_path(
    method: str = "interval",
    params: DroneParams | None = None,
    cache_dir=None,
    step: float | None = None,
    disturbance: DisturbanceBox | None = None,
    config: IntervalFunnelConfig | None = None,
    disturbance_fraction: float = FUNNEL_DISTURBANCE_FRACTION,
    max_iterations: int = 4,
) -> Path | None:
    """Where :func:`funnel_library` caches the library for these settings (None: no cache)."""
    settled = _settings(method, params, step, disturbance, disturbance_fraction, config)
    return _cache_path(method, *settled, max_iterations, cache_dir)


def _cache_path(method, params, box, fraction, config, max_iterations, cache_dir) -> Path | None:
    settings = (params, box.to_dict(), config, inlet_guess(fraction).tolist(), max_iterations)
    return cache.library_cache_path("drone", method, settings, "robots/drone.py", cache_dir)


def funnel_library(
    method: str = "interval",
    params: DroneParams | None = None,
    cache_dir=None,
    progress: bool = False,
    step: float | None = None,
    disturbance: DisturbanceBox | None = None,
    config: IntervalFunnelConfig | None = None,
    workers: int = 1,
    disturbance_fraction: float = FUNNEL_DISTURBANCE_FRACTION,
    max_iterations: int = 4,
) -> FunnelLibrary:
    """The drone's composable funnel library, computed once and cached.

    ``method="interval"``: rigorous boxes (``funnels.interval`` in the diagonal error
    coordinates, settings :func:`interval_config`, ``step`` overriding :data:`LIBRARY_STEP`)
    for all seven primitives under ``disturbance`` (default
    ``DISTURBANCE_BOX.scaled(disturbance_fraction)``). The common inlet is found by
    ``FunnelLibrary.compute``'s fixed point from :func:`initial_inlet` (a parallelotope in the
    controller's error coordinates, :func:`inlet_shape`), keeping its shape
    (``funnels.library.enclose_in_inlet_shape``). ``workers > 1`` computes each iteration's
    seven funnels on that many forked processes (the same funnels, bit for bit; POSIX only).

    ``method="sos"`` raises ``NotImplementedError``: the SOS method does not fit the drone
    (docs/soundness.md, 'The drone's SOS funnels'). ``cache_dir``: see ``funnels.cache``
    (``False`` skips the cache).
    """
    params, box, fraction, config = _settings(
        method, params, step, disturbance, disturbance_fraction, config
    )
    path = _cache_path(method, params, box, fraction, config, max_iterations, cache_dir)
    check_workers(workers)
    if path is not None and (path / "library.json").exists():
        return FunnelLibrary.load(path)
    problem = funnel_problem(None, params, box, initial_inlet(params, fraction))
    result = compute_funnel_library(
        problem,
        primitive_library(params),
        functools.partial(compute_interval_funnel, config=config),
        progress=progress,
        max_iterations=max_iterations,
        workers=workers,
        enclose=enclose_in_inlet_shape,
    )
    result.metadata |= {"step": config.step}
    if path is not None:
        result.save(path)
    return result


__all__ = [
    "COORDINATES",
    "CRUISE_REFERENCE",
    "DISTURBANCE_BOX",
    "INITIAL_INLET_HALF_WIDTHS",
    "INLET_GUESS_FRACTION",
    "LIBRARY_STEP",
    "MAX_STEP",
    "STATE_SCALE",
    "box_fraction",
    "library_cache_path",
    "nominal_state_from_reference",
    "VERIFICATION_STEP",
    "FUNNEL_DISTURBANCE_FRACTION",
    "WHOLE_BOX_PRIMITIVES",
    "DroneParams",
    "closed_loop",
    "cruise_linearisation",
    "error_coordinates",
    "error_transform",
    "funnel_library",
    "funnel_problem",
    "initial_inlet",
    "inlet_guess",
    "inlet_shape",
    "interval_config",
    "piecewise_constant_disturbance",
    "primitive_library",
    "simulate",
]
