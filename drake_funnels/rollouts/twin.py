"""The batched twin: integrate a closed loop for thousands of rollouts at once in numpy.

The vector field comes from the Diagram's symbolic form (``ClosedLoopDynamics``), never from a
hand copy. Integration uses an explicit fixed-step Runge-Kutta scheme identical to Drake's
``runge_kutta2`` (Heun) or ``runge_kutta3`` (Kutta's third-order method, with error control
off), with the reference evaluated at every stage time and the disturbance held, within each
step, at its value at the step's start (right-continuous: at a switch time the new value
holds). With switch times on the step grid that is the signal itself, integrated to the
scheme's order; and the twin reproduces ``rollouts.simulator.ClosedLoopSimulator`` (Drake's
``Simulator``, which integrates each of the signal's segments separately) to round-off (tested
to 1e-9). A switch off the grid acts at the next step's start.

Why not read the signal at every stage time: the last stage of a step sits on the next step's
start, where a switch has already happened, so each switch would leak into the step before it,
an error of first order in the step (the drone's numbers: docs/soundness.md, 'The twin's
step'; ``tests/test_drone_tracking.py`` checks the third order).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from drake_funnels.rollouts.disturbances import PiecewiseConstantDisturbance
from drake_funnels.systems.symbolic_dynamics import ClosedLoopDynamics


@dataclass(frozen=True)
class ButcherTableau:
    """An explicit Runge-Kutta scheme: stages c, matrix a (lower triangular), weights b."""

    name: str
    a: tuple[tuple[float, ...], ...]
    b: tuple[float, ...]
    c: tuple[float, ...]


SCHEMES = {
    "runge_kutta2": ButcherTableau("runge_kutta2", ((), (1.0,)), (0.5, 0.5), (0.0, 1.0)),
    "runge_kutta3": ButcherTableau(
        "runge_kutta3",
        ((), (0.5,), (-1.0, 2.0)),
        (1.0 / 6.0, 4.0 / 6.0, 1.0 / 6.0),
        (0.0, 0.5, 1.0),
    ),
}

#: Default step of the twin and of the reference Simulator runs: dyadic, so times are exact.
DEFAULT_STEP = 1.0 / 256.0


@dataclass(frozen=True)
class BatchedRollouts:
    """States (N, T+1, n) at ``times`` (T+1,)."""

    times: np.ndarray
    states: np.ndarray


def check_positive_time(name: str, value) -> float:
    """``value`` [s] as a float if it is a finite number > 0; a ValueError (TypeError for a
    non-number) naming ``name`` otherwise."""
    if isinstance(value, str | bytes | bool | np.bool_) or np.ndim(value) != 0:
        raise TypeError(f"{name} must be a real number [s], got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a real number [s], got {value!r}") from None
    if not (np.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be positive and finite [s], got {value!r}")
    return v


def simulate_batch(
    dynamics: ClosedLoopDynamics,
    reference: Callable[[np.ndarray], np.ndarray] | None,
    x0: np.ndarray,
    disturbance: PiecewiseConstantDisturbance,
    duration: float,
    step: float = DEFAULT_STEP,
    scheme: str = "runge_kutta3",
    reference_index: np.ndarray | None = None,
) -> BatchedRollouts:
    """Integrates N rollouts of ``dynamics`` from ``x0`` (N, n) over [0, duration].

    Args:
        reference: t (M,) -> (M, k) reference values (e.g. ``MotionPrimitive.reference``);
            required when the dynamics have a reference input "r". With ``reference_index``
            a sequence of such functions, rollout i following ``reference[reference_index[i]]``
            (one batch for several primitives of one closed loop).
        disturbance: N signals (or one, broadcast to every rollout).
        step: fixed step [s]; ``duration`` must be a whole number of steps.
    """
    x0 = np.atleast_2d(np.asarray(x0, dtype=float))
    if x0.shape[1] != dynamics.num_states:
        raise ValueError(f"x0 must have {dynamics.num_states} columns, got shape {x0.shape}")
    if not np.all(np.isfinite(x0)):
        raise ValueError("x0 must be finite (found NaN or inf)")
    if disturbance.num_disturbances != dynamics.num_disturbances:
        raise ValueError(
            f"disturbance has {disturbance.num_disturbances} components, the closed loop "
            f"expects {dynamics.num_disturbances}"
        )
    n_roll = x0.shape[0]
    if disturbance.num_rollouts not in (1, n_roll):
        raise ValueError(f"disturbance has {disturbance.num_rollouts} rollouts, x0 has {n_roll}")
    if scheme not in SCHEMES:
        raise ValueError(f"unknown scheme {scheme!r}; choose from {sorted(SCHEMES)}")
    step = check_positive_time("simulate_batch: step", step)
    duration = check_positive_time("simulate_batch: duration", duration)
    num_steps = int(round(duration / step))
    if not (num_steps >= 1 and abs(num_steps * step - duration) < 1e-12):
        raise ValueError(f"duration {duration} must be a positive multiple of step {step}")
    if dynamics.num_reference and reference is None:
        raise ValueError("these dynamics read a reference 'r': pass reference=")
    tab = SCHEMES[scheme]
    f = dynamics.numpy_function()
    if reference_index is not None:
        reference_index = np.asarray(reference_index)
        if (
            reference_index.shape != (n_roll,)
            or not np.issubdtype(reference_index.dtype, np.integer)
            or not dynamics.num_reference
        ):
            raise ValueError(
                f"reference_index must be ({n_roll},) integers and the dynamics must read a "
                "reference"
            )
        if n_roll and (reference_index.min() < 0 or reference_index.max() >= len(reference)):
            raise ValueError(
                f"reference_index must lie in [0, {len(reference)}), got "
                f"{reference_index.min()}..{reference_index.max()}"
            )

    times = np.empty(num_steps + 1)
    times[0] = 0.0
    for i in range(num_steps):
        times[i + 1] = times[i] + step  # accumulate like Drake's fixed-step integrator
    stage_times = times[:-1, None] + np.asarray(tab.c)[None, :] * step
    refs = None
    shape = (num_steps, len(tab.c), dynamics.num_reference)
    if dynamics.num_reference and reference_index is None:
        refs = np.asarray(reference(stage_times.ravel()), dtype=float).reshape(shape)
    elif dynamics.num_reference:
        table = np.stack(
            [np.asarray(g(stage_times.ravel()), dtype=float).reshape(shape) for g in reference]
        )
        refs = table.transpose(1, 2, 0, 3)  # (steps, stages, J, k): rows gathered per stage

    states = np.empty((n_roll, num_steps + 1, dynamics.num_states))
    states[:, 0] = x0
    x = x0.copy()
    for i in range(num_steps):
        w = disturbance.at(times[i])  # held over the step (see the module docstring)
        ks = []
        for s, a_row in enumerate(tab.a):
            xs = x
            for a, k in zip(a_row, ks, strict=False):
                xs = xs + (step * a) * k
            r = refs[i, s] if refs is not None else None
            if r is not None and reference_index is not None:
                r = r[reference_index]  # (N, k)
            ks.append(f(xs, w, r))
        x = x + step * sum(b * k for b, k in zip(tab.b, ks, strict=True))
        states[:, i + 1] = x
    return BatchedRollouts(times=times, states=states)
