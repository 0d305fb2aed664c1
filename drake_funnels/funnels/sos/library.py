"""Composable SOS funnel libraries: a common ellipsoidal inlet by fixed point."""

from __future__ import annotations

import functools

import numpy as np
from pydrake.solvers import ClarabelSolver, MathematicalProgram

from drake_funnels.funnels.library import FunnelLibrary, NotComposableError, compute_funnel_library
from drake_funnels.funnels.problem import FunnelProblem
from drake_funnels.funnels.sets import Ellipsoid
from drake_funnels.funnels.sos.compute import compute_sos_funnel
from drake_funnels.funnels.sos.config import SosFunnelConfig
from drake_funnels.primitives.base import PrimitiveLibrary


def enclosing_ellipsoid(ellipsoids: list[Ellipsoid], center, margin: float) -> Ellipsoid:
    """An ellipsoid centred at ``center`` holding every ellipsoid (same-centre SDP
    ``P >= rho_j S_j^-1`` minimising the sum of squared box half widths normalised by the
    largest, for centre offsets grown by ``(1 + margin)`` in half widths, checked exactly)."""
    n = ellipsoids[0].dim
    shapes = [e.rho * np.linalg.inv(e.S) for e in ellipsoids]
    scale = np.max([np.diag(s) for s in shapes], axis=0)
    prog = MathematicalProgram()
    P = prog.NewSymmetricContinuousVariables(n, "P")
    for s in shapes:
        prog.AddPositiveSemidefiniteConstraint(
            np.array([[P[i, j] - s[i, j] for j in range(n)] for i in range(n)])
        )
    prog.AddLinearCost(sum(P[i, i] / scale[i] for i in range(n)))
    result = ClarabelSolver().Solve(prog)
    if not result.is_success():
        raise NotComposableError("could not fit an ellipsoid around the outlets")
    Pv = result.GetSolution(P)
    Pv = 0.5 * (Pv + Pv.T)
    grow = 1.0 + margin
    for _ in range(40):
        candidate = Ellipsoid(np.asarray(center, float), np.linalg.inv(Pv), grow**2)
        if all(e.is_subset_of(candidate) for e in ellipsoids):
            return candidate
        grow *= 1.0 + margin
    raise NotComposableError("the enclosing ellipsoid does not hold the outlets")


def compute_sos_library(
    problem: FunnelProblem,
    primitives: PrimitiveLibrary,
    config: SosFunnelConfig | None = None,
    margin: float = 0.03,
    max_iterations: int = 8,
    progress: bool = False,
) -> FunnelLibrary:
    """The composable SOS library of ``primitives`` on ``problem``'s closed loop, nominal map
    and disturbance box, from the ellipsoid ``problem.inlet`` as the first inlet guess.

    Common inlet by fixed point: compute every funnel from the inlet; stop when every outlet
    (in the next primitive's frame) is inside it, else take the enclosing ellipsoid of the
    outlets, grown by ``margin``, as the next inlet. The error dynamics are prepared once
    (every primitive shares the closed loop).
    """
    if not (0 < margin < 1):
        raise ValueError(f"margin must lie in (0, 1), got {margin!r}")
    if not isinstance(problem, FunnelProblem):
        raise TypeError(f"problem must be a FunnelProblem, got {type(problem).__name__}")
    if not isinstance(problem.inlet, Ellipsoid):
        raise TypeError("the SOS library needs an Ellipsoid initial inlet")
    library = compute_funnel_library(
        problem,
        primitives,
        functools.partial(compute_sos_funnel, config=config),
        margin=margin,
        max_iterations=max_iterations,
        progress=progress,
        outlet_set=lambda funnel, p: funnel.outlet.translate(-p.end_displacement),
        enclose=lambda outlets, inlet, m: enclosing_ellipsoid(outlets, inlet.center, m),
    )
    return library
