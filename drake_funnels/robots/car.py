"""The paper's highway car: kinematic bicycle + tracking controller + lane-change primitives.

    from drake_funnels.robots import car
    library = car.primitive_library()            # "left", "keep", "right"
    diagram = car.closed_loop(library["left"])   # input port "w" (3), output port "x" (3)
    funnels = car.funnel_library()               # interval funnels under car.DISTURBANCE_BOX

States are in the primitive-local frame (origin at the primitive's nominal start, x along the
road, y to the left); see ``drake_funnels.systems.bicycle`` for the reference point.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import sympy
from pydrake.systems.framework import Diagram

from drake_funnels.funnels import cache
from drake_funnels.funnels.interval import IntervalFunnelConfig, compute_interval_funnel
from drake_funnels.funnels.library import FunnelLibrary, check_workers, compute_funnel_library
from drake_funnels.funnels.problem import DisturbanceBox, FunnelProblem
from drake_funnels.funnels.sets import Box, Ellipsoid
from drake_funnels.funnels.sos import SosFunnelConfig, compute_sos_library
from drake_funnels.primitives.base import MotionPrimitive, PrimitiveLibrary, check_primitive
from drake_funnels.primitives.lane_change import LaneChangeConfig, lane_change_library
from drake_funnels.systems.bicycle import BicycleParams, BicyclePlant
from drake_funnels.systems.car_tracking import CarTrackingController, CarTrackingGains
from drake_funnels.systems.closed_loop import build_closed_loop

#: The paper's admissible disturbance box: |w_x| <= 0.5 m/s, |w_y| <= 1 m/s,
#: |w_theta| <= 0.25 rad/s (velocity disturbances, primitive-local frame).
DISTURBANCE_BOX = DisturbanceBox(
    [0.5, 1.0, 0.25], names=("w_x", "w_y", "w_theta"), units=("m/s", "m/s", "rad/s")
)

#: First guess of the common inlet of the car's funnel library (half widths, state frame).
INITIAL_INLET_HALF_WIDTHS = np.array([0.05, 0.1, 0.05])

#: Funnel methods of :func:`funnel_library`.
METHODS = ("interval", "sos")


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
    check_primitive(primitive)
    return build_closed_loop(
        f"car_closed_loop[{primitive.name}]",
        BicyclePlant(params.bicycle),
        CarTrackingController(params.gains, params.bicycle),
        None if reference_as_input else primitive.reference_trajectory,
        primitive.reference_derivative_order,
        plant_name="bicycle",
    )


def nominal_state_from_reference(r: list) -> list:
    """The nominal state (x, y, theta) as a function of the controller's reference
    (flat outputs and derivatives), in SymPy; used by the interval funnel method."""
    return [r[0], r[1], sympy.atan2(r[3], r[2])]


def initial_inlet(params: CarParams | None = None, method: str = "interval") -> Box | Ellipsoid:
    """The library's first inlet guess: the box (interval) or ellipsoid (SOS) of half widths /
    semi-axes :data:`INITIAL_INLET_HALF_WIDTHS` about the primitives' common start state."""
    start = primitive_library(params)[0].nominal_state(0.0)
    if method == "sos":
        return Ellipsoid(start, np.diag(1.0 / INITIAL_INLET_HALF_WIDTHS**2), 1.0)
    return Box.from_center(start, INITIAL_INLET_HALF_WIDTHS)


def funnel_problem(
    primitive: MotionPrimitive | None = None,
    params: CarParams | None = None,
    disturbance: DisturbanceBox | None = None,
    inlet: Box | Ellipsoid | None = None,
) -> FunnelProblem:
    """The car's funnel problem: the closed loop with its reference as input port "r",
    ``primitive`` (default "left"), ``disturbance`` (default :data:`DISTURBANCE_BOX`) and
    ``inlet`` (default :func:`initial_inlet`). Verify its funnels with
    ``funnels.verify.verify_problem``."""
    params = params if params is not None else CarParams()
    primitive = primitive if primitive is not None else primitive_library(params)[0]
    return FunnelProblem(
        closed_loop=closed_loop(primitive, params, reference_as_input=True),
        primitive=primitive,
        nominal_map=nominal_state_from_reference,
        disturbance=disturbance if disturbance is not None else DISTURBANCE_BOX,
        inlet=inlet if inlet is not None else initial_inlet(params),
    )


def _settings(method, params, step, disturbance, config):
    """The library's settings, defaults filled in: (params, box, config)."""
    if method not in METHODS:
        raise ValueError(f"unknown funnel method {method!r}; available: {METHODS}")
    params = params if params is not None else CarParams()
    disturbance = disturbance if disturbance is not None else DISTURBANCE_BOX
    if config is None:
        config = IntervalFunnelConfig() if method == "interval" else SosFunnelConfig()
    if step is not None:
        config = dataclasses.replace(config, step=step)
    return params, disturbance, config


def library_cache_path(
    method: str = "interval",
    params: CarParams | None = None,
    cache_dir: str | Path | None = None,
    step: float | None = None,
    disturbance: DisturbanceBox | None = None,
    config: IntervalFunnelConfig | SosFunnelConfig | None = None,
) -> Path | None:
    """Where :func:`funnel_library` caches the library for these settings (None: no cache)."""
    return _cache_path(method, *_settings(method, params, step, disturbance, config), cache_dir)


def _cache_path(method, params, disturbance, config, cache_dir) -> Path | None:
    settings = (params, disturbance.to_dict(), INITIAL_INLET_HALF_WIDTHS.tolist(), config)
    return cache.library_cache_path("car", method, settings, "robots/car.py", cache_dir)


def funnel_library(
    method: str = "interval",
    params: CarParams | None = None,
    cache_dir: str | Path | None = None,
    progress: bool = False,
    step: float | None = None,
    disturbance: DisturbanceBox | None = None,
    config: IntervalFunnelConfig | SosFunnelConfig | None = None,
    workers: int = 1,
) -> FunnelLibrary:
    """The car's composable funnel library, computed once and cached.

    ``method="interval"`` (default): rigorous boxes (``funnels.interval``);
    ``method="sos"``: sampled-time, Taylor-truncated ellipsoids (``funnels.sos``). ``config``
    sets the method's options (``step`` [s] overrides its time step). Every funnel holds for
    ``disturbance`` (default :data:`DISTURBANCE_BOX`). ``workers > 1`` computes an
    iteration's interval funnels on forked processes (the same funnels; POSIX only).
    ``cache_dir``: see ``funnels.cache`` (``False`` skips the cache).
    """
    params, disturbance, config = _settings(method, params, step, disturbance, config)
    path = _cache_path(method, params, disturbance, config, cache_dir)
    check_workers(workers)
    if path is not None and (path / "library.json").exists():
        return FunnelLibrary.load(path)
    problem = funnel_problem(None, params, disturbance, initial_inlet(params, method))
    primitives = primitive_library(params)
    if method == "sos":
        library = compute_sos_library(problem, primitives, config, progress=progress)
    else:
        compute = functools.partial(compute_interval_funnel, config=config)
        library = compute_funnel_library(
            problem, primitives, compute, progress=progress, workers=workers
        )
    if path is not None:
        library.save(path)
    return library


__all__ = [
    "DISTURBANCE_BOX",
    "INITIAL_INLET_HALF_WIDTHS",
    "METHODS",
    "CarParams",
    "closed_loop",
    "funnel_library",
    "funnel_problem",
    "initial_inlet",
    "library_cache_path",
    "nominal_state_from_reference",
    "primitive_library",
]
