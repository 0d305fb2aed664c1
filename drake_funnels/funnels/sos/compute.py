"""``compute_sos_funnel(problem, config)``: the SOS method on a :class:`FunnelProblem`."""

from __future__ import annotations

from drake_funnels.funnels.funnel import Funnel
from drake_funnels.funnels.problem import FunnelProblem
from drake_funnels.funnels.sos.config import SosFunnelConfig
from drake_funnels.funnels.sos.engine import integrate_sos_funnel
from drake_funnels.funnels.sos.error_dynamics import prepare_sos_error_dynamics


def sos_error_dynamics(problem: FunnelProblem, taylor_order: int):
    """The problem's error dynamics for the SOS method (built once per closed loop and order)."""
    key = ("sos", taylor_order)
    if key not in problem.prepared:
        problem.prepared[key] = prepare_sos_error_dynamics(
            problem.dynamics(), problem.nominal_map, taylor_order
        )
    return problem.prepared[key]


def compute_sos_funnel(problem: FunnelProblem, config: SosFunnelConfig | None = None) -> Funnel:
    """The SOS funnel of ``problem`` (sampled in time, Taylor-truncated: see ``funnels.sos``):
    ellipsoids from ``problem.inlet`` (an Ellipsoid, or a Box it circumscribes) under every
    disturbance in ``problem.disturbance``."""
    if not isinstance(problem, FunnelProblem):
        raise TypeError(f"problem must be a FunnelProblem, got {type(problem).__name__}")
    config = config if config is not None else SosFunnelConfig()
    if not isinstance(config, SosFunnelConfig):
        raise TypeError(f"config must be a SosFunnelConfig, got {type(config).__name__}")
    return integrate_sos_funnel(
        problem.primitive,
        sos_error_dynamics(problem, config.taylor_order),
        problem.inlet,
        problem.disturbance_bound,
        config,
        nominal_map=problem.nominal_map,
    )
