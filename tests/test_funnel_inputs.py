"""A funnel is refused, with an error naming the bad value, when its problem is inconsistent:
a primitive whose duration runs past its trajectories, trajectories that do not start at 0, a
nominal that is not the reference's, a nominal map in numpy, a system without an Expression
form, a NaN setting.

Budget: ~10 s (the car's symbolic error dynamics once; no funnel is propagated).
"""

from __future__ import annotations

import dataclasses
import unittest

import numpy as np
import sympy
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.trajectories import PiecewisePolynomial

from drake_funnels.funnels import interval
from drake_funnels.funnels.validation import check_nominal_follows_reference
from drake_funnels.primitives.lane_change import LaneChangeConfig, lane_change_library
from drake_funnels.robots import car
from drake_funnels.systems.symbolic_dynamics import ClosedLoopDynamics

KEEP = car.primitive_library()["keep"]


def _shifted(traj: PiecewisePolynomial, offset) -> PiecewisePolynomial:
    """``traj`` plus a constant vector ``offset``."""
    breaks = traj.get_segment_times()
    values = np.stack([np.asarray(traj.value(t)).reshape(-1) for t in breaks], axis=1)
    return PiecewisePolynomial.FirstOrderHold(breaks, values + np.reshape(offset, (-1, 1)))


class TestMotionPrimitive(unittest.TestCase):
    def test_duration_past_the_trajectories_is_refused(self):
        with self.assertRaisesRegex(ValueError, r"duration = 4\.0 s runs past the end"):
            dataclasses.replace(KEEP, duration=4.0)

    def test_trajectories_must_start_at_zero(self):
        late = KEEP.state_trajectory.Clone()
        late.shiftRight(1.0)
        with self.assertRaisesRegex(ValueError, r"state_trajectory starts at t = 1\.0 s"):
            dataclasses.replace(KEEP, state_trajectory=late)

    def test_end_displacement_must_be_the_nominal_change(self):
        with self.assertRaisesRegex(ValueError, r"end_displacement\[1\] = 4\.0 is not"):
            dataclasses.replace(KEEP, end_displacement=np.array([20.0, 4.0, 0.0]))
        with self.assertRaisesRegex(ValueError, "end_displacement has 2 entries"):
            dataclasses.replace(KEEP, end_displacement=np.zeros(2))

    def test_times_outside_the_primitive_are_refused(self):
        for t in (float("nan"), 2.5, -0.1, [0.0, 1.0, 3.0]):
            for evaluate in (KEEP.nominal_state, KEEP.nominal_input, KEEP.reference):
                with self.assertRaisesRegex(ValueError, r"defined on \[0, 2\.0\] s, got t = "):
                    evaluate(t)
        np.testing.assert_allclose(KEEP.nominal_state(2.0), [20.0, 0.0, 0.0], atol=1e-12)

    def test_times_at_the_ends_up_to_rounding_are_accepted(self):
        end = KEEP.nominal_state(np.float64(2.0) + 1e-12)
        np.testing.assert_allclose(end, KEEP.nominal_state(2.0), atol=1e-9)
        grid = (1.0 / 256.0) * np.arange(513)  # k h, as the interval method's grid
        self.assertEqual(KEEP.reference(grid).shape, (513, KEEP.num_reference))

    def test_a_shorter_primitive_on_longer_trajectories_is_accepted(self):
        half = KEEP.duration / 2
        shorter = dataclasses.replace(
            KEEP,
            duration=half,
            end_displacement=KEEP.nominal_state(half) - KEEP.nominal_state(0.0),
        )
        self.assertEqual(shorter.duration, half)


class TestFunnelProblem(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        dynamics = ClosedLoopDynamics.from_diagram(car.closed_loop(KEEP, reference_as_input=True))
        cls.dynamics = dynamics
        cls.problem = car.funnel_problem(KEEP)

    def _funnel(self, primitive, config=None):
        return interval.compute_interval_funnel(self.problem.with_primitive(primitive), config)

    def test_a_nominal_off_the_reference_is_refused(self):
        off = dataclasses.replace(
            KEEP, state_trajectory=_shifted(KEEP.state_trajectory, [0.0, 0.5, 0.0])
        )
        with self.assertRaisesRegex(ValueError, r"at t = 0 s: x\[1\] = 0\.5, x_nom\(r\(t\)\)\[1\]"):
            self._funnel(off)

    def test_a_spline_through_samples_is_checked_at_its_knots(self):
        # 7 samples: knots every 1/3 s; between them the cubic is ~4e-3 m off x_nom(r(t)).
        spline = lane_change_library(LaneChangeConfig(samples=7))["left"]
        check_nominal_follows_reference(spline, car.nominal_state_from_reference)
        with self.assertRaisesRegex(ValueError, r"at t = 0\.25 s: x\[1\]"):
            check_nominal_follows_reference(
                spline, car.nominal_state_from_reference, np.linspace(0.0, 2.0, 9)
            )

    def test_numpy_functions_in_the_nominal_map_are_explained(self):
        def numpy_map(r):
            return [r[0], r[1], np.arctan2(r[3], r[2])]

        with self.assertRaisesRegex(TypeError, r"SymPy expressions.*sympy\.sin"):
            interval.prepare_error_dynamics(self.dynamics, numpy_map)
        sympy_map = [r for r in sympy.symbols("r0:4")]
        with self.assertRaisesRegex(ValueError, "nominal_map returned 4 states"):
            interval.prepare_error_dynamics(self.dynamics, lambda r: sympy_map)

    def test_nan_settings_are_refused(self):
        with self.assertRaisesRegex(ValueError, "tube_margin must be positive, got nan"):
            interval.IntervalFunnelConfig(tube_margin=float("nan"))
        with self.assertRaisesRegex(ValueError, "max_passes must be an integer >= 1, got 0"):
            interval.IntervalFunnelConfig(max_passes=0)


class _PlainDecay(LeafSystem):
    """x' = -x + w, a plain (not scalar-convertible) LeafSystem."""

    def __init__(self):
        super().__init__()
        state = self.DeclareContinuousState(1)
        self.DeclareVectorInputPort("w", 1)
        self.DeclareStateOutputPort("x", state)

    def DoCalcTimeDerivatives(self, context, derivatives):
        x = context.get_continuous_state_vector().CopyToVector()
        derivatives.get_mutable_vector().SetFromVector(-x + self.get_input_port(0).Eval(context))


class TestSymbolicForm(unittest.TestCase):
    def test_a_plain_leaf_system_is_named(self):
        builder = DiagramBuilder()
        plant = builder.AddSystem(_PlainDecay())
        plant.set_name("decay")
        builder.ExportInput(plant.get_input_port(0), "w")
        builder.ExportOutput(plant.get_output_port(0), "x")
        diagram = builder.Build()
        with self.assertRaisesRegex(TypeError, r"'decay' \(_PlainDecay\).*TemplateSystem"):
            ClosedLoopDynamics.from_diagram(diagram)


if __name__ == "__main__":
    unittest.main()
