"""Your own system's funnel: examples/pendulum_funnel.py and funnels.from_diagram."""

from __future__ import annotations

import re
import runpy
from pathlib import Path

import numpy as np
import pytest
from pydrake.systems.framework import LeafSystem, LeafSystem_
from pydrake.systems.primitives import Integrator
from pydrake.systems.scalar_conversion import TemplateSystem

from drake_funnels.funnels import from_diagram, interval, verify
from drake_funnels.rollouts import disturbances
from drake_funnels.rollouts.simulator import ClosedLoopSimulator

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "pendulum_funnel.py"


@pytest.fixture(scope="module")
def example():
    return runpy.run_path(str(EXAMPLE), run_name="example")


@pytest.fixture(scope="module")
def problem(example):
    pendulum = example["DampedPendulum_"][None]()
    return pendulum, from_diagram.funnel_problem(
        pendulum, disturbance=[0.5], inlet=[0.02, 0.02], x0=[1.0, 0.0], duration=2.0
    )


def test_example_verifies_its_funnel(example, tmp_path, capsys):
    """The script computes the funnel, finds no escape in Simulator-confirmed attacks, and
    draws it."""
    assert example["main"](["--out", str(tmp_path), "--rollouts", "64"]) == 0
    out = capsys.readouterr().out
    assert "0 escapes" in out
    assert (tmp_path / "pendulum_funnel.png").stat().st_size > 1000


def test_funnel_holds_simulator_rollouts(problem):
    """Bang-bang disturbances at the box's corners, from the inlet's corners, simulated by
    Drake's Simulator on the user's own Diagram: every state stays in the funnel's box."""
    pendulum, problem = problem
    funnel = interval.compute_interval_funnel(problem)
    assert funnel.disturbance_bound.tolist() == [0.5]
    rng = np.random.default_rng(3)
    signal = disturbances.bang_bang(8, funnel.disturbance_bound, 2.0, 0.05, rng, 0.3)
    sim = ClosedLoopSimulator(pendulum)
    lo, hi = problem.inlet.bounding_box()
    times = np.linspace(0.0, 2.0, 257)
    for i in range(8):
        x0 = np.where(rng.random(2) < 0.5, lo, hi)
        states = sim.rollout(x0, signal.select(slice(i, i + 1)), times)
        assert funnel.contains(times, states).all(), i
    # The funnel is not vacuous: the disturbance spreads it, yet it stays within 0.3 rad.
    width = funnel.half_widths().max(axis=0)
    assert 0.02 < width[0] < 0.3


def test_report_of_the_verification(problem):
    _, problem = problem
    funnel = interval.compute_interval_funnel(problem)
    config = verify.VerificationConfig(num_uniform=32, num_bang_bang=32)
    report = verify.verify_problem(problem, funnel, config)
    assert report.total_escapes == 0 and report.total_rollouts > 64


def test_clear_errors_for_unusable_diagrams():
    class NumpyOnly(LeafSystem):
        def __init__(self):
            super().__init__()
            self.DeclareVectorInputPort("w", 1)
            self.DeclareStateOutputPort("x", self.DeclareContinuousState(1))

    with pytest.raises(TypeError, match=r"TemplateSystem"):
        from_diagram.funnel_problem(_as_diagram(NumpyOnly()), [0.1], [0.1], x0=[0.0], duration=1)
    with pytest.raises(ValueError, match=r"no input port 'w'"):
        from_diagram.funnel_problem(_as_diagram(Integrator(1), "u"), [0.1], [0.1], x0=[0.0])
    with pytest.raises(TypeError, match=r"closed_loop must be a Drake System or Diagram"):
        from_diagram.funnel_problem("pendulum", [0.1], [0.1], x0=[0.0])


def _as_diagram(system, port="w"):
    from pydrake.systems.framework import DiagramBuilder

    builder = DiagramBuilder()
    added = builder.AddSystem(system)
    builder.ExportInput(added.get_input_port(0), port)
    builder.ExportOutput(added.get_output_port(0), "x")
    return builder.Build()


@TemplateSystem.define("Riccati_")
def Riccati_(T):
    """x' = x^2 + w: from x(0) = x0 > 0 the solution x0 / (1 - x0 t) escapes at t = 1 / x0."""

    class Impl(LeafSystem_[T]):
        def _construct(self, converter=None):
            LeafSystem_[T].__init__(self, converter)
            self.DeclareVectorInputPort("w", 1)
            self.DeclareStateOutputPort("x", self.DeclareContinuousState(1))

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, converter=converter)

        def DoCalcTimeDerivatives(self, context, derivatives):
            x = context.get_continuous_state_vector().CopyToVector()
            w = self.get_input_port(0).Eval(context)
            derivatives.get_mutable_vector().SetFromVector([x[0] * x[0] + w[0]])

    return Impl


def test_a_blow_up_names_its_time_coordinate_and_remedy():
    """The inlet's upper edge 0.5 + 0.3 escapes at t = 1 / 0.8 = 1.25 s (sooner with the
    disturbance): the enclosure must go undefined no later, and the error says when, where
    and what to try."""
    problem = from_diagram.funnel_problem(
        Riccati_[None](), disturbance=[0.01], inlet=[0.3], x0=[0.5], duration=1.5
    )
    with np.errstate(over="ignore", invalid="ignore"):
        with pytest.raises(interval.FunnelBlowUpError) as raised:
            interval.compute_interval_funnel(problem)
    message = str(raised.value)
    found = re.search(r"at step (\d+) \(t = ([\d.]+) of 1\.5000 s\) while (\w[\w ']+);", message)
    assert found, message
    assert 1.0 < float(found[2]) <= 1.25, message
    assert "e[0]" in message and "Try a smaller" in message
