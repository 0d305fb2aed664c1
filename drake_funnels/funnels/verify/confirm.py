"""The worst cases rerun on the real Drake Diagram with ``Simulator`` (``confirm_worst_cases``):
fixed-step RK3 at the twin's step and Drake's error-controlled RK3."""

from __future__ import annotations

import numpy as np

from drake_funnels.funnels.verify.report import WorstCase
from drake_funnels.funnels.verify.tally import Tally
from drake_funnels.rollouts.simulator import (
    ERROR_CONTROLLED,
    ClosedLoopSimulator,
    IntegratorSettings,
)

#: Simulators built from Diagrams passed in (a Diagram can be built into one Simulator only).
_SIMULATORS: dict[int, tuple[object, ClosedLoopSimulator]] = {}


def simulator_for(closed_loop) -> ClosedLoopSimulator:
    """A ClosedLoopSimulator for a Diagram (built once per Diagram and reused), a
    ClosedLoopSimulator itself, or a zero-argument callable returning a fresh Diagram."""
    if isinstance(closed_loop, ClosedLoopSimulator):
        return closed_loop
    if callable(closed_loop) and not hasattr(closed_loop, "GetInputPort"):
        return ClosedLoopSimulator(closed_loop())
    held = _SIMULATORS.get(id(closed_loop))
    if held is None or held[0] is not closed_loop:
        held = (closed_loop, ClosedLoopSimulator(closed_loop))
        _SIMULATORS[id(closed_loop)] = held
    return held[1]


def confirm_worst_cases(
    worst: list[WorstCase], diagram, tally: Tally, step: float, simulate
) -> None:
    """Reruns each worst case on the Diagram with the fixed-step Simulator (the twin's scheme and
    step) and with Drake's error-controlled RK3; fills in their margins and their largest state
    difference from the twin."""
    if not worst:
        return
    x0 = np.array([w.initial_state for w in worst])
    twin = np.concatenate([simulate(x0[i : i + 1], w.signal()) for i, w in enumerate(worst)])
    sim = simulator_for(diagram)
    for settings, name in (
        (IntegratorSettings("runge_kutta3", step), "simulator"),
        (ERROR_CONTROLLED, "error_controlled"),
    ):
        sim.settings = settings
        for i, case in enumerate(worst):
            states = sim.rollout(case.initial_state, case.signal(), tally.times)
            upper, lower = tally.face_margins(states)
            setattr(case, f"{name}_margin", float(np.minimum(upper, lower).min()))
            setattr(case, f"{name}_difference", float(np.abs(states - twin[i]).max()))
