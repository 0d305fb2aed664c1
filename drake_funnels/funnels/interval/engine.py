"""The driver of the interval method: the steps linearised (``linearisation``), prediction
passes that guess every step's tube at once, the rigorous pass that validates every step
(``propagate``), and the funnel: the state box over each step ``x_nom(R_k) + E_k`` and the
outlet, the final error zonotope shifted by the enclosed nominal end."""

from __future__ import annotations

import time as _time

import numpy as np

from drake_funnels.funnels.arithmetic.interval_arithmetic import Interval
from drake_funnels.funnels.error_dynamics.base import ErrorDynamics
from drake_funnels.funnels.funnel import Funnel
from drake_funnels.funnels.interval.config import (
    SOUNDNESS,
    FunnelBlowUpError,
    IntervalFunnelConfig,
)
from drake_funnels.funnels.interval.config import UNIT_ROUNDOFF as _U
from drake_funnels.funnels.interval.evaluation import columns
from drake_funnels.funnels.interval.linearisation import LinearisedSteps, linearise_steps
from drake_funnels.funnels.interval.propagate import PassResult, StepError, propagate
from drake_funnels.funnels.interval.tube import initial_tube
from drake_funnels.funnels.reference_enclosure import enclose_reference
from drake_funnels.funnels.sets import Box, Parallelotope, Zonotope
from drake_funnels.funnels.validation import check_funnel_problem
from drake_funnels.primitives.base import MotionPrimitive
from drake_funnels.rollouts.disturbances import check_bound


def integrate_interval_funnel(
    primitive: MotionPrimitive,
    error_dynamics: ErrorDynamics,
    inlet: Box | Parallelotope,
    disturbance_bound,
    config: IntervalFunnelConfig | None = None,
    outlet_shape: np.ndarray | None = None,
    tube_guess: Interval | None = None,
) -> Funnel:
    """Rigorous funnel of ``primitive`` under the error dynamics ``error_dynamics`` (from
    ``prepare_error_dynamics``, or a robot's own) from ``inlet`` (state box at t = 0,
    primitive-local frame; a Box or a Parallelotope) under every disturbance with
    ``|w_j| <= disturbance_bound[j]``.

    The outlet is returned as the tightest parallelotope ``{lo <= M x <= hi}`` with ``M =
    outlet_shape`` (default: the inlet's M, so that the composability test against a
    same-shaped inlet is exact); the full outlet zonotope is kept in ``funnel.arrays``
    ("outlet_center", "outlet_generators"). ``tube_guess`` (K, n): every step's tube to start
    the rigorous pass from, instead of the prediction passes.
    """
    config = config if config is not None else IntervalFunnelConfig()
    started = _time.perf_counter()
    gamma = check_bound(disturbance_bound)
    if isinstance(inlet, Box):
        inlet = Parallelotope.from_box(inlet)
    if not isinstance(inlet, Parallelotope):
        raise TypeError(
            f"the interval method needs a Box or Parallelotope inlet, got {type(inlet).__name__}"
        )
    ed = error_dynamics
    times = check_funnel_problem(primitive, ed.n, ed.d, ed.k, gamma, inlet.dim, config.step)
    steps = linearise_steps(primitive, ed, times, inlet, gamma, config)
    result, passes = _passes(primitive, steps, times, config, tube_guess)
    # State boxes over each step: x_nom(R_k) + E_k.
    xn = columns(ed.nominal_interval(*steps.r_cols), steps.num_steps)
    state = xn + result.interval
    shape = inlet.M if outlet_shape is None else np.asarray(outlet_shape, dtype=float)
    outlet, out_center, out_generators = _outlet(primitive, ed, times, result, shape)
    return Funnel(
        primitive=primitive.name,
        times=times,
        interval_lo=state.lo,
        interval_hi=state.hi,
        nominal=primitive.nominal_state(times),
        inlet=inlet,
        outlet=outlet,
        method="interval",
        soundness=SOUNDNESS,
        disturbance_bound=gamma,
        metadata={
            "step": config.step,
            "passes": passes,
            "compute_time_s": _time.perf_counter() - started,
            "num_generators": int(result.num_generators),
            "refined_steps": int((result.refined > 0).sum()),
            # evaluations of the interval bounds over tubes in the rigorous pass (each one
            # vectorised over the steps it covers)
            "tube_evaluations": int(result.tube_evaluations),
            # smallest distance between a proved smooth-branch bound and its limit (e.g. the
            # steering argument L omega / v against tan(pi/3)); <= 0 never happens (it raises)
            "guard_slack_min": float(result.guard_slack.min()),
            "taylor_order": config.taylor_order,
            "time_varying": steps.in_time is not None,
        },
        arrays={
            "tube_lo": result.tube.lo,
            "tube_hi": result.tube.hi,
            "outlet_center": out_center,
            "outlet_generators": out_generators,
            "error_lo": result.interval.lo,
            "error_hi": result.interval.hi,
            "point_error_lo": result.points.lo,
            "point_error_hi": result.points.hi,
        },
    )


def _passes(
    primitive: MotionPrimitive,
    steps: LinearisedSteps,
    times: np.ndarray,
    config: IntervalFunnelConfig,
    tube_guess: Interval | None,
) -> tuple[PassResult, int]:
    """The prediction passes (every step's bounds at once over the current tubes, not
    validated, then tubes grown around the Picard boxes they produced) and the rigorous pass,
    which validates every step (refining a tube where the prediction was short; without a
    prediction, every step's tube is grown from the previous step's). Returns the rigorous
    pass and the number of passes."""
    guess = initial_tube(steps.initial_center, steps.initial_generators, steps.num_steps)
    tube = guess if tube_guess is None else tube_guess
    predicted_ok = tube_guess is not None
    passes = 1
    for _ in range(config.prediction_passes):
        try:
            predicted = propagate(
                steps, tube, tube_margin=config.tube_margin, tube_given=True, predict=True
            )
        except (ValueError, FloatingPointError):
            break  # an unvalidated prediction went undefined: grow tubes step by step instead
        grown = predicted.picard.hull(0.0)
        if not (np.all(np.isfinite(grown.lo)) and np.all(np.isfinite(grown.hi))):
            break
        tube = Interval(
            grown.lo - config.tube_margin * grown.rad - 1e-9,
            grown.hi + config.tube_margin * grown.rad + 1e-9,
        )
        predicted_ok = True
        passes += 1
    if not predicted_ok:
        tube = guess
    try:
        result = propagate(
            steps,
            tube,
            tube_margin=config.tube_margin,
            tube_given=predicted_ok,
            predict=False,
            lookahead=config.lookahead,
            remainder_lookahead=config.remainder_lookahead,
        )
    except ValueError as error:
        raise FunnelBlowUpError(_blow_up_message(primitive, times, error)) from error
    if np.any(result.failed):
        first = int(np.flatnonzero(result.failed)[0])
        raise FunnelBlowUpError(
            f"could not validate the enclosure of step {first} (t = {times[first]:.4f} s) of "
            f"primitive {primitive.name!r}: the reachable set grows too fast; try a smaller "
            "step, a smaller inlet or a smaller disturbance bound"
        )
    return result, passes


#: What to try, by the part of a step that went undefined (``propagate.StepError.stage``).
_ADVICE = {
    "tube": "a smaller IntervalFunnelConfig.step (the a-priori enclosure must hold over a "
    "step), a smaller inlet or a smaller disturbance bound",
    "remainder": "a smaller inlet or disturbance bound, or a smaller step (the linearisation's "
    "remainder grows with the square of the set's width)",
    "guards": "a smaller inlet or disturbance bound: a branch of the dynamics (a clip, a "
    "division) could not be proved inactive over the set",
    "propagation": "a smaller step, inlet or disturbance bound",
}


def _blow_up_message(primitive: MotionPrimitive, times: np.ndarray, error: Exception) -> str:
    """The blow-up named: the step and its time, the part of the method, the widest error
    coordinate there, and what to try."""
    if not isinstance(error, StepError):
        return (
            f"the enclosure of primitive {primitive.name!r} became undefined ({error}): the "
            "reachable set grows too fast; try a smaller step, inlet or disturbance bound"
        )
    i = error.step
    return (
        f"the enclosure of primitive {primitive.name!r} became undefined at step {i} "
        f"(t = {times[i]:.4f} of {times[-1]:.4f} s) while {_DOING[error.stage]}; the widest "
        f"error coordinate entering the step was e[{error.coordinate}] (half width "
        f"{error.radius:.3g}); cause: {error.__cause__ or error}. Try {_ADVICE[error.stage]}"
    )


_DOING = {
    "tube": "validating the step's a-priori enclosure",
    "remainder": "bounding the linearisation's remainder",
    "guards": "proving the dynamics' branches inactive",
    "propagation": "propagating the error set",
}


def _outlet(primitive, ed: ErrorDynamics, times, result: PassResult, shape: np.ndarray):
    """The outlet ``x_nom(T) + Z_K`` (the nominal end enclosed): its tightest parallelotope in
    ``shape`` and the zonotope's centre and generators."""
    order = primitive.reference_derivative_order
    RT = enclose_reference(primitive.reference_trajectory, order, times[-1:], times[-1:])
    xT = columns(ed.nominal_interval(*[RT[:, j] for j in range(ed.k)]), 1)[0]
    out_center = result.final_center + xT.mid
    out_generators = np.hstack(
        [
            result.final_generators,
            np.diag(xT.rad + 4 * _U * (np.abs(out_center) + np.abs(xT.mid)) + 1e-300),
        ]
    )
    out_lo, out_hi = Zonotope(out_center, out_generators).support_bounds(shape)
    return Parallelotope(shape, out_lo, out_hi), out_center, out_generators
