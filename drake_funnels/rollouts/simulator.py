"""Reference rollouts with Drake's ``Simulator`` on the real closed-loop Diagram."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.systems.analysis import ResetIntegratorFromFlags, Simulator
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import TrajectorySource
from pydrake.trajectories import PiecewisePolynomial

from drake_funnels.rollouts.disturbances import PiecewiseConstantDisturbance


@dataclass(frozen=True)
class IntegratorSettings:
    """How the Simulator integrates.

    Attributes:
        scheme: a Drake integrator name ("runge_kutta2", "runge_kutta3", ...).
        max_step: maximum (or, with ``fixed_step``, the) step size [s].
        fixed_step: turn error control off (Drake's ``set_fixed_step_mode``).
        accuracy: target accuracy for error-controlled integration.
    """

    scheme: str = "runge_kutta3"
    max_step: float = 1.0 / 256.0
    fixed_step: bool = True
    accuracy: float | None = None


#: Drake's default error-controlled integrator (RK3, accuracy 1e-6 for the nominal test).
ERROR_CONTROLLED = IntegratorSettings("runge_kutta3", 0.01, fixed_step=False, accuracy=1e-6)


class ClosedLoopSimulator:
    """Simulates one closed-loop Diagram (port "w" driven by a disturbance signal) and reads
    port "x" at requested times. Build once, call ``rollout`` many times."""

    def __init__(self, closed_loop: Diagram, settings: IntegratorSettings | None = None):
        self.settings = settings if settings is not None else IntegratorSettings()
        builder = DiagramBuilder()
        self._loop = builder.AddSystem(closed_loop)
        d = closed_loop.GetInputPort("w").size()
        self._source = builder.AddSystem(
            TrajectorySource(PiecewisePolynomial(np.zeros((d, 1))), output_derivative_order=0)
        )
        builder.Connect(self._source.get_output_port(), self._loop.GetInputPort("w"))
        self._diagram = builder.Build()
        self._simulator = Simulator(self._diagram)
        self._context = self._simulator.get_mutable_context()
        self._loop_context = self._loop.GetMyMutableContextFromRoot(self._context)
        self._num_disturbances = d

    def rollout(
        self,
        x0: np.ndarray,
        disturbance: PiecewiseConstantDisturbance,
        times: np.ndarray,
        index: int = 0,
    ) -> np.ndarray:
        """States (len(times), n) of the closed loop from x0 under signal ``index``."""
        x0 = np.asarray(x0, dtype=float)
        if disturbance.num_disturbances != self._num_disturbances:
            raise ValueError(
                f"disturbance has {disturbance.num_disturbances} components, port 'w' has "
                f"{self._num_disturbances}"
            )
        self._source.UpdateTrajectory(disturbance.trajectory(index))
        self._context.SetTime(0.0)
        self._context.SetContinuousState(x0)
        s = self.settings
        integrator = ResetIntegratorFromFlags(self._simulator, s.scheme, s.max_step)
        if s.fixed_step:
            integrator.set_fixed_step_mode(True)
        elif s.accuracy is not None:
            integrator.set_target_accuracy(s.accuracy)
        self._simulator.Initialize()
        out = np.empty((len(times), len(x0)))
        for i, t in enumerate(times):
            if t > self._context.get_time():
                self._simulator.AdvanceTo(float(t))
            out[i] = self._loop.GetOutputPort("x").Eval(self._loop_context)
        return out
