"""A funnel shrunk on purpose (``shrink_funnel``), for testing that verification catches a
funnel that is too small."""

from __future__ import annotations

import numbers

import numpy as np

from drake_funnels.checks import is_real
from drake_funnels.funnels.funnel import Funnel


def shrink_funnel(funnel: Funnel, dimension: int, factor: float, start_time: float = 0.0) -> Funnel:
    """A copy of ``funnel`` shrunk about the nominal in one state dimension: on every interval
    from ``start_time`` [s] on, both faces move inward by ``(1 - factor)`` times the interval's
    deviation bound (``Funnel.deviation_bounds``), which scales that bound by ``factor``.

    For testing that verification catches a funnel that is too small. Near t = 0 a funnel is
    pinned to its inlet, where any rollout from an inlet corner catches a shrink, hence
    ``start_time``.
    """
    if not 0 < factor <= 1:
        raise ValueError(f"shrink factor must lie in (0, 1], got {factor}")
    n = funnel.num_states
    if isinstance(dimension, bool) or not isinstance(dimension, numbers.Integral):
        raise ValueError(f"dimension must be an integer in [0, {n}), got {dimension!r}")
    if not 0 <= dimension < n:
        raise ValueError(f"dimension must lie in [0, {n}) (the funnel's states), got {dimension}")
    if not (is_real(start_time) and np.isfinite(start_time)):
        raise ValueError(f"start_time must be a finite number [s], got {start_time!r}")
    lo, hi = funnel.interval_lo.copy(), funnel.interval_hi.copy()
    rows = funnel.times[:-1] >= start_time
    cut = (1.0 - factor) * funnel.deviation_bounds()[rows, dimension]
    lo[rows, dimension] += cut
    hi[rows, dimension] -= cut
    if np.any(lo > hi):
        raise ValueError(f"shrinking by {1 - factor:.1%} inverts an interval box")
    return Funnel(
        primitive=funnel.primitive,
        times=funnel.times,
        interval_lo=lo,
        interval_hi=hi,
        nominal=funnel.nominal,
        inlet=funnel.inlet,
        outlet=funnel.outlet,
        method=f"{funnel.method}+shrunk",
        soundness=f"shrunk by {1 - factor:.1%} in dimension {dimension} from t = {start_time} s: "
        "NOT sound",
        disturbance_bound=funnel.disturbance_bound,
        metadata={
            **funnel.metadata,
            "shrunk": {"dimension": dimension, "factor": factor, "start_time": start_time},
        },
    )
