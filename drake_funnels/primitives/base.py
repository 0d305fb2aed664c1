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
        if not self.name:
            raise ValueError("MotionPrimitive.name must be a non-empty string")
        if not (np.isfinite(self.duration) and self.duration > 0):
            raise ValueError(f"MotionPrimitive.duration must be positive, got {self.duration!r}")
        if self.reference_derivative_order < 0:
            raise ValueError(
                f"reference_derivative_order must be >= 0, got {self.reference_derivative_order!r}"
            )

    @property
    def num_states(self) -> int:
        return self.state_trajectory.rows()

    @property
    def num_reference(self) -> int:
        """Size of the controller's reference input: flat outputs and their derivatives."""
        return self.reference_trajectory.rows() * (self.reference_derivative_order + 1)

    def nominal_state(self, t: float | np.ndarray) -> np.ndarray:
        """Nominal state at time(s) t [s]; shape (n,) for a scalar t, else (len(t), n)."""
        return _eval(self.state_trajectory, t)

    def nominal_input(self, t: float | np.ndarray) -> np.ndarray:
        """Nominal feed-forward input at time(s) t [s]."""
        return _eval(self.input_trajectory, t)

    def reference(self, t: float | np.ndarray) -> np.ndarray:
        """Controller reference at time(s) t: flat outputs stacked with their derivatives."""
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
