"""The funnel problem and its disturbance box: the one owner of the box, from the robot's
definition through the library and its hash to the certificate."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from drake_funnels.funnels.library import FunnelLibrary
from drake_funnels.funnels.problem import DisturbanceBox
from drake_funnels.funnels.sets import Box
from drake_funnels.robots import car, drone


def test_box_checks_and_describes_itself():
    box = DisturbanceBox([0.5, 1.0], names=("a", "b"), units=("m/s", ""))
    assert box.describe() == "|a| <= 0.5 m/s, |b| <= 1"
    assert DisturbanceBox.from_dict(box.to_dict()) == box
    assert box.scaled(0.5) == DisturbanceBox([0.25, 0.5], ("a", "b"), ("m/s", ""))
    assert box != DisturbanceBox([0.5, 1.0])  # default names w[0], w[1]
    for bad, match in (
        ([-0.1, 1.0], r"half_widths\[0\] = -0.1"),
        ([np.nan], r"must be finite, got half_widths\[0\] = nan"),
        ([], r"non-empty vector"),
        ([[0.1]], r"non-empty vector"),
    ):
        with pytest.raises(ValueError, match=match):
            DisturbanceBox(bad)
    with pytest.raises(ValueError, match=r"names must be 2 strings"):
        DisturbanceBox([0.1, 0.2], names=("a",))
    with pytest.raises(ValueError, match=r"fraction must lie in \(0, 1\], got 1.5"):
        box.scaled(1.5)


def test_robots_define_their_box_once():
    assert car.DISTURBANCE_BOX.describe() == (
        "|w_x| <= 0.5 m/s, |w_y| <= 1 m/s, |w_theta| <= 0.25 rad/s"
    )
    assert drone.DISTURBANCE_BOX.units == ("m/s^2",) * 3 + ("N m",) * 3
    problem = car.funnel_problem()
    assert problem.disturbance == car.DISTURBANCE_BOX
    smaller = car.funnel_problem(disturbance=car.DISTURBANCE_BOX.scaled(0.5))
    np.testing.assert_array_equal(smaller.disturbance_bound, [0.25, 0.5, 0.125])


def test_problem_refuses_inconsistent_pieces():
    problem = car.funnel_problem()
    with pytest.raises(ValueError, match=r"inlet has 2 dimensions, the primitive 3 states"):
        problem.with_inlet(Box(np.zeros(2), np.ones(2)))
    with pytest.raises(TypeError, match=r"closed_loop must be a Drake Diagram, got str"):
        dataclasses.replace(problem, closed_loop="car")
    with pytest.raises(ValueError, match=r"evaluator must be one of"):
        dataclasses.replace(problem, evaluator="fast")
    with pytest.raises(ValueError, match=r"coordinates must be an invertible matrix"):
        dataclasses.replace(problem, coordinates=np.zeros((3, 3)))
    four = dataclasses.replace(problem, disturbance=DisturbanceBox([0.1] * 4), prepared={})
    with pytest.raises(ValueError, match=r"box has 4 components, port 'w' .* has 3"):
        four.dynamics()


def test_variants_share_the_prepared_dynamics():
    problem = car.funnel_problem()
    dynamics = problem.dynamics()
    other = problem.with_primitive(car.primitive_library()["keep"])
    assert other.dynamics() is dynamics
    assert problem.interval_evaluator() == "symbolic"
    assert drone.funnel_problem().interval_evaluator() == "tape"


def test_library_hash_and_file_carry_the_box(tmp_path):
    library = car.funnel_library()
    assert library.disturbance == car.DISTURBANCE_BOX
    renamed = dataclasses.replace(
        library, disturbance=DisturbanceBox(car.DISTURBANCE_BOX.half_widths)
    )
    assert renamed.hash() != library.hash()  # the box's names and units are in the hash
    library.save(tmp_path / "lib")
    assert FunnelLibrary.load(tmp_path / "lib").disturbance == car.DISTURBANCE_BOX
    with pytest.raises(ValueError, match=r"funnel 'left' holds for the disturbance bound"):
        dataclasses.replace(library, disturbance=car.DISTURBANCE_BOX.scaled(0.5))


def test_simulation_diagram_generates_the_reference():
    """The Diagram Simulator checks a funnel with: the reference fed from the primitive, so the
    undisturbed rollout from the nominal start follows the nominal."""
    from drake_funnels.rollouts.disturbances import zero
    from drake_funnels.rollouts.simulator import ClosedLoopSimulator

    problem = car.funnel_problem(car.primitive_library()["left"])
    for _ in range(2):  # a new Diagram each time: the problem keeps its own closed loop
        diagram = problem.simulation_diagram()
        assert diagram.HasInputPort("w") and not diagram.HasInputPort("r")
    times = np.linspace(0.0, 2.0, 9)
    states = ClosedLoopSimulator(diagram).rollout(
        problem.primitive.nominal_state(0.0), zero(1, 3, 2.0), times
    )
    np.testing.assert_allclose(states, problem.primitive.nominal_state(times), atol=1e-6)


def test_robots_export_the_same_functions():
    """car and drone: the same four functions, the same leading parameters."""
    import inspect

    for name in ("primitive_library", "closed_loop", "funnel_problem", "funnel_library"):
        assert name in car.__all__ and name in drone.__all__
    common = ["method", "params", "cache_dir", "progress", "step", "disturbance", "config"]
    for robot in (car, drone):
        params = list(inspect.signature(robot.funnel_library).parameters)
        assert params[: len(common)] == common, robot.__name__
        assert list(inspect.signature(robot.funnel_problem).parameters)[:4] == [
            "primitive",
            "params",
            "disturbance",
            "inlet",
        ]


def test_drone_box_sets_the_inlet_guess_and_the_cache_key():
    whole = drone.funnel_problem(disturbance=drone.DISTURBANCE_BOX)
    np.testing.assert_allclose(
        whole.inlet.hi - whole.inlet.lo, 2 * drone.inlet_guess(1.0), rtol=1e-12
    )
    assert drone.library_cache_path(disturbance=drone.DISTURBANCE_BOX) == (
        drone.library_cache_path(disturbance_fraction=1.0)
    )
    assert drone.library_cache_path() != drone.library_cache_path(disturbance_fraction=1.0)
    with pytest.raises(ValueError, match=r"either disturbance or disturbance_fraction"):
        drone.library_cache_path(disturbance=drone.DISTURBANCE_BOX, disturbance_fraction=0.5)
    with pytest.raises(ValueError, match=r"inside the paper's"):
        drone.box_fraction(drone.DISTURBANCE_BOX.scaled(0.5).__class__([0.2] * 6))
