"""The interval method in linear error coordinates ``y = P e``, mapped back rigorously.

In state-error coordinates a stiff closed loop's reachable set can be a thin, strongly
correlated sliver, so every box-shaped bound of the method is far wider than the set; in
coordinates that follow the controller's own error variables (or a diagonal scaling) it is not.
:func:`integrate_in_coordinates` runs ``integrate_interval_funnel`` on the interval tape's
error dynamics in ``y`` (``IntervalTape.set_transform``: ``P`` and a rigorous enclosure ``Q``
of ``P^-1``) and maps every set back with that enclosure: the state box over step k is
``x_nom(R_k) + Q E_k`` (E_k the error box in y, R_k the reference enclosure over the step), the
outlet zonotope ``X Z + box(|Q - X| |Z| + rounding)``, and the outlet parallelotope its support
bounds in ``outlet_shape`` (default the inlet's M). The change of variables is an identity on
the ODE; only the shape of the sets changes.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from drake_funnels.funnels.arithmetic.interval_arithmetic import Interval, interval_matvec
from drake_funnels.funnels.error_dynamics.tape import IntervalTape
from drake_funnels.funnels.funnel import Funnel
from drake_funnels.funnels.interval.config import FunnelBlowUpError, IntervalFunnelConfig
from drake_funnels.funnels.interval.engine import integrate_interval_funnel
from drake_funnels.funnels.reference_enclosure import enclose_reference
from drake_funnels.funnels.sets import Box, Parallelotope, Zonotope
from drake_funnels.primitives.base import MotionPrimitive

#: What the soundness text of a funnel computed in coordinates adds.
COORDINATES_SOUNDNESS = (
    " Computed in linear error coordinates y = P x, P^-1 enclosed rigorously and every set "
    "mapped back with that enclosure."
)


def inlet_in_coordinates(inlet: Parallelotope, P: np.ndarray, X: np.ndarray) -> Parallelotope:
    """The inlet ``{lo <= M x <= hi}`` in ``y = P x`` (X the floating-point ``P^-1``):
    ``{lo <= M X y - M (X P - I) x <= hi}``, the second term bounded over the inlet's box and
    every product's rounding, outward."""
    n, eps = P.shape[0], np.finfo(float).eps
    lo_x, hi_x = inlet.bounding_box()
    x_mag = np.maximum(np.abs(lo_x), np.abs(hi_x))
    XP_err = np.abs(X @ P - np.eye(n)) + (n + 2) * eps * (np.abs(X) @ np.abs(P) + np.eye(n))
    M_y = inlet.M @ X
    inflate = np.abs(inlet.M) @ (XP_err @ x_mag) * (1 + 8 * eps)
    inflate += (n + 2) * eps * (np.abs(inlet.M) @ np.abs(X) @ (np.abs(P) @ x_mag)) + 1e-300
    return Parallelotope(
        M_y, np.nextafter(inlet.lo - inflate, -np.inf), np.nextafter(inlet.hi + inflate, np.inf)
    )


def integrate_in_coordinates(
    primitive: MotionPrimitive,
    inlet: Box | Parallelotope,
    tape: IntervalTape,
    disturbance_bound: np.ndarray,
    config: IntervalFunnelConfig,
    outlet_shape: np.ndarray | None = None,
) -> Funnel:
    """The interval funnel of ``primitive`` from ``inlet`` (state coordinates) computed in the
    tape's coordinates ``y = P x`` and returned in state coordinates (module docstring).

    If ``config`` asks for prediction passes and they predict tubes over which the dynamics are
    undefined (``FunnelBlowUpError``), the funnel is recomputed without them: growing every
    tube from the last validated step is slower and gives the same guarantee."""
    if isinstance(inlet, Box):
        inlet = Parallelotope.from_box(inlet)
    if not isinstance(inlet, Parallelotope):
        raise TypeError(f"the inlet must be a Box or Parallelotope, got {inlet!r}")
    if inlet.dim != tape.n:
        raise ValueError(f"inlet has {inlet.dim} dimensions, the closed loop has {tape.n}")
    n, eps = tape.n, np.finfo(float).eps
    P, X = tape.P, tape.X
    shape = inlet.M if outlet_shape is None else np.asarray(outlet_shape, dtype=float)
    y_inlet = inlet_in_coordinates(inlet, P, X)

    def attempt(config: IntervalFunnelConfig):
        return integrate_interval_funnel(
            primitive, tape.ed, y_inlet, disturbance_bound, config, outlet_shape=y_inlet.M
        )

    try:
        result = attempt(config)
    except FunnelBlowUpError:
        if config.prediction_passes == 0:
            raise
        result = attempt(dataclasses.replace(config, prediction_passes=0))
    arrays = dict(result.arrays)
    Q = tape.Q

    def to_state_error(lo, hi):
        e = interval_matvec(Q.lo, Q.hi, Interval(lo, hi))
        return e.lo, e.hi

    # State boxes: x_nom(R_k) + Q E_k, the nominal in state coordinates over each step.
    times = result.times
    order = primitive.reference_derivative_order
    k = tape.k
    R = enclose_reference(primitive.reference_trajectory, order + 1, times[:-1], times[1:])[:, :k]
    xn = tape.nominal_state_interval(*[R[:, j] for j in range(k)])
    xn_lo = np.stack([np.broadcast_to(v.lo, (len(times) - 1,)) for v in xn], axis=1)
    xn_hi = np.stack([np.broadcast_to(v.hi, (len(times) - 1,)) for v in xn], axis=1)
    e_lo, e_hi = to_state_error(arrays["error_lo"], arrays["error_hi"])
    state = Interval(xn_lo, xn_hi) + Interval(e_lo, e_hi)
    arrays["error_lo"], arrays["error_hi"] = e_lo, e_hi
    arrays["point_error_lo"], arrays["point_error_hi"] = to_state_error(
        arrays["point_error_lo"], arrays["point_error_hi"]
    )
    # Outlet zonotope back in x: X c + X G beta + box(delta (|c| + |G| 1) + rounding).
    c_y, G_y = arrays["outlet_center"], arrays["outlet_generators"]
    mag = np.abs(c_y) + np.abs(G_y).sum(axis=1)
    c_x, G_x = X @ c_y, X @ G_y
    box = tape.Q_delta * mag.sum() + (G_y.shape[1] + n + 4) * eps * (np.abs(X) @ mag)
    box = box * (1 + 8 * eps) + 1e-300
    G_x = np.hstack([G_x, np.diag(box)])
    arrays["outlet_center"], arrays["outlet_generators"] = c_x, G_x
    arrays["transform"] = P
    out_lo, out_hi = Zonotope(c_x, G_x).support_bounds(shape)
    return Funnel(
        primitive=result.primitive,
        times=times,
        interval_lo=state.lo,
        interval_hi=state.hi,
        nominal=result.nominal,
        inlet=inlet,
        outlet=Parallelotope(shape, out_lo, out_hi),
        method=result.method,
        soundness=result.soundness + COORDINATES_SOUNDNESS,
        disturbance_bound=result.disturbance_bound,
        metadata=result.metadata,
        arrays=arrays,
    )
