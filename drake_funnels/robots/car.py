"""The paper's highway car: kinematic bicycle + tracking controller + lane-change primitives.

    from drake_funnels.robots import car
    library = car.primitive_library()            # "left", "keep", "right"
    diagram = car.closed_loop(library["left"])   # input port "w" (3), output port "x" (3)

States are in the primitive-local frame (origin at the primitive's nominal start, x along the
road, y to the left); see ``drake_funnels.systems.bicycle`` for the reference point.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydrake.systems.framework import Diagram

from drake_funnels.primitives.base import MotionPrimitive, PrimitiveLibrary
from drake_funnels.primitives.lane_change import LaneChangeConfig, lane_change_library
from drake_funnels.systems.bicycle import BicycleParams, BicyclePlant
from drake_funnels.systems.car_tracking import CarTrackingController, CarTrackingGains
from drake_funnels.systems.closed_loop import build_closed_loop

#: The paper's admissible disturbance box: |w_x| <= 0.5 m/s, |w_y| <= 1 m/s,
#: |w_theta| <= 0.25 rad/s.
DISTURBANCE_BOUND = np.array([0.5, 1.0, 0.25])


@dataclass(frozen=True)
class CarParams:
    """Everything that defines the car's closed loops."""

    bicycle: BicycleParams = field(default_factory=BicycleParams)
    gains: CarTrackingGains = field(default_factory=CarTrackingGains)
    primitives: LaneChangeConfig = field(default_factory=LaneChangeConfig)


def primitive_library(params: CarParams | None = None) -> PrimitiveLibrary:
    """The three lane-change primitives, indexable by "left", "keep", "right"."""
    params = params if params is not None else CarParams()
    return lane_change_library(params.primitives, wheelbase=params.bicycle.length)


def closed_loop(
    primitive: MotionPrimitive,
    params: CarParams | None = None,
    reference_as_input: bool = False,
) -> Diagram:
    """The bicycle tracking ``primitive``, as a Diagram.

    Ports: input "w" (w_x [m/s], w_y [m/s], w_theta [rad/s]; unconnected means zero), output
    "x" (x [m], y [m], theta [rad]) in the primitive-local frame. With
    ``reference_as_input=True`` the reference is not generated inside: the diagram exports the
    controller's reference input as port "r" (flat outputs and two derivatives), which makes it
    time-invariant; the funnel methods and the batched twin use this form.
    """
    params = params if params is not None else CarParams()
    return build_closed_loop(
        "car_closed_loop",
        BicyclePlant(params.bicycle),
        CarTrackingController(params.gains, params.bicycle),
        primitive,
        reference_as_input,
        plant_name="bicycle",
    )


def nominal_state_from_reference(r: list) -> list:
    """The nominal state (x, y, theta) as a function of the controller's reference
    (flat outputs and derivatives), in SymPy; used by the interval funnel method."""
    import sympy

    return [r[0], r[1], sympy.atan2(r[3], r[2])]


#: First guess of the common inlet of the car's funnel library (half widths, state frame).
INITIAL_INLET_HALF_WIDTHS = np.array([0.05, 0.1, 0.05])


def funnel_library(
    method: str = "interval",
    params: CarParams | None = None,
    cache_dir: str | Path | None = None,
    progress: bool = False,
    step: float | None = None,
):
    """The car's composable funnel library (``FunnelLibrary``), computed once and cached.

    ``method="interval"`` (default): rigorous boxes (``funnels/interval.py``);
    ``method="sos"``: sampled-time, Taylor-truncated ellipsoids (``funnels/sos.py``).
    ``step`` overrides the interval method's time step [s] (default 1/256).

    The cache key hashes the parameters, the disturbance bound and the source of every module
    the funnels depend on, so a change to any of them recomputes. ``cache_dir`` defaults to
    ``$DRAKE_FUNNELS_CACHE`` or ``~/.cache/drake_funnels``; pass ``cache_dir=False`` to skip it.
    """
    from drake_funnels.funnels import interval
    from drake_funnels.funnels.library import FunnelLibrary
    from drake_funnels.funnels.sets import Box
    from drake_funnels.systems.symbolic_dynamics import ClosedLoopDynamics

    if method == "sos":
        from drake_funnels.funnels.sos import car_sos_library

        return car_sos_library(params, cache_dir=cache_dir, progress=progress)
    if method != "interval":
        raise ValueError(f"unknown funnel method {method!r}; available: 'interval', 'sos'")
    params = params if params is not None else CarParams()
    library = primitive_library(params)
    config = (
        interval.IntervalFunnelConfig()
        if step is None
        else (interval.IntervalFunnelConfig(step=step))
    )
    key = _cache_key(method, params, config)
    path = None
    if cache_dir is not False:
        root = Path(cache_dir or os.environ.get("DRAKE_FUNNELS_CACHE", "~/.cache/drake_funnels"))
        path = root.expanduser() / f"car-{method}-{key}"
        if (path / "library.json").exists():
            return FunnelLibrary.load(path)
    dynamics = ClosedLoopDynamics.from_diagram(
        closed_loop(library[0], params, reference_as_input=True)
    )
    error_dynamics = interval.prepare_error_dynamics(dynamics, nominal_state_from_reference)

    def compute(primitive, inlet):
        return interval.compute_interval_funnel(
            primitive,
            None,
            nominal_state_from_reference,
            inlet,
            DISTURBANCE_BOUND,
            config,
            error_dynamics=error_dynamics,
            outlet_shape=inlet.M,
        )

    result = FunnelLibrary.compute(
        library,
        compute,
        Box.from_center(np.zeros(3), INITIAL_INLET_HALF_WIDTHS),
        progress=progress,
    )
    if path is not None:
        result.save(path)
    return result


def _default_interval_config():
    from drake_funnels.funnels.interval import IntervalFunnelConfig

    return IntervalFunnelConfig()


def _cache_key(method: str, params: CarParams, config=None) -> str:
    import drake_funnels

    settings = (method, params, DISTURBANCE_BOUND.tolist(), INITIAL_INLET_HALF_WIDTHS.tolist())
    if config is not None and config != _default_interval_config():
        settings = (*settings, config)
    digest = hashlib.sha256(repr(settings).encode())
    root = Path(drake_funnels.__file__).parent
    for rel in ("robots/car.py", "systems", "primitives", "funnels"):
        for file in sorted((root / rel).rglob("*.py")) if (root / rel).is_dir() else [root / rel]:
            digest.update(file.read_bytes())
    return digest.hexdigest()[:16]
