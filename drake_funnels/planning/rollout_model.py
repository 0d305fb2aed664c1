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
        reference_as_input=True)`` (e.g. ``car.closed_loop``). Closed loops that are the same
        function (the reference is an input, so usually all of them) share one numpy function:
        lambdify takes ~1 s for the car, ~20 s for the drone, once per process: build once."""
        prims = tuple(library)
        dyn = tuple(
            ClosedLoopDynamics.from_diagram(closed_loop(p, reference_as_input=True)) for p in prims
        )
        for k, d in enumerate(dyn):
            same = next((e for e in dyn[:k] if e.same_function_as(d)), None)
            if same is not None:
                d.share_numpy_function(same)
            else:
                d.numpy_function()  # lambdify now, not inside the first rollout
        return cls(prims, dyn, step)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.primitives)

    @property
    def shared_dynamics(self) -> bool:
        """Whether every primitive's closed loop is one function f(x, w, r) (``build`` found
        them the same): rollouts of all primitives then run as one batch."""
        first = self.dynamics[0]
        return all(first.shares_numpy_function_with(d) for d in self.dynamics)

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
        if self.shared_dynamics and len(decision):
            out = simulate_batch(
                self.dynamics[0],
                [p.reference for p in self.primitives],
                x0,
                disturbance,
                self.duration,
                self.step,
                reference_index=decision,
            )
            return out.times, out.states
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


def check_sampled_on_funnel_grids(step: float, funnels, names: Sequence[str]) -> None:
    """Raises unless every time of every funnel's grid is a twin sample time (a multiple of
    ``step`` [s]): a rollout step then lies inside one funnel interval, which the scenarios'
    ``c <= C`` argument needs (a step straddling two intervals may leave both boxes)."""
    for name in names:
        times = np.asarray(funnels[name].times, dtype=float)
        ratio = times / step
        if np.any(np.abs(ratio - np.round(ratio)) > 1e-9 * np.maximum(1.0, np.abs(ratio))):
            raise ValueError(
                f"funnel {name!r}'s time grid is not on the twin's {step!r} s samples: rollouts "
                "would not be checked interval by interval (c <= C needs it); use a twin step "
                "that divides the funnel's"
            )


def end_displacements(primitives: Sequence[MotionPrimitive]) -> np.ndarray:
    """(J, 3) the first three components of each primitive's end displacement (local frame)."""
    out = []
    for p in primitives:
        d = np.asarray(p.end_displacement, dtype=float).reshape(-1)
        if d.size < 3 or not np.all(np.isfinite(d)):
            raise ValueError(f"primitive {p.name!r} end_displacement must be finite (x, y, theta)")
        out.append(d[:3])
    return np.stack(out)


def pad_pose(pose: np.ndarray, n: int) -> np.ndarray:
    """``pose`` (..., 3) as a state offset (..., n): the pose in the first three components,
    zeros after (anchors and end displacements translate the first three components)."""
    pose = np.asarray(pose, dtype=float)
    return np.concatenate([pose, np.zeros(pose.shape[:-1] + (n - pose.shape[-1],))], axis=-1)


def start_state(primitives: Sequence[MotionPrimitive]) -> np.ndarray:
    """(n,) the nominal state at t = 0 of the first primitive (local frame): the default
    initial state of a plan (composable primitives share it up to their funnels' inlets)."""
    return np.asarray(primitives[0].nominal_state(0.0), dtype=float).reshape(-1)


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
