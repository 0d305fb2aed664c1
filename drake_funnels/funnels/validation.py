"""Input checks shared by the funnel methods."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import sympy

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


def nominal_expressions(nominal_map: Callable[[list], list], reference_symbols, n: int) -> list:
    """``nominal_map(reference_symbols)`` as n SymPy expressions: the nominal state x_nom(r)
    of a closed loop with n states, written in the SymPy symbols of its reference port "r".

    ``nominal_map`` must build SymPy expressions (``sympy.sin``, ``sympy.atan2``, ...): numpy's
    and ``math``'s functions cannot take symbols, and that failure is reported as such.
    """
    symbols = list(reference_symbols)
    try:
        values = list(nominal_map(symbols))
    except (TypeError, AttributeError) as error:  # numpy's ufuncs call x.sin(), math float(x)
        raise TypeError(
            f"nominal_map failed on the {len(symbols)} SymPy symbols of the reference ({error}); "
            "it must build SymPy expressions from them: use sympy.sin, sympy.atan2, "
            "sympy.sqrt, ... rather than np.sin or math.sin, e.g. "
            "lambda r: [r[0], r[1], sympy.atan2(r[3], r[2])]"
        ) from error
    if len(values) != n:
        raise ValueError(f"nominal_map returned {len(values)} states, the closed loop has {n}")
    return [sympy.sympify(v) for v in values]


def check_nominal_follows_reference(
    primitive: MotionPrimitive,
    nominal_map: Callable[[list], list],
    times: Sequence[float] | None = None,
    tolerance: float = 1e-6,
) -> None:
    """Refuses a primitive whose nominal state trajectory is not the nominal state of its
    reference, ``x(t) = x_nom(r(t))``, at ``times`` [s].

    A funnel's sets are built about ``x_nom(r(t))`` (the reference the controller tracks) and
    reported beside the primitive's ``state_trajectory``; the two must be the same curve.
    ``tolerance`` is relative to ``1 + |x|`` per entry. By default the check runs at up to 17 of
    the state trajectory's breaks in [0, duration], first and last included (a spline through
    samples of ``x_nom(r(t))`` meets it there exactly), or at 9 times where it has none.
    """
    if times is None:
        times = _check_times(primitive)
    times = np.asarray(times, dtype=float)
    states = np.atleast_2d(primitive.nominal_state(times))
    references = np.atleast_2d(primitive.reference(times))
    for t, x, r in zip(times, states, references, strict=True):
        expected = np.array([float(v) for v in nominal_map([float(v) for v in r])])
        if expected.shape != x.shape:
            raise ValueError(
                f"nominal_map returned {expected.size} states, primitive {primitive.name!r} "
                f"has {x.size}"
            )
        off = np.abs(x - expected) > tolerance * (1.0 + np.abs(expected))
        if off.any():
            i = int(np.flatnonzero(off)[0])
            raise ValueError(
                f"primitive {primitive.name!r}: its state trajectory is not the nominal state "
                f"of its reference at t = {t:g} s: x[{i}] = {float(x[i])!r}, x_nom(r(t))[{i}] = "
                f"{float(expected[i])!r} (the funnel is built about x_nom(r(t)); make the state "
                "trajectory the reference's nominal state)"
            )


def _check_times(primitive: MotionPrimitive) -> np.ndarray:
    """Up to 17 of the state trajectory's breaks in [0, duration] (9 times without breaks)."""
    breaks = getattr(primitive.state_trajectory, "get_segment_times", None)
    inside = np.array([], dtype=float)
    if breaks is not None:
        t = np.asarray(breaks(), dtype=float)
        inside = t[(t >= 0.0) & (t <= primitive.duration)]
    if inside.size < 2:
        return np.linspace(0.0, primitive.duration, 9)
    pick = np.unique(np.round(np.linspace(0, inside.size - 1, min(17, inside.size))).astype(int))
    return inside[pick]
