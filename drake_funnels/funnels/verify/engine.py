"""The verification itself: ``verify_funnel`` runs every disturbance family on the batched
twin, the adversarial search, and the Simulator reruns of the worst cases, and reports;
``verify_problem`` does so for a funnel of a ``FunnelProblem``."""

from __future__ import annotations

import time as _time

import numpy as np

from drake_funnels.funnels.funnel import Funnel
from drake_funnels.funnels.problem import FunnelProblem
from drake_funnels.funnels.verify.adversarial import adversarial_search
from drake_funnels.funnels.verify.config import VerificationConfig
from drake_funnels.funnels.verify.confirm import confirm_worst_cases
from drake_funnels.funnels.verify.inlet import initial_states
from drake_funnels.funnels.verify.report import VerificationReport, WorstCase
from drake_funnels.funnels.verify.tally import Tally
from drake_funnels.primitives.base import MotionPrimitive
from drake_funnels.rollouts import disturbances
from drake_funnels.rollouts.disturbances import PiecewiseConstantDisturbance
from drake_funnels.rollouts.twin import simulate_batch
from drake_funnels.systems.symbolic_dynamics import ClosedLoopDynamics


def verify_funnel(
    funnel: Funnel,
    primitive: MotionPrimitive,
    dynamics: ClosedLoopDynamics,
    closed_loop_diagram,
    disturbance_bound,
    config: VerificationConfig | None = None,
) -> VerificationReport:
    """Searches for rollouts leaving ``funnel`` and reports margins, tightness and worst cases.

    Args:
        funnel: the funnel to attack (primitive-local frame).
        primitive: its primitive (reference and nominal).
        dynamics: the twin's dynamics (``FunnelProblem.dynamics()``).
        closed_loop_diagram: the Diagram with port "w" that Simulator reruns the worst cases
            on (``FunnelProblem.simulation_diagram()``; built into one Simulator, reused by
            later calls with the same Diagram), a ``ClosedLoopSimulator``, or None to skip the
            reruns.
        disturbance_bound: (d,) half widths of the admissible disturbance box.
    """
    config = config if config is not None else VerificationConfig()
    if not isinstance(config, VerificationConfig):
        raise TypeError(f"config must be a VerificationConfig, got {type(config).__name__}")
    if not isinstance(funnel, Funnel):
        raise TypeError(f"funnel must be a Funnel, got {type(funnel).__name__}")
    start = _time.perf_counter()
    bound = disturbances.check_bound(disturbance_bound)
    _check_compatible(funnel, primitive, dynamics, bound)
    rng = np.random.default_rng(config.seed)
    step = config.step

    def simulate(x0, signal):
        return _simulate_in_batches(dynamics, primitive, x0, signal, funnel.duration, config)

    num_steps = int(round(funnel.duration / step))
    times = step * np.arange(num_steps + 1)
    tally = Tally(funnel, times, primitive.nominal_state(times), keep=config.num_confirm)
    x_init = initial_states(funnel.inlet, config.num_random_initial, rng, config.max_corners)
    _sampled_families(x_init, bound, funnel.duration, config, rng, tally, simulate)
    adversarial_search(funnel, primitive, dynamics, bound, config, tally, simulate)

    worst = tally.worst_cases()
    if closed_loop_diagram is not None:
        confirm_worst_cases(worst, closed_loop_diagram, tally, step, simulate)
    return _report(funnel, tally, worst, _time.perf_counter() - start)


def verify_problem(
    problem: FunnelProblem, funnel: Funnel, config: VerificationConfig | None = None
) -> VerificationReport:
    """:func:`verify_funnel` for a funnel of ``problem``: the batched twin of its closed loop,
    the worst cases rerun on its Diagram with Drake's ``Simulator``, under the disturbance box
    the funnel holds for (which must be the problem's). ``config.step`` is the twin's step: a
    stiff loop needs a finer one than the default (the drone: ``drone.VERIFICATION_STEP``)."""
    if not isinstance(problem, FunnelProblem):
        raise TypeError(f"problem must be a FunnelProblem, got {type(problem).__name__}")
    if not np.array_equal(funnel.disturbance_bound, problem.disturbance_bound):
        raise ValueError(
            f"the funnel holds for the disturbance bound {funnel.disturbance_bound.tolist()}, "
            f"the problem's box is {problem.disturbance_bound.tolist()}"
        )
    return verify_funnel(
        funnel,
        problem.primitive,
        problem.dynamics(),
        problem.simulation_diagram(),
        funnel.disturbance_bound,
        config,
    )


def _check_compatible(
    funnel: Funnel, primitive: MotionPrimitive, dynamics: ClosedLoopDynamics, bound: np.ndarray
) -> None:
    """Refuses a funnel, primitive, closed loop and disturbance box that do not belong
    together."""
    if len(bound) != dynamics.num_disturbances:
        raise ValueError(
            f"disturbance bound has {len(bound)} components, the closed loop has "
            f"{dynamics.num_disturbances}"
        )
    if funnel.num_states != dynamics.num_states:
        raise ValueError(
            f"funnel has {funnel.num_states} states, the closed loop {dynamics.num_states}"
        )
    if abs(funnel.duration - primitive.duration) > 1e-9:
        raise ValueError(
            f"funnel horizon {funnel.duration} s differs from the primitive's "
            f"{primitive.duration} s"
        )


def _simulate_in_batches(
    dynamics: ClosedLoopDynamics,
    primitive: MotionPrimitive,
    x0: np.ndarray,
    signal: PiecewiseConstantDisturbance,
    duration: float,
    config: VerificationConfig,
) -> np.ndarray:
    """The twin's states (M, T+1, n) from x0 (M, n) under ``signal`` (one rollout's signal
    shared by all, or one each), in batches of at most ``config.batch_size``."""
    out = []
    for lo in range(0, len(x0), config.batch_size):
        hi = min(lo + config.batch_size, len(x0))
        part = signal if signal.num_rollouts == 1 else signal.select(slice(lo, hi))
        out.append(
            simulate_batch(
                dynamics, primitive.reference, x0[lo:hi], part, duration, step=config.step
            ).states
        )
    return np.concatenate(out)


def _sampled_families(
    x_init: np.ndarray,
    bound: np.ndarray,
    duration: float,
    config: VerificationConfig,
    rng: np.random.Generator,
    tally: Tally,
    simulate,
) -> None:
    """The families besides the adversarial search, into ``tally``: every initial state with
    zero disturbance and with each constant corner of the disturbance box, then the uniform
    and the bang-bang signals, each from an initial state drawn in turn."""
    m = len(x_init)
    still = disturbances.zero(1, len(bound), duration)
    tally.add("zero", x_init, still, simulate(x_init, still))
    corners = disturbances.constant_corners(bound, duration)
    c = corners.num_rollouts
    signal = PiecewiseConstantDisturbance(corners.breaks, np.tile(corners.values, (m, 1, 1)))
    x_rep = np.repeat(x_init, c, axis=0)
    tally.add("constant_corners", x_rep, signal, simulate(x_rep, signal))
    period = config.switch_period
    for family, count in (("uniform", config.num_uniform), ("bang_bang", config.num_bang_bang)):
        if count == 0:
            continue
        x0 = x_init[rng.permutation(np.arange(count) % m)]
        if family == "uniform":
            signal = disturbances.uniform_random(count, bound, duration, period, rng)
        else:
            signal = disturbances.bang_bang(
                count, bound, duration, period, rng, config.switch_probability
            )
        tally.add(family, x0, signal, simulate(x0, signal))


def _report(
    funnel: Funnel, tally: Tally, worst: list[WorstCase], wall_time: float
) -> VerificationReport:
    """The report of the rollouts in ``tally`` against ``funnel``."""
    rollouts = {k: v for k, v in tally.rollouts.items() if v}
    deviation_bound = funnel.deviation_bounds().max(axis=0)
    with np.errstate(divide="ignore"):
        widest = tally.widest_deviation()
        tightness = deviation_bound / widest
    return VerificationReport(
        primitive=funnel.primitive,
        rollouts=rollouts,
        escapes={k: tally.escapes[k] for k in rollouts},
        smallest_margin=np.min([tally.margin[k] for k in rollouts], axis=0),
        smallest_margin_by_family={k: tally.margin[k] for k in rollouts},
        deviation_bound=deviation_bound,
        widest_deviation=widest,
        interval_deviation=tally.interval_deviation(),
        pointwise_deviation=tally.pointwise,
        tightness=tightness,
        worst_cases=worst,
        wall_time=wall_time,
        interval_deviation_bound=funnel.deviation_bounds(),
    )
