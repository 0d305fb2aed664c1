"""``compute_interval_funnel(problem, config)``: the interval method on a :class:`FunnelProblem`.

The error dynamics are prepared once per closed loop (shared by every problem made from one
with ``with_primitive`` / ``with_inlet``) by the problem's evaluator: lambdified SymPy
derivatives (``funnels.error_dynamics.symbolic``) for small systems, the interval tape
(``funnels.error_dynamics.tape``) for large ones or when the problem asks for linear error
coordinates; the latter runs through ``funnels.interval.coordinates``.
"""

from __future__ import annotations

from drake_funnels.funnels.error_dynamics.symbolic import prepare_error_dynamics
from drake_funnels.funnels.error_dynamics.tape import IntervalTape
from drake_funnels.funnels.funnel import Funnel
from drake_funnels.funnels.interval.config import IntervalFunnelConfig
from drake_funnels.funnels.interval.coordinates import integrate_in_coordinates
from drake_funnels.funnels.interval.engine import integrate_interval_funnel
from drake_funnels.funnels.problem import FunnelProblem
from drake_funnels.funnels.validation import check_nominal_follows_reference


def interval_error_dynamics(problem: FunnelProblem):
    """The problem's error dynamics for the interval method (built once per closed loop):
    an ``ErrorDynamics`` (symbolic evaluator) or an ``IntervalTape`` (tape evaluator)."""
    evaluator = problem.interval_evaluator()
    key = ("interval", evaluator)
    if key not in problem.prepared:
        dynamics = problem.dynamics()
        if evaluator == "symbolic":
            problem.prepared[key] = prepare_error_dynamics(dynamics, problem.nominal_map)
        else:
            tape = IntervalTape(dynamics, problem.nominal_map, transform=problem.coordinates)
            tape.ed = tape.error_dynamics()
            problem.prepared[key] = tape
    return problem.prepared[key]


def compute_interval_funnel(
    problem: FunnelProblem, config: IntervalFunnelConfig | None = None, outlet_shape=None
) -> Funnel:
    """The rigorous interval funnel of ``problem``: boxes holding every state the closed loop
    reaches from ``problem.inlet`` under every disturbance in ``problem.disturbance``, over
    every time step; the outlet as a parallelotope of ``outlet_shape`` (default the inlet's
    shape). See ``funnels.interval`` for the method and what it guarantees."""
    if not isinstance(problem, FunnelProblem):
        raise TypeError(f"problem must be a FunnelProblem, got {type(problem).__name__}")
    config = config if config is not None else IntervalFunnelConfig()
    if not isinstance(config, IntervalFunnelConfig):
        raise TypeError(f"config must be an IntervalFunnelConfig, got {type(config).__name__}")
    ed = interval_error_dynamics(problem)
    if isinstance(ed, IntervalTape):
        check_nominal_follows_reference(problem.primitive, ed.nominal_map)
        return integrate_in_coordinates(
            problem.primitive, problem.inlet, ed, problem.disturbance_bound, config, outlet_shape
        )
    check_nominal_follows_reference(problem.primitive, problem.nominal_map)
    return integrate_interval_funnel(
        problem.primitive, ed, problem.inlet, problem.disturbance_bound, config, outlet_shape
    )
