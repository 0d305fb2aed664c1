"""The batched twin's rollout model: every primitive of one closed loop in one batch gives, bit
for bit, what rolling each primitive apart gives; bad reference indices and twin steps off the
funnels' grids are refused (budget: ~10 s, the car's twin)."""

import numpy as np
import pytest

from drake_funnels.planning.rollout_model import RolloutModel, check_sampled_on_funnel_grids
from drake_funnels.robots import car
from drake_funnels.rollouts import disturbances
from drake_funnels.rollouts.twin import DEFAULT_STEP, simulate_batch
from drake_funnels.systems.symbolic_dynamics import ClosedLoopDynamics

LIBRARY = car.primitive_library()


def _separate_model() -> RolloutModel:
    """One lambdified function per primitive: rollouts grouped by primitive."""
    dynamics = []
    for p in LIBRARY:
        d = ClosedLoopDynamics.from_diagram(car.closed_loop(p, reference_as_input=True))
        d.numpy_function()
        dynamics.append(d)
    return RolloutModel(tuple(LIBRARY), tuple(dynamics))


def test_one_batch_equals_one_batch_per_primitive():
    shared = RolloutModel.build(LIBRARY, car.closed_loop)
    separate = _separate_model()
    assert shared.shared_dynamics and not separate.shared_dynamics
    rng = np.random.default_rng(0)
    decision = rng.integers(0, len(LIBRARY), 25)
    x0 = rng.normal(0.0, 0.05, (25, 3))
    w = disturbances.uniform_random(
        25, car.DISTURBANCE_BOX.half_widths, 2.0, 0.5, np.random.default_rng(1)
    )
    t_a, a = shared.simulate(decision, x0, w)
    t_b, b = separate.simulate(decision, x0, w)
    np.testing.assert_array_equal(t_a, t_b)
    np.testing.assert_array_equal(a, b)
    # The closed loops of different primitives are found to be one function; another system
    # is not.
    first, second = separate.dynamics[0], separate.dynamics[1]
    assert first.same_function_as(second)
    from drake_funnels.robots import drone

    other = ClosedLoopDynamics.from_diagram(
        drone.closed_loop(drone.primitive_library()[0], reference_as_input=True)
    )
    assert not first.same_function_as(other)


def test_bad_reference_index_is_refused():
    d = RolloutModel.build(LIBRARY, car.closed_loop).dynamics[0]
    w = disturbances.zero(2, 3, 2.0)
    refs = [p.reference for p in LIBRARY]
    with pytest.raises(ValueError, match=r"reference_index must lie in \[0, 3\)"):
        simulate_batch(d, refs, np.zeros((2, 3)), w, 2.0, reference_index=np.array([0, 3]))
    with pytest.raises(ValueError, match="integers"):
        simulate_batch(d, refs, np.zeros((2, 3)), w, 2.0, reference_index=np.array([0.0, 1.0]))


def test_twin_samples_must_hold_every_funnel_grid_time():
    funnels = car.funnel_library()
    names = [p.name for p in LIBRARY]
    check_sampled_on_funnel_grids(DEFAULT_STEP, funnels, names)  # the car's: 1/256 s both
    check_sampled_on_funnel_grids(DEFAULT_STEP / 2, funnels, names)  # a finer twin is fine
    with pytest.raises(ValueError, match="not on the twin's"):
        check_sampled_on_funnel_grids(2 * DEFAULT_STEP, funnels, names)
