"""Containment verification of the car's funnels (issue 3, item 6).

Every car funnel is attacked on the batched twin with uniform-random, bang-bang,
constant-corner and adversarial disturbances from the inlet's corners, face centres and
interior; the worst rollouts are rerun in Drake's Simulator on the real Diagram. The "keep"
funnel is recomputed here with ``compute_interval_funnel``; the others come from
``car.funnel_library()``.

Budget: ~25 s with "keep" alone, ~1 min with the library (2 cores): ~4 s per funnel
computation, ~3-5 s of verification per funnel (about 7000 twin rollouts, ~6000 of them
adversarial, and ~7 worst cases rerun twice in Simulator).

Tests that need "left" and "right" skip, marked REAL FUNNEL MISSING, while this checkout has
no ``car.funnel_library()``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from drake_funnels.funnels.interval import IntervalFunnelConfig, compute_interval_funnel
from drake_funnels.funnels.sets import Box, Ellipsoid
from drake_funnels.funnels.verify import (
    ERROR_CONTROLLED_AGREEMENT,
    FAMILIES,
    VerificationConfig,
    initial_states,
    shrink_funnel,
    verify_funnel,
)
from drake_funnels.robots import car
from drake_funnels.systems.symbolic_dynamics import ClosedLoopDynamics

LIBRARY = car.primitive_library()
CONFIG = VerificationConfig(seed=3)
RECOMPUTED = "keep"
#: Inlet used while car.funnel_library() is missing (tests/test_interval_funnel.py's).


@pytest.fixture(scope="module")
def systems():
    """name -> (primitive, twin dynamics, Diagram for Simulator)."""
    out = {}
    for primitive in LIBRARY:
        dynamics = ClosedLoopDynamics.from_diagram(
            car.closed_loop(primitive, reference_as_input=True)
        )
        out[primitive.name] = (primitive, dynamics, car.closed_loop(primitive))
    return out


@pytest.fixture(scope="module")
def library():
    """car.funnel_library() (cached)."""
    return car.funnel_library()


@pytest.fixture(scope="module")
def funnels(library):
    """name -> Funnel: "keep" recomputed here with compute_interval_funnel (from the library's
    inlet and step), "left" and "right" from the library."""
    primitive = LIBRARY[RECOMPUTED]
    config = IntervalFunnelConfig(step=library[RECOMPUTED].metadata["step"])
    funnel = compute_interval_funnel(car.funnel_problem(primitive, inlet=library.inlet), config)
    np.testing.assert_array_equal(funnel.interval_lo, library[RECOMPUTED].interval_lo)
    np.testing.assert_array_equal(funnel.interval_hi, library[RECOMPUTED].interval_hi)
    out = {RECOMPUTED: funnel}
    out.update({name: library[name] for name in LIBRARY.names if name != RECOMPUTED})
    return out


@pytest.fixture(scope="module")
def reports(funnels, systems):
    out = {}
    for name, funnel in funnels.items():
        primitive, dynamics, diagram = systems[name]
        out[name] = verify_funnel(
            funnel, primitive, dynamics, diagram, funnel.disturbance_bound, CONFIG
        )
    return out


def _report(reports, name):
    if name not in reports:
        pytest.skip(f"REAL FUNNEL MISSING: {name!r} needs car.funnel_library() (not here yet)")
    return reports[name]


@pytest.mark.parametrize("name", LIBRARY.names)
def test_no_escapes(reports, name):
    """Zero escapes under every family, each family actually run."""
    report = _report(reports, name)
    assert set(report.rollouts) == set(FAMILIES)
    assert report.rollouts["uniform"] == CONFIG.num_uniform
    assert report.rollouts["bang_bang"] == CONFIG.num_bang_bang
    assert report.rollouts["adversarial"] > 1000
    assert report.escapes == dict.fromkeys(FAMILIES, 0), report.summary()
    assert np.all(report.smallest_margin >= 0)


@pytest.mark.parametrize("name", LIBRARY.names)
def test_worst_cases_confirmed_in_simulator(reports, name):
    """The smallest-margin rollouts (adversarial included) rerun on the Diagram: fixed-step RK3
    at 1/256 s agrees with the twin to 1e-9, Drake's error-controlled RK3 to
    ERROR_CONTROLLED_AGREEMENT (1e-4), and both stay inside (the error-controlled run up to
    its accuracy)."""
    report = _report(reports, name)
    families = {w.family for w in report.worst_cases}
    assert "adversarial" in families
    assert report.confirmed, report.summary()
    for case in report.worst_cases:
        assert case.simulator_margin >= 0
        assert case.error_controlled_margin >= -ERROR_CONTROLLED_AGREEMENT
        assert case.error_controlled_difference <= ERROR_CONTROLLED_AGREEMENT


@pytest.mark.parametrize("name", LIBRARY.names)
def test_adversarial_search_is_the_hardest(reports, name):
    """The adversarial family gets at least as close to the boundary as any other family."""
    report = _report(reports, name)
    adversarial = report.smallest_margin_by_family["adversarial"].min()
    for family in ("zero", "constant_corners", "uniform", "bang_bang"):
        assert adversarial <= report.smallest_margin_by_family[family].min()


@pytest.mark.parametrize("name", LIBRARY.names)
def test_tightness_finite_and_at_least_one(reports, name):
    """A funnel cannot be tighter than what was reached."""
    report = _report(reports, name)
    tightness = report.tightness
    assert tightness.shape == (3,)
    assert np.all(np.isfinite(tightness))
    assert np.all(tightness >= 1.0)
    # Per funnel interval as well; the loosest time is at least as loose as the whole.
    over_time = report.tightness_over_time
    assert over_time.shape == report.interval_deviation.shape
    assert np.all(over_time >= 1.0)
    assert np.all(report.worst_time_tightness >= tightness)


#: Largest funnel bound over the verifier's reach in the last 0.1 s of a funnel (its outlet).
#: Measured (seed 3): "keep" 1.03 / 1.15 / 1.15, "left" 1.03 / 1.24 / 1.28 (x, y, theta); when the
#: adversarial search did not aim at the funnel's end, "left" reached 1.29 / 1.49 in y / theta.
OUTLET_REACH = 1.35


@pytest.mark.parametrize("name", LIBRARY.names)
def test_adversarial_search_attacks_the_outlet(funnels, reports, name):
    """The outlet is what composition relies on: the search reaches near its faces."""
    funnel, report = funnels.get(name), _report(reports, name)
    k0 = int(np.searchsorted(funnel.times, funnel.duration - 0.1))
    bound = funnel.deviation_bounds()[k0:].max(axis=0)
    reached = report.interval_deviation[k0:].max(axis=0)
    assert np.all(bound / reached <= OUTLET_REACH), bound / reached


SHRINK_FROM = 0.5  # [s]; before it a funnel is pinned to its inlet box (see shrink_funnel)


@pytest.fixture(scope="module")
def shrunk_reports(funnels, systems, reports):
    """dimension -> (factor, report) for the recomputed funnel shrunk in that dimension from
    SHRINK_FROM on: by 5% of its deviation bound, or, where the funnel is more than 5% looser
    than what the verification reached after SHRINK_FROM, to 5% below that reach."""
    name = RECOMPUTED
    funnel, report = funnels[name], reports[name]
    primitive, dynamics, diagram = systems[name]
    k0 = int(np.searchsorted(funnel.times, SHRINK_FROM))
    late = funnel.deviation_bounds()[k0:].max(axis=0) / report.interval_deviation[k0:].max(axis=0)
    out = {}
    for dim in range(funnel.num_states):
        factor = 0.95 if late[dim] <= 1 / 0.95 else 0.95 / late[dim]
        shrunk = shrink_funnel(funnel, dim, factor, SHRINK_FROM)
        np.testing.assert_allclose(
            shrunk.deviation_bounds()[k0:, dim], factor * funnel.deviation_bounds()[k0:, dim]
        )
        out[dim] = (
            factor,
            verify_funnel(shrunk, primitive, dynamics, diagram, shrunk.disturbance_bound, CONFIG),
        )
    return out


def test_shrunk_funnel_is_caught(shrunk_reports, reports):
    """The recomputed funnel shrunk by 5% in its tightest dimension (about the nominal, per
    interval, from 0.5 s on) is caught by the adversarial search, and Simulator reproduces the
    worst escape.

    Do random disturbances alone catch it? Recorded for "keep" (inlet half widths 0.05 m,
    0.1 m, 0.05 rad; tightest dimension x, tightness 1.045): uniform-random 0 of 256,
    bang-bang 12 of 256, constant corners 248 of 248 (the x error is driven by a constant w_x),
    adversarial 6000 of ~6000. In y (shrunk 21% to 5% inside the reach) random 0, bang-bang 0,
    corners 124 of 248; in theta (25%) random 0, bang-bang 1, corners 0: only the adversarial
    search catches the heading shrink reliably (3596 escapes).
    """
    dim = int(np.argmin(reports[RECOMPUTED].tightness))
    factor, caught = shrunk_reports[dim]
    assert factor == 0.95
    assert caught.escapes["adversarial"] > 0, caught.summary()
    worst = caught.worst_cases[0]
    assert worst.margin < 0 and worst.dimension == dim
    assert worst.simulator_margin < 0 and worst.agrees
    random = {k: caught.escapes[k] for k in ("uniform", "bang_bang", "constant_corners")}
    print(f"tightest dim {dim}: random families' escapes {random}")


@pytest.mark.parametrize("dim", [0, 1, 2])
def test_adversarial_catches_what_random_misses(shrunk_reports, dim):
    """In every dimension the shrunk funnel is caught by the adversarial search, and the
    adversarial search goes further out than uniform-random signals do."""
    factor, caught = shrunk_reports[dim]
    assert caught.escapes["adversarial"] > 0, caught.summary()
    adversarial = caught.smallest_margin_by_family["adversarial"][dim]
    assert adversarial < 0
    assert adversarial < caught.smallest_margin_by_family["uniform"][dim]


def test_initial_states_cover_the_inlet():
    rng = np.random.default_rng(0)
    box = Box.from_center([1.0, -2.0, 0.1], [0.3, 0.2, 0.05])
    pts = initial_states(box, 10, rng)
    assert len(pts) == 8 + 6 + 1 + 10
    assert np.all(box.contains(pts))
    for corner in box.corners():
        assert np.any(np.all(pts == corner, axis=1))
    ellipsoid = Ellipsoid(np.zeros(3), np.diag([4.0, 1.0, 25.0]), 0.5)
    pts = initial_states(ellipsoid, 20, rng)
    assert np.all(ellipsoid.contains(pts))
    level = np.einsum("mi,ij,mj->m", pts, ellipsoid.S, pts)
    assert np.sum(np.isclose(level, ellipsoid.rho, rtol=1e-9)) >= 20 + 6  # boundary + axes


def test_bad_input(funnels, systems):
    primitive, dynamics, diagram = systems[RECOMPUTED]
    funnel = funnels[RECOMPUTED]
    with pytest.raises(ValueError, match="disturbance bound has 2 components"):
        verify_funnel(funnel, primitive, dynamics, None, [0.5, 1.0], CONFIG)
    with pytest.raises(ValueError, match="horizon"):
        end = primitive.nominal_state(1.0) - primitive.nominal_state(0.0)
        short = dataclasses.replace(primitive, duration=1.0, end_displacement=end)
        verify_funnel(funnel, short, dynamics, None, funnel.disturbance_bound, CONFIG)
    with pytest.raises(ValueError, match="multiple of the step"):
        VerificationConfig(switch_period=0.01)
    with pytest.raises(ValueError, match="shrink factor"):
        shrink_funnel(funnel, 0, 1.5)
