"""Evaluations of the lambdified error dynamics as arrays with the steps first: what the
SymPy functions return (nested lists of Intervals or numbers, each scalar or one value per
step) stacked into ``(K, ...)`` arrays of lower and upper bounds."""

from __future__ import annotations

import numpy as np

from drake_funnels.funnels.arithmetic.interval_arithmetic import Interval, check_finite


def columns(values, num: int) -> Interval:
    """A list of Intervals/numbers (one per component, each scalar or (num,)) -> (num, len)."""
    lifted = [Interval.lift(v) for v in values]
    return check_finite(
        Interval(
            np.stack([np.broadcast_to(v.lo, (num,)) for v in lifted], axis=1),
            np.stack([np.broadcast_to(v.hi, (num,)) for v in lifted], axis=1),
        )
    )


def nested_bounds(nested, shape_k: int) -> tuple[np.ndarray, np.ndarray]:
    """Nested list of Intervals/numbers (rows x cols) -> lo, hi arrays (K, rows, cols)."""
    rows = len(nested)
    cols = len(nested[0])
    lo = np.empty((shape_k, rows, cols))
    hi = np.empty((shape_k, rows, cols))
    for i in range(rows):
        for j in range(cols):
            v = Interval.lift(nested[i][j])
            lo[:, i, j] = np.broadcast_to(v.lo, (shape_k,))
            hi[:, i, j] = np.broadcast_to(v.hi, (shape_k,))
    if np.isnan(lo).any() or np.isnan(hi).any():
        raise ValueError("an interval enclosure is NaN: an operation was undefined over the box")
    return lo, hi


def steps_first(bounds: np.ndarray, shape_k: int) -> np.ndarray:
    """An array (..., K) -> a new array (K, ...), K broadcast to ``shape_k``; NaN raises."""
    out = np.moveaxis(bounds, -1, 0)
    out = np.array(np.broadcast_to(out, (shape_k, *out.shape[1:])))
    if np.isnan(out).any():
        raise ValueError("an interval enclosure is NaN: an operation was undefined over the box")
    return out


def point_stack(nested, shape_k: int) -> np.ndarray:
    """Nested list of numbers or arrays (rows x cols) -> an array (K, rows, cols)."""
    arr = np.empty((shape_k, len(nested), len(nested[0])))
    for i, row in enumerate(nested):
        for j, v in enumerate(row):
            arr[:, i, j] = np.broadcast_to(np.asarray(v, dtype=float), (shape_k,))
    return arr
