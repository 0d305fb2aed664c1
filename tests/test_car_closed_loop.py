"""The car's closed-loop Diagram, its primitives, and the batched twin against Simulator.

Budget: ~20 s.
"""

import numpy as np
import pytest
from pydrake.autodiffutils import AutoDiffXd

from drake_funnels.robots import car
from drake_funnels.rollouts import disturbances
from drake_funnels.rollouts.simulator import (
    ERROR_CONTROLLED,
    ClosedLoopSimulator,
    IntegratorSettings,
)
from drake_funnels.rollouts.twin import simulate_batch
from drake_funnels.systems.symbolic_dynamics import ClosedLoopDynamics

LIBRARY = car.primitive_library()


def test_library_names_and_end_conditions():
    assert LIBRARY.names == ["left", "keep", "right"]
    for primitive, dy in zip(LIBRARY, (4.0, 0.0, -4.0), strict=True):
        start = primitive.nominal_state(0.0)
        end = primitive.nominal_state(primitive.duration)
        np.testing.assert_allclose(start, [0, 0, 0], atol=1e-12)
        np.testing.assert_allclose(end, [20.0, dy, 0.0], atol=1e-12)
        np.testing.assert_allclose(primitive.end_displacement, end - start, atol=1e-12)
        # zero curvature (steering) at both ends: chained primitives join smoothly
        np.testing.assert_allclose(primitive.nominal_input(0.0), [10.0, 0.0], atol=1e-12)
        np.testing.assert_allclose(primitive.nominal_input(2.0), [10.0, 0.0], atol=1e-12)


def test_flatness_state_is_consistent_with_reference():
    """The nominal state's position is the flat output; its heading is the path tangent."""
    t = np.linspace(0, 2, 37)
    for primitive in LIBRARY:
        r = primitive.reference(t)
        x = primitive.nominal_state(t)
        np.testing.assert_allclose(x[:, :2], r[:, :2], atol=1e-9)
        np.testing.assert_allclose(x[:, 2], np.arctan2(r[:, 3], r[:, 2]), atol=1e-7)


def test_ports_and_scalar_conversion():
    diagram = car.closed_loop(LIBRARY["left"])
    assert diagram.GetInputPort("w").size() == 3
    assert diagram.GetOutputPort("x").size() == 3
    assert diagram.num_input_ports() == 1
    for converted in (diagram.ToAutoDiffXd(), diagram.ToSymbolic()):
        assert converted.GetInputPort("w").size() == 3
    context = diagram.ToAutoDiffXd().CreateDefaultContext()
    assert isinstance(context.get_continuous_state_vector().GetAtIndex(0), AutoDiffXd)
    with_r = car.closed_loop(LIBRARY["left"], reference_as_input=True)
    assert with_r.GetInputPort("r").size() == 6


@pytest.mark.parametrize("name", LIBRARY.names)
def test_nominal_tracking_error_controlled(name):
    """From the nominal start with w = 0 the closed loop follows the nominal to 1e-3 m with
    Drake's error-controlled RK3 (accuracy 1e-6, max step 0.01 s)."""
    primitive = LIBRARY[name]
    sim = ClosedLoopSimulator(car.closed_loop(primitive), ERROR_CONTROLLED)
    times = np.linspace(0.0, primitive.duration, 101)
    states = sim.rollout(primitive.nominal_state(0.0), disturbances.zero(1, 3, 2.0), times)
    error = np.abs(states - primitive.nominal_state(times))
    assert error[:, :2].max() < 1e-3
    assert error[:, 2].max() < 1e-3


def test_symbolic_form_requires_ports():
    from pydrake.systems.framework import DiagramBuilder

    from drake_funnels.systems.bicycle import BicyclePlant

    builder = DiagramBuilder()
    plant = builder.AddSystem(BicyclePlant())
    builder.ExportInput(plant.GetInputPort("u"), "u")
    builder.ExportOutput(plant.get_output_port(), "x")
    with pytest.raises(ValueError, match="no input port 'w'"):
        ClosedLoopDynamics.from_diagram(builder.Build())


@pytest.fixture(scope="module", params=["left", "keep"])
def twin_case(request):
    primitive = LIBRARY[request.param]
    dynamics = ClosedLoopDynamics.from_diagram(car.closed_loop(primitive, reference_as_input=True))
    rng = np.random.default_rng(7)
    n = 4
    x0 = rng.uniform(-1, 1, (n, 3)) * [0.3, 0.3, 0.1]
    signal = disturbances.uniform_random(n, car.DISTURBANCE_BOX.half_widths, 2.0, 1.0 / 16, rng)
    return primitive, dynamics, x0, signal


@pytest.mark.parametrize("scheme", ["runge_kutta2", "runge_kutta3"])
def test_twin_matches_fixed_step_simulator(twin_case, scheme):
    """Same fixed-step scheme, switches on the step grid: agreement to 1e-9."""
    primitive, dynamics, x0, signal = twin_case
    twin = simulate_batch(dynamics, primitive.reference, x0, signal, 2.0, scheme=scheme)
    sim = ClosedLoopSimulator(car.closed_loop(primitive), IntegratorSettings(scheme, 1 / 256))
    for i in range(len(x0)):
        ref = sim.rollout(x0[i], signal, twin.times, index=i)
        np.testing.assert_allclose(twin.states[i], ref, rtol=0, atol=1e-9)


def test_twin_matches_error_controlled_simulator(twin_case):
    """Against Drake's default error-controlled RK3 (accuracy 1e-6, max step 0.01 s), each
    segment of the signal integrated on its own by both (the twin holds each step's value):
    agreement to 1e-5 m / rad (measured 2.4e-7; the verifier asks for 1e-4). Were both to
    read the signal at every RK stage, each switch would leak into the step before it."""
    primitive, dynamics, x0, signal = twin_case
    twin = simulate_batch(dynamics, primitive.reference, x0, signal, 2.0)
    sim = ClosedLoopSimulator(car.closed_loop(primitive), ERROR_CONTROLLED)
    for i in range(len(x0)):
        ref = sim.rollout(x0[i], signal, twin.times, index=i)
        np.testing.assert_allclose(twin.states[i], ref, rtol=0, atol=1e-5)


def test_twin_bad_input(twin_case):
    primitive, dynamics, x0, signal = twin_case
    wrong = disturbances.zero(len(x0), 2, 2.0)
    with pytest.raises(ValueError, match="disturbance has 2 components"):
        simulate_batch(dynamics, primitive.reference, x0, wrong, 2.0)
    with pytest.raises(ValueError, match="x0 must have 3 columns"):
        simulate_batch(dynamics, primitive.reference, x0[:, :2], signal, 2.0)
    bad = x0.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        simulate_batch(dynamics, primitive.reference, bad, signal, 2.0)
    sim = ClosedLoopSimulator(car.closed_loop(primitive))
    with pytest.raises(ValueError, match="port 'w' has 3"):
        sim.rollout(x0[0], wrong, np.array([0.0, 1.0]))
    with pytest.raises(ValueError, match="index 4 is out of range for 4 signals"):
        sim.rollout(x0[0], signal, np.array([0.0, 1.0]), index=4)


def test_disturbance_bad_input():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="non-negative"):
        disturbances.uniform_random(2, [-0.5, 1.0, 0.25], 2.0, 0.1, rng)
    with pytest.raises(ValueError, match="finite"):
        disturbances.bang_bang(2, [np.nan, 1.0, 0.25], 2.0, 0.1, rng)


def test_signals_stay_in_the_box():
    rng = np.random.default_rng(1)
    bound = car.DISTURBANCE_BOX.half_widths
    for signal in (
        disturbances.uniform_random(50, bound, 2.0, 0.1, rng),
        disturbances.bang_bang(50, bound, 2.0, 0.1, rng),
        disturbances.constant_corners(bound, 2.0),
    ):
        assert np.all(signal.max_abs() <= bound)
    corners = disturbances.constant_corners(bound, 2.0)
    assert corners.num_rollouts == 8
