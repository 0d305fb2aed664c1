"""The quadrotor plant against Drake's ``pydrake.examples.QuadrotorPlant``."""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.examples import QuadrotorPlant as DrakeQuadrotorPlant
from pydrake.math import RollPitchYaw
from pydrake.symbolic import Evaluate, MakeVectorVariable
from pydrake.systems.analysis import ResetIntegratorFromFlags, Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from drake_funnels.robots import drone
from drake_funnels.systems.quadrotor import (
    QuadrotorParams,
    QuadrotorPlant,
    rpy_ddt_from_angular_accel_in_child,
)

# Non-default parameters, including a non-diagonal inertia, so a swapped field would show.
ODD_PARAMS = QuadrotorParams(
    mass=0.61,
    arm_length=0.21,
    inertia=np.array([[0.002, 1e-4, -2e-4], [1e-4, 0.003, 5e-5], [-2e-4, 5e-5, 0.0045]]),
    kF=0.8,
    kM=0.031,
    gravity=9.81,  # Drake's plant fixes g.
)


def _drake_plant(params: QuadrotorParams) -> DrakeQuadrotorPlant:
    return DrakeQuadrotorPlant(params.mass, params.arm_length, params.inertia, params.kF, params.kM)


def _derivatives(plant, x, u, w=None) -> np.ndarray:
    context = plant.CreateDefaultContext()
    context.SetContinuousState(x)
    plant.get_input_port(0).FixValue(context, u)
    if w is not None:
        plant.GetInputPort("w").FixValue(context, w)
    return plant.EvalTimeDerivatives(context).CopyToVector()


def _random_state(rng) -> np.ndarray:
    x = rng.uniform(-2, 2, 12)
    x[4] = rng.uniform(-1.2, 1.2)  # pitch away from the gimbal singularity
    return x


@pytest.mark.parametrize("params", [QuadrotorParams(), ODD_PARAMS], ids=["default", "odd"])
def test_derivatives_match_drake_at_zero_disturbance(params):
    ours, theirs = QuadrotorPlant(params), _drake_plant(params)
    rng = np.random.default_rng(7)
    for _ in range(50):
        x, u = _random_state(rng), rng.uniform(-3, 3, 4)
        expected = _derivatives(theirs, x, u)
        np.testing.assert_allclose(_derivatives(ours, x, u), expected, rtol=1e-12, atol=1e-12)
        # An explicitly zero "w" is the same as leaving it unconnected.
        np.testing.assert_array_equal(
            _derivatives(ours, x, u, np.zeros(6)), _derivatives(ours, x, u)
        )


def test_default_params_are_drakes():
    assert QuadrotorParams.from_drake(DrakeQuadrotorPlant()) == QuadrotorParams()


def test_disturbance_enters_as_world_acceleration_and_body_moment():
    params = ODD_PARAMS
    plant = QuadrotorPlant(params)
    rng = np.random.default_rng(3)
    x, u = _random_state(rng), rng.uniform(0, 3, 4)
    w = np.array([0.1, -0.07, 0.05, 0.025, -0.01, 0.02])
    delta = _derivatives(plant, x, u, w) - _derivatives(plant, x, u)
    np.testing.assert_array_equal(delta[0:6], 0.0)
    np.testing.assert_allclose(delta[6:9], w[0:3], atol=1e-13)
    rpy = RollPitchYaw(x[3:6])
    delta_alpha = np.linalg.solve(params.inertia, w[3:6])
    expected = rpy.CalcRpyDDtFromAngularAccelInChild(
        x[9:12], delta_alpha
    ) - rpy.CalcRpyDDtFromAngularAccelInChild(x[9:12], np.zeros(3))
    np.testing.assert_allclose(delta[9:12], expected, rtol=1e-10, atol=1e-10)


def test_rpy_kinematics_match_drake():
    rng = np.random.default_rng(11)
    for _ in range(20):
        rpy, rpy_dt, alpha = _random_state(rng)[3:6], rng.normal(size=3), rng.normal(size=3)
        np.testing.assert_allclose(
            rpy_ddt_from_angular_accel_in_child(rpy, rpy_dt, alpha),
            RollPitchYaw(rpy).CalcRpyDDtFromAngularAccelInChild(rpy_dt, alpha),
            rtol=1e-12,
            atol=1e-12,
        )


def _simulate_constant_input(plant, x0, u, duration):
    builder = DiagramBuilder()
    plant = builder.AddSystem(plant)
    source = builder.AddSystem(ConstantVectorSource(u))
    builder.Connect(source.get_output_port(), plant.get_input_port(0))
    diagram = builder.Build()
    simulator = Simulator(diagram)
    integrator = ResetIntegratorFromFlags(simulator, "runge_kutta3", 0.01)
    integrator.set_target_accuracy(1e-9)
    simulator.get_mutable_context().SetContinuousState(x0)
    simulator.AdvanceTo(duration)
    return simulator.get_context().get_continuous_state_vector().CopyToVector()


def test_simulation_matches_drake():
    """Same integrator (RK3, target accuracy 1e-9) on both plants for 1 s of a tumbling flight:
    the end states agree to the integrator's accuracy (1e-7)."""
    params = ODD_PARAMS
    rng = np.random.default_rng(5)
    x0 = rng.uniform(-0.3, 0.3, 12)
    u = params.hover_command() + rng.uniform(-0.02, 0.02, 4)
    ours = _simulate_constant_input(QuadrotorPlant(params), x0, u, 1.0)
    theirs = _simulate_constant_input(_drake_plant(params), x0, u, 1.0)
    assert np.abs(theirs - x0).max() > 0.1  # it moved
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-7)


def test_ports():
    plant = QuadrotorPlant()
    assert plant.num_input_ports() == 2 and plant.num_output_ports() == 1
    assert plant.GetInputPort("u").size() == 4
    assert plant.GetInputPort("w").size() == 6
    assert plant.GetOutputPort("x").size() == 12
    assert plant.num_continuous_states() == 12
    assert not plant.HasAnyDirectFeedthrough()
    context = plant.CreateDefaultContext()
    x = np.arange(12.0)
    context.SetContinuousState(x)
    np.testing.assert_array_equal(plant.GetOutputPort("x").Eval(context), x)


def test_scalar_conversion():
    plant = QuadrotorPlant(ODD_PARAMS)
    rng = np.random.default_rng(2)
    x, u, w = _random_state(rng), rng.uniform(0, 3, 4), rng.uniform(-0.02, 0.02, 6)
    expected = _derivatives(plant, x, u, w)

    symbolic = plant.ToSymbolic()
    assert symbolic.params == plant.params
    xs, us, ws = MakeVectorVariable(12, "x"), MakeVectorVariable(4, "u"), MakeVectorVariable(6, "w")
    f = _derivatives(symbolic, xs, us, ws)
    env = dict(zip(np.concatenate([xs, us, ws]), np.concatenate([x, u, w]), strict=True))
    np.testing.assert_allclose(Evaluate(f, env).reshape(-1), expected, rtol=1e-12, atol=1e-12)

    autodiff = plant.ToAutoDiffXd()
    f_ad = _derivatives(autodiff, InitializeAutoDiff(x).reshape(-1), u.astype(object), w)
    np.testing.assert_allclose(ExtractValue(f_ad).reshape(-1), expected, rtol=1e-12, atol=1e-12)
    # The Jacobian against central differences.
    h = 1e-6
    fd = np.column_stack(
        [
            (_derivatives(plant, x + h * e, u, w) - _derivatives(plant, x - h * e, u, w)) / (2 * h)
            for e in np.eye(12)
        ]
    )
    np.testing.assert_allclose(ExtractGradient(f_ad), fd, rtol=1e-6, atol=1e-5)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(mass=-0.5), "mass must be positive, got -0.5"),
        (dict(arm_length=0.0), "arm_length must be positive, got 0.0"),
        (dict(kF=float("nan")), "kF must be positive, got nan"),
        (dict(kM=-1.0), "kM must be positive, got -1.0"),
        (dict(gravity=-9.81), "gravity must be finite and >= 0, got -9.81"),
        (dict(inertia=np.eye(2)), r"inertia must be 3x3, got shape \(2, 2\)"),
        (dict(inertia=np.diag([1.0, 1.0, -1.0])), "inertia must be positive definite"),
        (dict(inertia=np.triu(np.ones((3, 3)))), "inertia must be symmetric"),
    ],
)
def test_bad_params_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        QuadrotorParams(**kwargs)


def test_wrong_size_disturbance_raises():
    plant = QuadrotorPlant()
    with pytest.raises(RuntimeError, match="size=5 .*'w'|'w'.*size=5"):
        plant.GetInputPort("w").FixValue(plant.CreateDefaultContext(), np.zeros(5))
    primitive = drone.primitive_library()["x+0.0"]
    with pytest.raises(ValueError, match=r"disturbance must have shape \(6,\), got array\(\[0"):
        drone.simulate(primitive, np.zeros(5))
    with pytest.raises(ValueError, match=r"values must have shape \(6, 2\), got \(5, 2\)"):
        drone.piecewise_constant_disturbance([0.0, 0.5, 1.0], np.zeros((5, 2)))
    with pytest.raises(ValueError, match=r"values\[3, 1\] = 0.03 exceeds 0.025"):
        values = np.zeros((6, 2))
        values[3, 1] = 0.03
        drone.piecewise_constant_disturbance([0.0, 0.5, 1.0], values)
