"""The drone's interval funnels (issue 7, item 4): soundness against the real Diagram,
composability, bad input.

One funnel ("x+0.6", the sharpest turn) is computed here, as a one-primitive
``FunnelLibrary`` (so its own outlet must fit its inlet: the primitive composes with itself),
under ``drone.FUNNEL_DISTURBANCE_FRACTION`` of the paper's disturbance box, and attacked by
the containment verifier on the batched twin with random, bang-bang, constant-corner and
adversarial disturbances; the worst rollouts are rerun in Drake's Simulator on the real
Diagram. "x+0.24", the sharpest of ``drone.WHOLE_BOX_PRIMITIVES``, is computed and verified
under the paper's whole box. The seven-primitive libraries (``drone.funnel_library()``, ~3 min,
and the whole-box seven) are checked only when they are already in the disk cache.

Budget (2 cores): ~15 s for the symbolic tape, one or two funnels of ~20 s (inlet
iterations at ``FUNNEL_DISTURBANCE_FRACTION`` of the bound, step ``drone.LIBRARY_STEP``), ~35 s
of verification (32 of the inlet's 4096 corners, ~12,000 twin rollouts); at the whole box two
funnels of ~20 s (one or two) and ~60 s of verification (16 corners).
"""

from __future__ import annotations

import dataclasses
import functools
import re

import numpy as np
import pytest

from drake_funnels.funnels import interval
from drake_funnels.funnels.arithmetic.interval_arithmetic import Interval
from drake_funnels.funnels.library import (
    FunnelLibrary,
    NotComposableError,
    compute_funnel_library,
    enclose_in_inlet_shape,
)
from drake_funnels.funnels.sets import Box, Ellipsoid, Parallelotope
from drake_funnels.funnels.verify import VerificationConfig, verify_funnel
from drake_funnels.primitives.base import PrimitiveLibrary
from drake_funnels.robots import drone
from drake_funnels.systems.symbolic_dynamics import ClosedLoopDynamics

NAME = "x+0.6"
FRACTION = drone.FUNNEL_DISTURBANCE_FRACTION
BOUND = drone.DISTURBANCE_BOX.scaled(FRACTION).half_widths
PRIMITIVES = drone.primitive_library()
CONFIG = VerificationConfig(
    max_corners=32,  # of the inlet's 4096
    num_random_initial=8,
    num_uniform=128,
    num_bang_bang=128,
    num_targets=2,
    adversarial_rounds=3,
    num_confirm=2,
    seed=7,
    step=drone.VERIFICATION_STEP,
)


@pytest.fixture(scope="module")
def problem():
    """The drone's funnel problem (the library's diagonal error coordinates)."""
    return drone.funnel_problem()


@pytest.fixture(scope="module")
def tape(problem):
    return interval.interval_error_dynamics(problem)


def _self_composed(
    problem, name: str, fraction: float, max_iterations: int, primitives=PRIMITIVES
) -> FunnelLibrary:
    """The funnel of primitive ``name`` under ``fraction`` of the paper's box, from the
    library's inlet guess for that fraction, as a one-primitive library (so its own outlet
    must fit its inlet: the primitive composes with itself)."""
    problem = dataclasses.replace(
        problem,
        primitive=primitives[name],
        disturbance=drone.DISTURBANCE_BOX.scaled(fraction),
        inlet=drone.initial_inlet(disturbance_fraction=fraction),
    )
    return compute_funnel_library(
        problem,
        PrimitiveLibrary([primitives[name]]),
        functools.partial(interval.compute_interval_funnel, config=drone.interval_config()),
        progress=False,
        max_iterations=max_iterations,
        enclose=enclose_in_inlet_shape,
    )


@pytest.fixture(scope="module")
def one_primitive_library(problem):
    """The funnel of NAME from the library's first inlet guess (the Taylor-model remainder on:
    without it the method validated only half of 0.75 of the box). The guess holds its outlet
    (measured 0.972 of it at 0.8); were it a little outside, the second inlet (the outlet's
    bounds in the same shape, grown 3 %) would hold its own (measured 0.969)."""
    return _self_composed(problem, NAME, FRACTION, max_iterations=2)


@pytest.fixture(scope="module")
def report(one_primitive_library):
    primitive = PRIMITIVES[NAME]
    funnel = one_primitive_library[NAME]
    dynamics = ClosedLoopDynamics.from_diagram(
        drone.closed_loop(primitive, reference_as_input=True)
    )
    return verify_funnel(funnel, primitive, dynamics, drone.closed_loop(primitive), BOUND, CONFIG)


def test_funnel_is_rigorous_and_covers_the_primitive(one_primitive_library, tape):
    assert tape.ed.remainder_model is not None  # the Taylor-model remainder is on by default
    funnel = one_primitive_library[NAME]
    assert funnel.metadata["time_varying"]  # and so is the time-varying linearisation
    assert funnel.method == "interval"
    assert "rigorous" in funnel.soundness
    np.testing.assert_allclose(funnel.disturbance_bound, BOUND)
    assert funnel.times[0] == 0.0 and funnel.times[-1] == 1.0
    assert len(funnel.times) == round(1.0 / drone.LIBRARY_STEP) + 1
    # Every box holds the nominal at both ends of its interval, and is finite and narrow.
    nominal = PRIMITIVES[NAME].nominal_state(funnel.times)
    for ends in (nominal[:-1], nominal[1:]):
        assert np.all(funnel.interval_lo <= ends) and np.all(ends <= funnel.interval_hi)
    dev = funnel.deviation_bounds().max(axis=0)
    assert np.all(np.isfinite(dev))
    assert dev[:3].max() < 0.05  # [m], nominal motion over a step included


def test_no_escapes_under_random_bang_bang_and_adversarial_disturbances(report):
    assert report.total_escapes == 0, report.summary()
    for family in ("uniform", "bang_bang", "adversarial", "constant_corners"):
        assert report.rollouts[family] > 0
        assert report.escapes[family] == 0
    assert np.all(report.smallest_margin >= 0)
    assert np.all(report.tightness >= 1.0)
    # At every time too, no reach beyond the funnel's bound; the worst time is the loosest.
    assert report.tightness_over_time.shape == (len(report.interval_deviation), 12)
    assert np.all(report.tightness_over_time >= 1.0)
    assert np.all(report.worst_time_tightness >= report.tightness)
    # The worst cases agree between the twin and Drake's Simulator on the real Diagram.
    assert report.confirmed, report.summary()
    # The disturbance really moved the drone: the verifier reached a visible deviation.
    assert report.widest_deviation[:3].max() > 1e-4


def test_primitive_composes_with_itself(one_primitive_library):
    one_primitive_library.check_composable()
    assert one_primitive_library.composable(NAME, NAME)
    # The outlet in the next frame is near the start state: the end displacement is right.
    outlet = one_primitive_library.outlet_in_next_frame(NAME)
    lo, hi = outlet.bounding_box()
    start = PRIMITIVES[NAME].nominal_state(0.0)
    assert np.all(lo <= start) and np.all(start <= hi)


#: The sharpest of the seven turns the interval method certifies at the paper's whole
#: disturbance box (``drone.WHOLE_BOX_PRIMITIVES``; at 0.3 m the outlet comes out 1.59x the
#: inlet guess, then the funnel is undefined).
WHOLE_BOX = drone.primitive_library(drone.DroneParams(primitives=drone.WHOLE_BOX_PRIMITIVES))
GENTLE = "x+0.24"


@pytest.fixture(scope="module")
def full_box_library(problem):
    """GENTLE under the paper's whole box, from the library's inlet guess for it (the 0.75
    guess scaled linearly), as a one-primitive library ("x+0.25" measured 1.010 of that guess,
    then 0.962 of the first outlet's bounds grown 3 %)."""
    return _self_composed(problem, GENTLE, 1.0, max_iterations=3, primitives=WHOLE_BOX)


def test_gentle_turn_composes_and_holds_at_the_whole_box(full_box_library):
    """The paper's box itself (0.1 m/s^2, 0.025 N m per axis): the turn composes with itself
    and the verifier finds no escape (worst cases confirmed in Simulator)."""
    funnel = full_box_library[GENTLE]
    np.testing.assert_array_equal(funnel.disturbance_bound, drone.DISTURBANCE_BOX.half_widths)
    assert full_box_library.disturbance == drone.DISTURBANCE_BOX
    full_box_library.check_composable()
    primitive = WHOLE_BOX[GENTLE]
    dynamics = ClosedLoopDynamics.from_diagram(
        drone.closed_loop(primitive, reference_as_input=True)
    )
    config = dataclasses.replace(CONFIG, max_corners=16, adversarial_rounds=2)  # the budget
    report = verify_funnel(
        funnel, primitive, dynamics, drone.closed_loop(primitive), funnel.disturbance_bound, config
    )
    assert report.total_escapes == 0, report.summary()
    assert report.rollouts["adversarial"] > 0
    assert report.confirmed, report.summary()
    assert report.widest_deviation[:3].max() > 1e-3  # the whole box moves it by millimetres
    print(report.summary())


def test_library_with_dotted_names_saves_and_loads(one_primitive_library, tmp_path):
    """Primitive names hold a dot ("x+0.6"): saving must not truncate them (x+0.2 and x+0.6
    once both became "x+0.npz"), and the reloaded library matches its recorded hash."""
    funnel = one_primitive_library[NAME]
    twin = dataclasses.replace(funnel, primitive="x+0.2", interval_hi=funnel.interval_hi + 1.0)
    library = FunnelLibrary(
        funnels={NAME: funnel, "x+0.2": twin},
        end_displacements={NAME: PRIMITIVES[NAME].end_displacement, "x+0.2": np.zeros(12)},
        inlet=one_primitive_library.inlet,
    )
    library.save(tmp_path / "lib")
    assert sorted(p.name for p in (tmp_path / "lib").glob("*.npz")) == ["x+0.2.npz", "x+0.6.npz"]
    loaded = FunnelLibrary.load(tmp_path / "lib")
    assert loaded.hash() == library.hash()
    np.testing.assert_array_equal(loaded[NAME].interval_hi, funnel.interval_hi)
    np.testing.assert_array_equal(loaded["x+0.2"].interval_hi, twin.interval_hi)


def test_a_too_small_inlet_does_not_compose(one_primitive_library):
    funnel = one_primitive_library[NAME]
    small = FunnelLibrary(
        funnels={NAME: _with_inlet(funnel, 0.2)},
        end_displacements=one_primitive_library.end_displacements,
        inlet=one_primitive_library.inlet,
    )
    with pytest.raises(NotComposableError, match=re.escape(repr(NAME))):
        small.check_composable()


def _with_inlet(funnel, factor):

    inlet = funnel.inlet
    mid, rad = 0.5 * (inlet.lo + inlet.hi), 0.5 * (inlet.hi - inlet.lo)
    return dataclasses.replace(
        funnel, inlet=Parallelotope(inlet.M, mid - factor * rad, mid + factor * rad)
    )


def test_transform_encloses_the_inverse_and_maps_jacobians(tape):
    """``y = P x``: the enclosure Q of P^-1 holds X = inv(P), and the Jacobian the tape returns
    in y equals P J X of the state Jacobian at a point (controller coordinates, non-diagonal)."""
    saved = tape.P.copy()
    try:
        tape.set_transform(np.eye(12))
        args = [0.0] * 18 + list(PRIMITIVES[NAME].reference(0.4)) + [0.0] * 20
        J = np.array(tape.jac_ew_point(*args), dtype=float).reshape(12, 18)
        P = drone.error_transform()
        tape.set_transform(P)
        assert np.abs(P - np.diag(np.diag(P))).max() > 1.0  # really couples the states
        assert np.all(tape.Q.lo <= tape.X) and np.all(tape.X <= tape.Q.hi)
        assert tape.Q_delta < 1e-10
        Jy = np.array(tape.jac_ew_point(*args), dtype=float).reshape(12, 18)
        np.testing.assert_allclose(Jy[:, :12], P @ J[:, :12] @ np.linalg.inv(P), atol=1e-6)
        np.testing.assert_allclose(Jy[:, 12:], P @ J[:, 12:], atol=1e-6)
        # x -> y -> x round trip in interval arithmetic encloses the original point.
        x = [Interval(v) for v in np.linspace(-0.3, 0.7, 12)]
        back = tape.to_e(tape.to_y(x))
        assert all(b.lo <= v.lo <= b.hi for b, v in zip(back, x, strict=True))
    finally:
        tape.set_transform(saved)


def test_inlet_shape_is_the_controllers_error_coordinates(tape):
    """``inlet_shape``: Drake's linearisation in cruise equals the tape's Jacobian there; the
    rows are position, position + velocity / (2 wp), attitude relative to the commanded one,
    rates; the inlet holds the start state and is a thin slice of its bounding box."""
    A = drone.cruise_linearisation()
    saved = tape.P.copy()
    try:
        tape.set_transform(np.eye(12))
        args = [0.0] * 18 + list(drone.CRUISE_REFERENCE) + [0.0] * 20
        J = np.array(tape.jac_ew_point(*args), dtype=float).reshape(12, 18)
    finally:
        tape.set_transform(saved)
    np.testing.assert_allclose(A, J[:, :12], rtol=1e-9, atol=1e-9)
    M = drone.inlet_shape()
    np.testing.assert_array_equal(np.abs(M).max(axis=1), np.ones(12))
    np.testing.assert_array_equal(M[:3], np.eye(12)[:3])
    np.testing.assert_array_equal(M[9:], np.eye(12)[9:])
    np.testing.assert_allclose(M[6:9, 6:9], np.eye(3) / 2.5)  # K_v / K_p = 2 zeta / wp
    # The attitude rows cancel the linearised angular acceleration the position and velocity
    # errors command: M[rpy] e lies in the span of the attitude loop's own error.
    A_wr = A[9:12, 3:6]
    rows = (
        np.linalg.solve(A_wr, A[9:12]) / np.abs(np.linalg.solve(A_wr, A[9:12])).max(axis=1)[:, None]
    )
    np.testing.assert_allclose(M[3:6, :9], rows[:, :9], atol=1e-9)
    inlet = drone.initial_inlet(shape=M)
    x0 = PRIMITIVES[0].nominal_state(0.0)
    assert inlet.contains(x0)
    np.testing.assert_allclose(0.5 * (inlet.hi - inlet.lo), drone.inlet_guess())
    half = drone.initial_inlet(disturbance_fraction=0.5 * FRACTION, shape=M)
    np.testing.assert_allclose(half.hi - half.lo, 0.5 * (inlet.hi - inlet.lo))
    # Most of the inlet's bounding box lies outside it (the box corners no state reaches):
    # volume ratio 0.026, and as many of 2,000 uniform samples of the box inside.
    lo, hi = inlet.bounding_box()
    volume_ratio = np.prod(inlet.hi - inlet.lo) / abs(np.linalg.det(M)) / np.prod(hi - lo)
    assert volume_ratio < 0.05
    samples = np.random.default_rng(3).uniform(lo, hi, size=(2000, 12))
    assert abs(inlet.contains(samples).mean() - volume_ratio) < 0.015
    with pytest.raises(ValueError, match="12x12"):
        drone.initial_inlet(shape=np.eye(3))


def test_bad_input_raises_clear_errors(problem, tape):
    with pytest.raises(ValueError, match="unknown funnel method"):
        drone.funnel_library(method="taylor", cache_dir=False)
    with pytest.raises(NotImplementedError, match="SOS"):
        drone.funnel_library(method="sos", cache_dir=False)
    for fraction in (0.0, -0.1, 1.5, float("nan")):
        with pytest.raises(
            ValueError, match=f"disturbance_fraction must lie in .0, 1., got {fraction}"
        ):
            drone.funnel_library(disturbance_fraction=fraction, cache_dir=False)
        with pytest.raises(ValueError, match="disturbance_fraction must lie in"):
            drone.inlet_guess(fraction)
    np.testing.assert_allclose(drone.inlet_guess(0.5 * FRACTION), 0.5 * drone.inlet_guess())
    with pytest.raises(ValueError, match="step"):
        drone.funnel_library(step=-1.0, cache_dir=False)
    with pytest.raises(ValueError, match="12"):
        problem.with_inlet(Box.from_center(np.zeros(3), 0.1))
    with pytest.raises(TypeError, match="Box or Parallelotope"):
        ellipsoid = Ellipsoid(np.zeros(12), np.eye(12), 1.0)
        interval.compute_interval_funnel(problem.with_inlet(ellipsoid))
    with pytest.raises(ValueError, match="Singular matrix|ill-conditioned"):
        tape.set_transform(np.diag([1.0] * 11 + [0.0]))
    with pytest.raises(ValueError, match="finite"):
        tape.set_transform(np.eye(3))


@pytest.mark.parametrize("whole_box", [False, True], ids=["default", "whole_box"])
def test_cached_library_composes_and_contains(whole_box):
    """The seven-primitive libraries, when already computed and cached (tools/drone_funnels.py;
    ``--fraction 1 --lateral-offsets -0.24 -0.16 -0.08 0 0.08 0.16 0.24`` for the whole box)."""
    params = drone.DroneParams(primitives=drone.WHOLE_BOX_PRIMITIVES) if whole_box else None
    fraction = 1.0 if whole_box else FRACTION
    path = drone.library_cache_path(params=params, disturbance_fraction=fraction)
    if not (path / "library.json").exists():
        pytest.skip(f"the library is not cached at {path} (run tools/drone_funnels.py)")
    library = drone.funnel_library(params=params, disturbance_fraction=fraction)
    assert library.names == (WHOLE_BOX if whole_box else PRIMITIVES).names
    library.check_composable()
    assert library.composability_matrix().all()
    for funnel in library:
        np.testing.assert_allclose(
            funnel.disturbance_bound, drone.DISTURBANCE_BOX.scaled(fraction).half_widths
        )
        assert funnel.method == "interval"


def test_drone_tool_saves_the_reach_per_time_for_reloading(report, one_primitive_library, tmp_path):
    """tools/drone_funnels.py writes the per-interval bound, reach and ratio; they reload as
    the report has them."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parents[1] / "tools" / "drone_funnels.py"
    spec = importlib.util.spec_from_file_location("drone_funnels_tool", path)
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    funnel = one_primitive_library[NAME]
    saved = tool.save_reach({NAME: report}, {NAME: funnel}, tmp_path / "verification.npz")
    with np.load(saved) as data:
        np.testing.assert_array_equal(data[f"{NAME}__tightness"], report.tightness_over_time)
        np.testing.assert_array_equal(data[f"{NAME}__bound"], funnel.deviation_bounds())
        np.testing.assert_array_equal(data[f"{NAME}__reached"], report.interval_deviation)
        np.testing.assert_array_equal(data[f"{NAME}__times"], funnel.times[:-1])
