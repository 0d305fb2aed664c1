"""Reference rollouts with Drake's ``Simulator`` on the real closed-loop Diagram."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.systems.analysis import ResetIntegratorFromFlags, Simulator
from pydrake.systems.framework import Diagram

from drake_funnels.checks import is_positive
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

    def __post_init__(self):
        if not isinstance(self.scheme, str) or not self.scheme:
            raise ValueError(
                f"IntegratorSettings.scheme must be an integrator name, got {self.scheme!r}"
            )
        if not is_positive(self.max_step):
            raise ValueError(
                f"IntegratorSettings.max_step must be positive and finite, got {self.max_step!r}"
            )
        if not isinstance(self.fixed_step, bool | np.bool_):
            raise ValueError(
                f"IntegratorSettings.fixed_step must be a bool, got {self.fixed_step!r}"
            )
        if self.accuracy is not None and not is_positive(self.accuracy):
            raise ValueError(
                f"IntegratorSettings.accuracy must be None or positive and finite, got "
                f"{self.accuracy!r}"
            )


#: Drake's default error-controlled integrator (RK3, accuracy 1e-6 for the nominal test).
ERROR_CONTROLLED = IntegratorSettings("runge_kutta3", 0.01, fixed_step=False, accuracy=1e-6)


class ClosedLoopSimulator:
    """Simulates one closed-loop Diagram (port "w" driven by a disturbance signal) and reads
    port "x" at requested times. Build once, call ``rollout`` many times.

    The signal is piecewise constant, so each of its segments is integrated on its own, with
    port "w" fixed to the segment's value (``FixValue``) and the Simulator advanced to the
    next switch: no integrator step straddles a switch, nor evaluates the dynamics at a stage
    on the far side of one (with a ``TrajectorySource`` the last RK stage of the step before a
    switch would read the new value: an error of first order in the step at every switch)."""

    def __init__(self, closed_loop: Diagram, settings: IntegratorSettings | None = None):
        self.settings = settings if settings is not None else IntegratorSettings()
        self._simulator = Simulator(closed_loop)
        self._context = self._simulator.get_mutable_context()
        self._w = closed_loop.GetInputPort("w")
        self._x = closed_loop.GetOutputPort("x")
        self._num_disturbances = self._w.size()

    def rollout(
        self,
        x0: np.ndarray,
        disturbance: PiecewiseConstantDisturbance,
        times: np.ndarray,
        index: int = 0,
    ) -> np.ndarray:
        """States (len(times), n) of the closed loop from x0 under signal ``index`` (a single
        signal serves every index)."""
        x0 = np.asarray(x0, dtype=float)
        num_states = self._context.num_continuous_states()
        if x0.shape != (num_states,):
            raise ValueError(f"x0 must have shape ({num_states},), got {x0.shape}")
        if not np.all(np.isfinite(x0)):
            (i,) = np.flatnonzero(~np.isfinite(x0))[:1]
            raise ValueError(f"x0 must be finite, got x0[{i}] = {float(x0[i])!r}")
        times = np.asarray(times, dtype=float)
        if times.ndim != 1:
            raise ValueError(f"times must be a vector, got shape {times.shape}")
        if not np.all(np.isfinite(times)) or np.any(times < 0):
            (i,) = np.flatnonzero(~(np.isfinite(times) & (times >= 0)))[:1]
            raise ValueError(f"times must be finite and >= 0, got times[{i}] = {float(times[i])!r}")
        if np.any(np.diff(times) < 0):
            (i,) = np.flatnonzero(np.diff(times) < 0)[:1]
            raise ValueError(
                f"times must be non-decreasing (the simulator only runs forward), got "
                f"times[{i + 1}] = {float(times[i + 1])!r} after times[{i}] = {float(times[i])!r}"
            )
        if disturbance.num_disturbances != self._num_disturbances:
            raise ValueError(
                f"disturbance has {disturbance.num_disturbances} components, port 'w' has "
                f"{self._num_disturbances}"
            )
        if disturbance.num_rollouts > 1 and not 0 <= index < disturbance.num_rollouts:
            raise ValueError(
                f"index {index} is out of range for {disturbance.num_rollouts} signals"
            )
        signal = disturbance.values[index if disturbance.num_rollouts > 1 else 0]
        breaks = disturbance.breaks
        segment = disturbance.segment(0.0)
        self._context.SetTime(0.0)
        self._context.SetContinuousState(x0)
        self._w.FixValue(self._context, signal[segment])
        s = self.settings
        integrator = ResetIntegratorFromFlags(self._simulator, s.scheme, s.max_step)
        if s.fixed_step:
            integrator.set_fixed_step_mode(True)
        elif s.accuracy is not None:
            integrator.set_target_accuracy(s.accuracy)
        self._simulator.Initialize()
        out = np.empty((len(times), len(x0)))
        for i, t in enumerate(times):
            # Switches up to t: finish the segment, then hold the next one's value.
            while segment + 1 < len(signal) and breaks[segment + 1] <= t:
                segment += 1
                if breaks[segment] > self._context.get_time():
                    self._simulator.AdvanceTo(float(breaks[segment]))
                self._w.FixValue(self._context, signal[segment])
            if t > self._context.get_time():
                self._simulator.AdvanceTo(float(t))
            out[i] = self._x.Eval(self._context)
        return out
