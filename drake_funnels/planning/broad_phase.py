"""Group boxes for the broad phase of a scenario's funnel test: the hull of every run of
``group_size`` consecutive interval boxes, so a funnel is tested interval by interval only
where a group meets an obstacle (the same answer as testing every interval)."""

from __future__ import annotations

import numpy as np


def group_bounds(num_intervals: int, group_size: int) -> np.ndarray:
    """(G + 1,) the first interval of each group and, last, ``num_intervals``."""
    return np.append(np.arange(0, num_intervals, group_size), num_intervals)


def group_boxes(x_lo, x_hi, y_lo, y_hi, bounds: np.ndarray) -> tuple[np.ndarray, ...]:
    """The xy hulls (gx_lo, gx_hi, gy_lo, gy_hi), each (J, G), of the interval boxes (J, I)
    over the groups of ``bounds`` (:func:`group_bounds`)."""
    starts = bounds[:-1]
    return (
        np.minimum.reduceat(x_lo, starts, axis=1),
        np.maximum.reduceat(x_hi, starts, axis=1),
        np.minimum.reduceat(y_lo, starts, axis=1),
        np.maximum.reduceat(y_hi, starts, axis=1),
    )
