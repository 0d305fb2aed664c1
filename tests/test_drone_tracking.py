"""Drone primitives (flatness), the Mellinger-Kumar controller and their closed loops."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.polynomial import polynomial as P
from pydrake.autodiffutils import ExtractValue
from pydrake.symbolic import Evaluate, MakeVectorVariable

from drake_funnels.robots import drone
from drake_funnels.systems.mellinger import MellingerController
from drake_funnels.systems.quadrotor import QuadrotorParams, QuadrotorPlant, differential_flatness

LIBRARY = drone.primitive_library()
NAMES = ["x-0.6", "x-0.4", "x-0.2", "x+0.0", "x+0.2", "x+0.4", "x+0.6"]


def test_library_names_and_shapes():
    assert LIBRARY.names == NAMES
    # Names carry one decimal, or two where the offset needs them (the whole-box seven).
    whole_box = drone.primitive_library(drone.DroneParams(primitives=drone.WHOLE_BOX_PRIMITIVES))
    assert whole_box.names == ["x-0.24", "x-0.16", "x-0.08", "x+0.0", "x+0.08", "x+0.16", "x+0.24"]
    np.testing.assert_allclose(
        [p.end_displacement[0] for p in whole_box], drone.WHOLE_BOX_PRIMITIVES.lateral_offsets
    )
    # The scripts' --lateral-offsets (drake_funnels.cli) build the same parameters.
    from drake_funnels.cli import drone_params

    assert drone_params(drone.WHOLE_BOX_PRIMITIVES.lateral_offsets) == drone.DroneParams(
        primitives=drone.WHOLE_BOX_PRIMITIVES
    )
    assert drone_params(None) == drone.DroneParams()
    for offsets in [(0.25, 0.25), (0.1, 0.1 + 1e-10)]:  # offsets that share a name
        config = drone.DronePrimitiveConfig(lateral_offsets=offsets)
        with pytest.raises(ValueError, match="primitive names must be unique"):
            drone.primitive_library(drone.DroneParams(primitives=config))
    for primitive in LIBRARY:
        assert primitive.duration == 1.0
        assert primitive.num_states == 12
        assert primitive.input_trajectory.rows() == 4
        assert primitive.num_reference == 20


def test_all_primitives_share_the_boundary_condition():
    """Start and end states agree up to a translation (dx, 1 m, 0), and the flat outputs' 1st to
    4th derivatives are (0, 1, 0, 0), 0, 0, 0 at both ends: every pair composes."""
    hover = QuadrotorParams().hover_command()
    start = np.zeros(12)
    start[7] = 1.0  # y' = 1 m/s
    for primitive, dx in zip(LIBRARY, [-0.6, -0.4, -0.2, 0.0, 0.2, 0.4, 0.6], strict=True):
        np.testing.assert_allclose(primitive.nominal_state(0.0), start, atol=1e-12)
        end = start.copy()
        end[0:2] = [dx, 1.0]
        np.testing.assert_allclose(primitive.nominal_state(1.0), end, atol=1e-12)
        np.testing.assert_allclose(primitive.end_displacement, end - start, atol=1e-12)
        for t in (0.0, 1.0):
            reference = primitive.reference(t).reshape(5, 4)
            np.testing.assert_allclose(reference[1], [0, 1, 0, 0], atol=1e-12)
            np.testing.assert_allclose(reference[2:], 0.0, atol=1e-10)
            np.testing.assert_allclose(primitive.nominal_input(t), hover, atol=1e-12)
    # The lateral manoeuvre is real: x reaches dx, the attitude tilts.
    rpy = LIBRARY["x+0.6"].nominal_state(np.linspace(0, 1, 41))[:, 3:6]
    assert np.abs(rpy[:, 1]).max() > 0.2  # pitch [rad]


def test_flatness_matches_finite_differences():
    """omega_B = vee(R' R') and alpha_B = omega_B' for a random flat trajectory with yaw motion."""
    params = QuadrotorParams()
    coeffs = np.random.default_rng(1).normal(size=(4, 6)) * 0.5
    coeffs[3] = [0.2, 1.0, 0.5, -0.3, 0.0, 0.0]  # yaw [rad]: yaw' is about 1 rad/s

    def nominal(t):
        flat = np.array([[P.polyval(t, P.polyder(c, k)) for c in coeffs] for k in range(5)])
        return differential_flatness(flat, params)

    h = 1e-5
    for t in (0.1, 0.37, 0.8):
        n, plus, minus = nominal(t), nominal(t + h), nominal(t - h)
        np.testing.assert_allclose(n.R_WB.T @ n.R_WB, np.eye(3), atol=1e-14)
        S = n.R_WB.T @ (plus.R_WB - minus.R_WB) / (2 * h)
        np.testing.assert_allclose([S[2, 1], S[0, 2], S[1, 0]], n.omega_B, atol=1e-8)
        np.testing.assert_allclose((plus.omega_B - minus.omega_B) / (2 * h), n.alpha_B, atol=1e-7)
        assert abs(n.omega_B[2]) > 0.1  # yaw rate exercised


@pytest.mark.parametrize("name", ["x-0.6", "x+0.2"])
def test_nominal_satisfies_the_plant_and_controller(name):
    """At the knots, f(x_nom, u_nom) = x_nom' (flatness recovered exactly), and the controller
    returns u_nom at the nominal state (its feed-forward is the exact inverse dynamics)."""
    primitive = LIBRARY[name]
    plant, controller = QuadrotorPlant(), MellingerController()
    plant_context, controller_context = (
        plant.CreateDefaultContext(),
        controller.CreateDefaultContext(),
    )
    state_dt = primitive.state_trajectory.derivative(1)
    for t in np.linspace(0, 1, 11):
        x, u = primitive.nominal_state(t), primitive.nominal_input(t)
        plant_context.SetContinuousState(x)
        plant.GetInputPort("u").FixValue(plant_context, u)
        np.testing.assert_allclose(
            plant.EvalTimeDerivatives(plant_context).CopyToVector(),
            state_dt.value(t).reshape(-1),
            atol=1e-9,
        )
        controller.GetInputPort("x").FixValue(controller_context, x)
        controller.GetInputPort("reference").FixValue(controller_context, primitive.reference(t))
        np.testing.assert_allclose(
            controller.GetOutputPort("u").Eval(controller_context), u, atol=1e-11
        )


@pytest.mark.parametrize("name", NAMES)
def test_tracks_nominal_without_disturbance(name):
    """From the nominal start with w = 0 (RK3, target accuracy 1e-6, 137 output times off the
    knots), the deviation is integration and interpolation error only: < 1e-6 m in position,
    < 1e-5 in angles [rad] and velocities [m/s], < 1e-4 rad/s in angle rates."""
    primitive = LIBRARY[name]
    times = np.linspace(0, 1, 137)
    _, states = drone.simulate(primitive, times=times, accuracy=1e-6)
    error = np.abs(states - primitive.nominal_state(times)).max(axis=0)
    assert error[0:3].max() < 1e-6
    assert error[3:9].max() < 1e-5
    assert error[9:12].max() < 1e-4


#: Bang-bang disturbances at the corners of the box: the worst constant corners per position
#: axis found by a search over all 64 corners on "x+0.6" (default gains), and one switching
#: sequence.
BANG_BANG = {
    "corner_x": [1, -1, -1, -1, 1, -1],
    "corner_y": [1, -1, -1, 1, 1, -1],
    "corner_z": [1, -1, -1, -1, -1, 1],
}
#: The closed loop stays within 7.5 mm (position, per axis) and 0.03 rad (roll, pitch, yaw) of
#: the nominal. Worst seen over the 64 corners and 120 random bang-bang switching sequences on
#: "x+0.6", "x+0.0" and "x-0.6" (batched twin, 1/1024 s): 5.0, 5.8, 4.1 mm (x, y, z) and
#: 0.022, 0.019, 0.005 rad (roll, pitch, yaw); with the attitude gain wR = 30 rad/s: 8.3, 11.6,
#: 5.4 mm and 0.060, 0.039, 0.022 rad.
POSITION_DEVIATION = 0.0075
ANGLE_DEVIATION = 0.03


@pytest.mark.parametrize("case", [*BANG_BANG, "switching"])
def test_bang_bang_disturbance_stays_close(case):
    primitive = LIBRARY["x+0.6"]
    bound = drone.DISTURBANCE_BOX.half_widths
    if case == "switching":
        breaks = np.array([0.0, 0.15, 0.35, 0.5, 0.7, 0.85, 1.0])
        signs = np.random.default_rng(4).choice([-1.0, 1.0], size=(6, breaks.size - 1))
        disturbance = drone.piecewise_constant_disturbance(breaks, bound[:, None] * signs)
    else:
        disturbance = bound * np.array(BANG_BANG[case])
    times = np.linspace(0, 1, 101)
    _, states = drone.simulate(primitive, disturbance, times=times, accuracy=1e-6)
    deviation = np.abs(states - primitive.nominal_state(times)).max(axis=0)
    assert deviation[0:3].max() < POSITION_DEVIATION
    assert deviation[3:6].max() < ANGLE_DEVIATION
    assert deviation[0:3].max() > 1e-3  # the disturbance did act


@pytest.mark.parametrize("reference_as_input", [False, True])
def test_closed_loop_ports_and_scalar_conversion(reference_as_input):
    primitive = LIBRARY["x+0.4"]
    diagram = drone.closed_loop(primitive, reference_as_input=reference_as_input)
    inputs = {diagram.get_input_port(i).get_name() for i in range(diagram.num_input_ports())}
    assert inputs == ({"r", "w"} if reference_as_input else {"w"})
    assert diagram.GetInputPort("w").size() == 6
    assert diagram.GetOutputPort("x").size() == 12
    if reference_as_input:
        assert diagram.GetInputPort("r").size() == 20

    t = 0.43
    x = primitive.nominal_state(t) + np.linspace(-0.02, 0.02, 12)
    w = drone.DISTURBANCE_BOX.half_widths * np.array([1, -1, 1, -1, 1, -1])
    r = primitive.reference(t)

    def derivatives(system, x, w, r):
        context = system.CreateDefaultContext()
        context.SetTime(t)
        context.SetContinuousState(x)
        system.GetInputPort("w").FixValue(context, w)
        if reference_as_input:
            system.GetInputPort("r").FixValue(context, r)
        return system.EvalTimeDerivatives(context).CopyToVector()

    expected = derivatives(diagram, x, w, r)
    assert np.abs(expected).max() > 1.0

    autodiff = diagram.ToAutoDiffXd()
    np.testing.assert_allclose(
        ExtractValue(derivatives(autodiff, x.astype(object), w, r)).reshape(-1),
        expected,
        rtol=1e-12,
        atol=1e-12,
    )

    symbolic = diagram.ToSymbolic()
    xs, ws, rs = (
        MakeVectorVariable(12, "x"),
        MakeVectorVariable(6, "w"),
        MakeVectorVariable(20, "r"),
    )
    f = derivatives(symbolic, xs, ws, rs)
    env = dict(zip(xs, x, strict=True)) | dict(zip(ws, w, strict=True))
    if reference_as_input:
        env |= dict(zip(rs, r, strict=True))
    np.testing.assert_allclose(Evaluate(f, env).reshape(-1), expected, rtol=1e-11, atol=1e-11)


def test_twin_converges_at_third_order_under_switching_disturbances():
    """The batched twin holds the disturbance over each step, so with switches on the step
    grid it integrates the signal itself at RK3's order, and the fixed-step Simulator (each
    signal segment integrated on its own) reproduces it to round-off. Reading the signal at
    every stage time instead lets each switch leak into the step before it: first order, a
    5e-3 rad/s roll-rate error at 1/1024 s over a whole primitive (errors halving with the
    step). Measured here: 8.3e-6 and 1.8e-5 at h, 8.3x and 8.3x smaller at h / 2. Budget
    ~20 s, most of it compiling the vector field for the twin."""
    from drake_funnels.rollouts import disturbances
    from drake_funnels.rollouts.simulator import ClosedLoopSimulator, IntegratorSettings
    from drake_funnels.rollouts.twin import simulate_batch
    from drake_funnels.systems.symbolic_dynamics import ClosedLoopDynamics

    primitive = LIBRARY["x-0.6"]
    dynamics = ClosedLoopDynamics.from_diagram(
        drone.closed_loop(primitive, reference_as_input=True)
    )
    rng = np.random.default_rng(1)
    corners = drone.initial_inlet().corners()
    x0 = corners[rng.choice(len(corners), 2)]
    gamma = drone.DISTURBANCE_BOX.scaled(drone.FUNNEL_DISTURBANCE_FRACTION).half_widths
    h = 1.0 / 1024.0
    duration = 0.125  # [s] the first eighth: the inlet corner's transient and the switches
    signal = disturbances.bang_bang(2, gamma, duration, 4 * h, rng, 0.5)
    assert (np.diff(signal.values, axis=1) != 0).any(axis=2).sum() > 8  # it does switch
    coarse = simulate_batch(dynamics, primitive.reference, x0, signal, duration, h)
    fine = simulate_batch(dynamics, primitive.reference, x0, signal, duration, h / 2)
    converged = ClosedLoopSimulator(
        drone.closed_loop(primitive),
        IntegratorSettings("runge_kutta3", 0.01, fixed_step=False, accuracy=1e-8),
    )
    fixed = ClosedLoopSimulator(drone.closed_loop(primitive), IntegratorSettings("runge_kutta3", h))
    for i in range(len(x0)):
        truth = converged.rollout(x0[i], signal, coarse.times, index=i)
        error_h = np.abs(coarse.states[i] - truth).max()
        error_half = np.abs(fine.states[i, ::2] - truth).max()
        assert error_h < 1e-4, error_h
        assert error_h / error_half > 5.0, (error_h, error_half)  # third order: 8
        same_scheme = fixed.rollout(x0[i], signal, coarse.times, index=i)
        np.testing.assert_allclose(same_scheme, coarse.states[i], rtol=0, atol=1e-9)
