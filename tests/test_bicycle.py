"""Bicycle plant and tracking controller: ports, scalar conversion, parameters, bad input."""

import numpy as np
import pytest
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle
from pydrake.autodiffutils import AutoDiffXd, InitializeAutoDiff
from pydrake.symbolic import Expression, Variable

from drake_funnels.robots import car
from drake_funnels.systems.bicycle import BicycleParams, BicyclePlant
from drake_funnels.systems.car_tracking import CarTrackingController, CarTrackingGains


def test_dimensions_match_highway_env():
    params = BicycleParams()
    assert params.length == Vehicle.LENGTH
    assert params.width == Vehicle.WIDTH
    assert params.max_steering == ControlledVehicle.MAX_STEERING_ANGLE


def test_plant_ports():
    plant = BicyclePlant()
    assert plant.GetInputPort("u").size() == 2
    assert plant.GetInputPort("w").size() == 3
    assert plant.GetOutputPort("x").size() == 3
    assert plant.num_continuous_states() == 3


def test_plant_dynamics_and_optional_disturbance():
    plant = BicyclePlant()
    context = plant.CreateDefaultContext()
    context.SetContinuousState([1.0, 2.0, 0.3])
    plant.GetInputPort("u").FixValue(context, [10.0, 0.1])
    expected = np.array([10 * np.cos(0.3), 10 * np.sin(0.3), 10 * np.tan(0.1) / 5.0])
    np.testing.assert_allclose(plant.EvalTimeDerivatives(context).CopyToVector(), expected)
    plant.GetInputPort("w").FixValue(context, [0.5, -1.0, 0.25])
    np.testing.assert_allclose(
        plant.EvalTimeDerivatives(context).CopyToVector(), expected + [0.5, -1.0, 0.25]
    )


def test_steering_is_clipped():
    plant = BicyclePlant()
    context = plant.CreateDefaultContext()
    plant.GetInputPort("u").FixValue(context, [10.0, 1.4])
    thetadot = plant.EvalTimeDerivatives(context).CopyToVector()[2]
    assert thetadot == pytest.approx(10 * np.tan(np.pi / 3) / 5.0)


def test_scalar_conversion_autodiff_and_symbolic():
    plant = BicyclePlant()
    ad = plant.ToAutoDiffXd()
    context = ad.CreateDefaultContext()
    x = InitializeAutoDiff(np.array([0.0, 0.0, 0.2]))
    context.SetContinuousState(x.reshape(-1))
    ad.GetInputPort("u").FixValue(context, [AutoDiffXd(10.0), AutoDiffXd(0.0)])
    xdot = ad.EvalTimeDerivatives(context).CopyToVector()
    # d(xdot)/d(theta) = (-v sin(theta), v cos(theta), 0)
    np.testing.assert_allclose(xdot[0].derivatives(), [0, 0, -10 * np.sin(0.2)])
    np.testing.assert_allclose(xdot[1].derivatives(), [0, 0, 10 * np.cos(0.2)])

    sym = plant.ToSymbolic()
    context = sym.CreateDefaultContext()
    theta = Variable("theta")
    context.SetContinuousState([Expression(0.0), Expression(0.0), Expression(theta)])
    sym.GetInputPort("u").FixValue(context, [Expression(10.0), Expression(0.0)])
    xdot = sym.EvalTimeDerivatives(context).CopyToVector()
    assert xdot[1].Evaluate({theta: 0.5}) == pytest.approx(10 * np.sin(0.5))
    assert sym.params == plant.params


def test_controller_scalar_conversion():
    controller = CarTrackingController()
    assert controller.GetInputPort("x").size() == 3
    assert controller.GetInputPort("reference").size() == 6
    assert controller.GetOutputPort("u").size() == 2
    for converted in (controller.ToAutoDiffXd(), controller.ToSymbolic()):
        assert converted.gains == controller.gains


def test_controller_is_exact_on_the_nominal():
    """At zero error the command equals the flatness feed-forward."""
    library = car.primitive_library()
    controller = CarTrackingController()
    context = controller.CreateDefaultContext()
    for primitive in library:
        for t in (0.3, 1.0, 1.7):
            controller.GetInputPort("x").FixValue(context, primitive.nominal_state(t))
            controller.GetInputPort("reference").FixValue(context, primitive.reference(t))
            u = controller.GetOutputPort("u").Eval(context)
            np.testing.assert_allclose(u, primitive.nominal_input(t), atol=1e-7)


def test_documented_poles():
    poles = CarTrackingGains().linearized_poles(10.0)
    np.testing.assert_allclose(np.sort(poles.real), [-6.4, -6.4, -6], atol=1e-9)
    np.testing.assert_allclose(np.sort(np.abs(poles.imag)), [0, 4.8, 4.8], atol=1e-9)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"length": -5.0}, "length must be positive, got -5.0"),
        ({"width": 0.0}, "width must be positive, got 0.0"),
        ({"max_steering": 0.0}, r"max_steering must lie in \(0, pi/2\) rad, got 0.0"),
        ({"max_steering": 2.0}, r"max_steering must lie in \(0, pi/2\) rad, got 2.0"),
        ({"length": float("nan")}, "length must be positive, got nan"),
    ],
)
def test_bad_bicycle_params(kwargs, match):
    with pytest.raises(ValueError, match=match):
        BicycleParams(**kwargs)


def test_bad_gains():
    with pytest.raises(ValueError, match="k_y must be positive, got -1"):
        CarTrackingGains(k_y=-1)
