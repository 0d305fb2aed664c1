"""Simulating primitive sequences with the batched twin: the rollout model and signal windows.

A rollout of a sequence chains primitives: each starts from the previous one's final state,
expressed in the new primitive's local frame (minus the previous end displacement). The
disturbance signals are on global time; :func:`window` cuts the piece a primitive sees.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from drake_funnels.primitives.base import MotionPrimitive
from drake_funnels.rollouts.disturbances import PiecewiseConstantDisturbance
from drake_funnels.rollouts.twin import DEFAULT_STEP, check_positive_time, simulate_batch
from drake_funnels.systems.symbolic_dynamics import ClosedLoopDynamics


@dataclass(frozen=True, eq=False)
class RolloutModel:
    """What simulating a primitive sequence needs: per primitive (library order) its
    ``MotionPrimitive`` (reference, duration, end displacement) and the symbolic closed loop
    in reference-as-input form (ports "w", "x", "r") for the batched twin.

    Attributes:
        primitives: J primitives.
        dynamics: J ``ClosedLoopDynamics``.
        step: twin step [s] (fixed-step RK3, as Drake's ``runge_kutta3``).
    """

    primitives: tuple[MotionPrimitive, ...]
    dynamics: tuple[ClosedLoopDynamics, ...]
    step: float = DEFAULT_STEP

    def __post_init__(self):
        if len(self.primitives) != len(self.dynamics) or not self.primitives:
            raise ValueError(
                f"RolloutModel needs one dynamics per primitive, got {len(self.primitives)} "
                f"primitives and {len(self.dynamics)} dynamics"
            )
        durations = {p.duration for p in self.primitives}
        if len(durations) != 1:
            raise ValueError(f"all primitives must last equally long, got {sorted(durations)}")
        step = check_positive_time("RolloutModel.step", self.step)
        check_divides(step, self.primitives[0], "RolloutModel.step")
        object.__setattr__(self, "step", step)

    @classmethod
    def build(
        cls,
        library: Sequence[MotionPrimitive],
        closed_loop: Callable[..., object],
        step: float = DEFAULT_STEP,
    ) -> RolloutModel:
        """From a primitive library and its robot's ``closed_loop(primitive,
        reference_as_input=True)`` (e.g. ``car.closed_loop``). Extracting the symbolic form
        takes ~1 s per primitive (symbolic form and lambdify): build once."""
        prims = tuple(library)
        dyn = tuple(
            ClosedLoopDynamics.from_diagram(closed_loop(p, reference_as_input=True)) for p in prims
        )
        for d in dyn:
            d.numpy_function()  # lambdify now (~1 s each), not inside the first rollout
        return cls(prims, dyn, step)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.primitives)

    @property
    def duration(self) -> float:
        return self.primitives[0].duration

    def end_displacements(self) -> np.ndarray:
        """(J, 3) nominal end minus nominal start of each primitive, local frame."""
        return end_displacements(self.primitives)

    def simulate(
        self,
        decision: np.ndarray,
        x0: np.ndarray,
        disturbance: PiecewiseConstantDisturbance,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Simulates R rollouts of one primitive each, grouped by primitive.

        Args:
            decision: (R,) primitive index of each rollout (>= 0).
            x0: (R, n) initial states, each in its primitive's local frame.
            disturbance: R signals on [0, duration] (local time).

        Returns:
            (times (T+1,) local [s], states (R, T+1, n) local frame).
        """
        decision = np.asarray(decision)
        x0 = np.asarray(x0, dtype=float)
        if disturbance.num_rollouts != len(decision):
            raise ValueError(
                f"need one disturbance signal per rollout ({len(decision)}), got "
                f"{disturbance.num_rollouts}"
            )
        num_steps = int(round(self.duration / self.step))
        states = np.empty((len(decision), num_steps + 1, x0.shape[1]))
        times = None
        for j, (prim, dyn) in enumerate(zip(self.primitives, self.dynamics, strict=True)):
            rows = np.flatnonzero(decision == j)
            if rows.size == 0:
                continue
            out = simulate_batch(
                dyn, prim.reference, x0[rows], disturbance.select(rows), prim.duration, self.step
            )
            states[rows] = out.states
            times = out.times
        if times is None:
            times = self.step * np.arange(num_steps + 1)
        return times, states


def check_divides(step: float, primitive: MotionPrimitive, name: str) -> int:
    """The number of steps in ``primitive``'s duration; a ValueError naming ``name`` unless
    it is whole."""
    num = int(round(primitive.duration / step))
    if num < 1 or abs(num * step - primitive.duration) > 1e-12:
        raise ValueError(
            f"{name} = {step!r} s must divide the duration {primitive.duration!r} s of "
            f"primitive {primitive.name!r}"
        )
    return num


def end_displacements(primitives: Sequence[MotionPrimitive]) -> np.ndarray:
    """(J, 3) the first three components of each primitive's end displacement (local frame)."""
    out = []
    for p in primitives:
        d = np.asarray(p.end_displacement, dtype=float).reshape(-1)
        if d.size < 3 or not np.all(np.isfinite(d)):
            raise ValueError(f"primitive {p.name!r} end_displacement must be finite (x, y, theta)")
        out.append(d[:3])
    return np.stack(out)


def window(
    disturbance: PiecewiseConstantDisturbance, t0: float, duration: float
) -> PiecewiseConstantDisturbance:
    """The signals on [t0, t0 + duration], shifted to start at local time 0 (values and
    switch times unchanged; past the last break the last value holds, as in ``disturbance``)."""
    b = disturbance.breaks
    first = disturbance.segment(t0)
    inner = b[(b > t0) & (b < t0 + duration)]
    breaks = np.concatenate([[0.0], inner - t0, [duration]])
    values = disturbance.values[:, first : first + len(breaks) - 1]
    if values.shape[1] < len(breaks) - 1:  # the signal ended: hold its last value
        pad = len(breaks) - 1 - values.shape[1]
        values = np.concatenate([values, np.repeat(values[:, -1:], pad, axis=1)], axis=1)
    return PiecewiseConstantDisturbance(breaks, values)
