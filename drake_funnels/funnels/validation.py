"""Input checks shared by the funnel methods."""

from __future__ import annotations

import numpy as np

from drake_funnels.primitives.base import MotionPrimitive


def check_funnel_problem(
    primitive: MotionPrimitive,
    n: int,
    d: int,
    k: int,
    gamma: np.ndarray,
    inlet_dim: int,
    step: float,
) -> np.ndarray:
    """Checks that the primitive, disturbance bound and inlet fit a closed loop with n states,
    d disturbances and k reference entries, and that the duration is a whole number of steps.
    Returns the time grid (K+1,) [s]."""
    if gamma.size != d:
        raise ValueError(f"disturbance bound has {gamma.size} entries, the closed loop has {d}")
    if inlet_dim != n:
        raise ValueError(f"inlet has {inlet_dim} dimensions, the closed loop has {n}")
    if primitive.num_reference != k:
        raise ValueError(
            f"primitive reference has {primitive.num_reference} entries, port 'r' has {k}"
        )
    num_steps = int(round(primitive.duration / step))
    if num_steps < 1 or abs(num_steps * step - primitive.duration) > 1e-12:
        raise ValueError(f"duration {primitive.duration} is not a multiple of step {step}")
    return step * np.arange(num_steps + 1)
