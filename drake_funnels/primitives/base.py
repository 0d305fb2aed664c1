"""Motion primitives: a nominal trajectory a tracking controller follows, and libraries of them.

Every primitive lives in its own *primitive-local frame*: the origin is the primitive's nominal
start, and (for ground vehicles) x points along the road. A planner places a primitive by
translating this frame to the previous primitive's nominal end.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
from pydrake.trajectories import PiecewisePolynomial

#: Slack on the trajectories' start and end times [s] (relative to the duration at the end).
_TIME_TOLERANCE = 1e-9


@dataclass(frozen=True)
class MotionPrimitive:
    """One motion primitive.

    Attributes:
        name: short identifier ("left", "keep", ...).
        duration: length of the primitive [s]; trajectories are defined on [0, duration].
        state_trajectory: nominal state x(t) in the primitive-local frame.
        input_trajectory: nominal feed-forward input u(t) recovered by differential flatness.
        reference_trajectory: the flat outputs the tracking controller follows. The controller
            reads them together with their first ``reference_derivative_order`` derivatives.
        reference_derivative_order: how many derivatives of the flat outputs the controller uses.
        end_displacement: nominal end state minus nominal start state (local frame). The next
            primitive is anchored at the nominal end.
    """

    name: str
    duration: float
    state_trajectory: PiecewisePolynomial
    input_trajectory: PiecewisePolynomial
    reference_trajectory: PiecewisePolynomial
    reference_derivative_order: int
    end_displacement: np.ndarray = field(repr=False)

    def __post_init__(self):
        if not (isinstance(self.name, str) and self.name):
            raise ValueError(f"MotionPrimitive.name must be a non-empty string, got {self.name!r}")
        if not (np.isfinite(self.duration) and self.duration > 0):
            raise ValueError(f"MotionPrimitive.duration must be positive, got {self.duration!r}")
        order = self.reference_derivative_order
        if isinstance(order, bool) or not (isinstance(order, int | np.integer) and order >= 0):
            raise ValueError(f"reference_derivative_order must be an integer >= 0, got {order!r}")
        # The trajectories must be defined on the primitive's whole time interval [0, duration]:
        # evaluated outside it a PiecewisePolynomial extrapolates its last piece silently.
        for label in ("state_trajectory", "input_trajectory", "reference_trajectory"):
            traj = getattr(self, label)
            if not all(hasattr(traj, a) for a in ("start_time", "end_time", "value", "rows")):
                raise TypeError(
                    f"MotionPrimitive({self.name!r}).{label} must be a pydrake Trajectory "
                    f"(e.g. PiecewisePolynomial), got {type(traj).__name__}"
                )
            start, end = traj.start_time(), traj.end_time()
            if abs(start) > _TIME_TOLERANCE:
                raise ValueError(
                    f"MotionPrimitive({self.name!r}).{label} starts at t = {start!r} s; a "
                    "primitive's trajectories start at t = 0 in its local time (shift the "
                    "trajectory, e.g. PiecewisePolynomial.shiftRight)"
                )
            if end < self.duration - _TIME_TOLERANCE * max(1.0, self.duration):
                raise ValueError(
                    f"MotionPrimitive({self.name!r}).duration = {self.duration!r} s runs past "
                    f"the end of its {label} (t = {end!r} s): the funnel would follow an "
                    "extrapolated trajectory"
                )
        n = self.state_trajectory.rows()
        displacement = np.asarray(self.end_displacement, dtype=float).reshape(-1)
        if displacement.size != n:
            raise ValueError(
                f"MotionPrimitive({self.name!r}).end_displacement has {displacement.size} "
                f"entries, the state trajectory {n}"
            )
        expected = self.nominal_state(self.duration) - self.nominal_state(0.0)
        off = np.abs(displacement - expected) > 1e-6 * (1.0 + np.abs(expected))
        if not np.all(np.isfinite(displacement)) or off.any():
            i = int(np.flatnonzero(off | ~np.isfinite(displacement))[0])
            raise ValueError(
                f"MotionPrimitive({self.name!r}).end_displacement[{i}] = "
                f"{float(displacement[i])!r} is not the nominal state's change over the "
                "primitive, x(duration) - x(0) = "
                f"{float(expected[i])!r} (the next primitive is anchored at the nominal end)"
            )

    @property
    def num_states(self) -> int:
        return self.state_trajectory.rows()

    @property
    def num_reference(self) -> int:
        """Size of the controller's reference input: flat outputs and their derivatives."""
        return self.reference_trajectory.rows() * (self.reference_derivative_order + 1)

    def nominal_state(self, t: float | np.ndarray) -> np.ndarray:
        """Nominal state at time(s) t [s] in [0, duration]; shape (n,) for a scalar t, else
        (len(t), n)."""
        return _eval(self.state_trajectory, self._check_times(t))

    def nominal_input(self, t: float | np.ndarray) -> np.ndarray:
        """Nominal feed-forward input at time(s) t [s] in [0, duration]."""
        return _eval(self.input_trajectory, self._check_times(t))

    def reference(self, t: float | np.ndarray) -> np.ndarray:
        """Controller reference at time(s) t [s] in [0, duration]: flat outputs stacked with
        their derivatives."""
        t = self._check_times(t)
        ts = np.atleast_1d(np.asarray(t, dtype=float))
        out = np.empty((ts.size, self.num_reference))
        k = self.reference_trajectory.rows()
        for order in range(self.reference_derivative_order + 1):
            traj = (
                self.reference_trajectory
                if order == 0
                else (self.reference_trajectory.derivative(order))
            )
            out[:, order * k : (order + 1) * k] = _eval(traj, ts).reshape(ts.size, k)
        return out[0] if np.ndim(t) == 0 else out

    def _check_times(self, t):
        """``t`` as given, after checking that every time is finite and in [0, duration]
        (a trajectory evaluated outside its primitive extrapolates silently; NaN aborts)."""
        ts = np.asarray(t, dtype=float)
        slack = _TIME_TOLERANCE * max(1.0, self.duration)
        bad = ~np.isfinite(ts) | (ts < -slack) | (ts > self.duration + slack)
        if bad.any():
            value = float(ts.reshape(-1)[np.flatnonzero(bad.reshape(-1))[0]])
            raise ValueError(
                f"primitive {self.name!r} is defined on [0, {self.duration!r}] s, got t = {value!r}"
            )
        return t


def _eval(traj: PiecewisePolynomial, t) -> np.ndarray:
    if np.ndim(t) == 0:
        return np.asarray(traj.value(float(t))).reshape(-1)
    ts = np.asarray(t, dtype=float)
    return np.stack([np.asarray(traj.value(ti)).reshape(-1) for ti in ts])


class PrimitiveLibrary(Sequence):
    """An ordered collection of primitives, indexable by position or by name."""

    def __init__(self, primitives: Sequence[MotionPrimitive]):
        primitives = list(primitives)
        if not primitives:
            raise ValueError("a PrimitiveLibrary needs at least one primitive")
        names = [p.name for p in primitives]
        if len(set(names)) != len(names):
            raise ValueError(f"primitive names must be unique, got {names}")
        self._primitives = primitives
        self._index = {p.name: i for i, p in enumerate(primitives)}

    @property
    def names(self) -> list[str]:
        return [p.name for p in self._primitives]

    def index(self, name: str) -> int:  # type: ignore[override]
        try:
            return self._index[name]
        except KeyError:
            raise KeyError(f"no primitive named {name!r}; the library has {self.names}") from None

    def __getitem__(self, key):
        if isinstance(key, str):
            return self._primitives[self.index(key)]
        return self._primitives[key]

    def __len__(self) -> int:
        return len(self._primitives)

    def __iter__(self) -> Iterator[MotionPrimitive]:
        return iter(self._primitives)

    def __repr__(self) -> str:
        return f"PrimitiveLibrary({self.names})"


def check_primitive(primitive) -> MotionPrimitive:
    """``primitive`` if it is a MotionPrimitive, else a TypeError naming what it is."""
    if not isinstance(primitive, MotionPrimitive):
        raise TypeError(f"closed_loop expects a MotionPrimitive, got {type(primitive).__name__}")
    return primitive
