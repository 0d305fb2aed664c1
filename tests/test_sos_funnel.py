"""The SOS funnel method: containment under attack, composability, the post-solve checks."""

from __future__ import annotations

import numpy as np
import pytest

from drake_funnels.funnels import sos
from drake_funnels.funnels.library import FunnelLibrary, NotComposableError
from drake_funnels.funnels.sets import Box, Ellipsoid, Parallelotope
from drake_funnels.funnels.sos.checks import between_samples_check, remainder_rate
from drake_funnels.funnels.sos.error_dynamics import jacobians, reference_and_rate
from drake_funnels.funnels.verify import VerificationConfig, shrink_funnel, verify_funnel
from drake_funnels.robots import car
from drake_funnels.systems.symbolic_dynamics import ClosedLoopDynamics

PRIMITIVES = car.primitive_library()
GAMMA = car.DISTURBANCE_BOX.half_widths
CONFIG = VerificationConfig(
    num_random_initial=8,
    num_uniform=128,
    num_bang_bang=128,
    num_targets=2,
    adversarial_rounds=4,
    num_confirm=2,
    seed=3,
)


@pytest.fixture(scope="module")
def error_dynamics():
    dynamics = ClosedLoopDynamics.from_diagram(
        car.closed_loop(PRIMITIVES[0], reference_as_input=True)
    )
    return sos.prepare_sos_error_dynamics(dynamics, car.nominal_state_from_reference)


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    return car.funnel_library(method="sos", cache_dir=tmp_path_factory.mktemp("sos_cache"))


@pytest.fixture(scope="module")
def left(library, error_dynamics):
    """The "left" funnel recomputed from the library's inlet."""
    return sos.compute_sos_funnel(car.funnel_problem(PRIMITIVES["left"], inlet=library.inlet))


def _dynamics(name):
    return ClosedLoopDynamics.from_diagram(
        car.closed_loop(PRIMITIVES[name], reference_as_input=True)
    )


def test_recomputed_funnel_matches_library_and_passes_its_checks(left, library):
    stored = library["left"]
    np.testing.assert_allclose(left.interval_lo, stored.interval_lo, rtol=0, atol=1e-9)
    np.testing.assert_allclose(left.interval_hi, stored.interval_hi, rtol=0, atol=1e-9)
    assert left.method == "sos"
    assert "not rigorous" in left.soundness and "sampled" in left.soundness
    meta = left.metadata
    assert meta["gram_check_passed"] and meta["smallest_gram_margin"] > 0
    assert meta["between_samples"]["violations"] == 0
    assert meta["guard_slack"] > 0
    assert meta["basis_size"] == 13  # affine disturbance: y-monomials of degree <= 2 and v
    assert np.all(left.arrays["remainder_rate"] > 0)
    # The funnel's boxes hold the ellipsoids at the grid times, about the nominal the funnel
    # is built on, x_nom(r(t)) (car.nominal_state_from_reference; ``left.nominal`` is the
    # primitive's cubic spline through samples of it, up to 1e-10 off between them).
    P, rho = left.arrays["P"], left.arrays["rho"]
    half = np.sqrt(rho[:, None] * np.diagonal(P, axis1=1, axis2=2))
    r = PRIMITIVES["left"].reference(left.times)
    exact = np.stack([r[:, 0], r[:, 1], np.arctan2(r[:, 3], r[:, 2])], axis=1)
    assert np.all(np.abs(exact - left.nominal) < 1e-9)
    assert np.all(left.interval_hi - exact[1:] >= half[1:] - 1e-12)
    assert np.all(exact[:-1] - left.interval_lo >= half[:-1] - 1e-12)
    assert isinstance(left.outlet, Ellipsoid) and isinstance(left.inlet, Ellipsoid)


def test_sos_funnel_survives_random_bang_bang_and_adversarial_disturbances(left):
    report = verify_funnel(
        left,
        PRIMITIVES["left"],
        _dynamics("left"),
        car.closed_loop(PRIMITIVES["left"]),
        GAMMA,
        CONFIG,
    )
    assert {"uniform", "bang_bang", "adversarial"} <= set(report.rollouts)
    assert report.total_escapes == 0, report.summary()
    assert np.all(report.smallest_margin > 0)
    assert np.all(report.tightness >= 1.0)
    assert report.confirmed


def test_verifier_catches_a_shrunk_sos_funnel(left):
    shrunk = shrink_funnel(left, dimension=1, factor=0.5)
    report = verify_funnel(shrunk, PRIMITIVES["left"], _dynamics("left"), None, GAMMA, CONFIG)
    assert report.total_escapes > 0


def test_sos_library_composes_and_round_trips(library, tmp_path):
    assert library.method == "sos"
    assert isinstance(library.inlet, Ellipsoid)
    library.check_composable()
    assert library.composability_matrix().all()
    loaded = FunnelLibrary.load(library.save(tmp_path / "lib"))
    assert isinstance(loaded.inlet, Ellipsoid)
    assert loaded.hash() == library.hash()
    loaded.check_composable()
    # A smaller inlet no longer holds the outlets.
    small = Ellipsoid(library.inlet.center, library.inlet.S, 0.5 * library.inlet.rho)
    for funnel in library:
        funnel.inlet = small
    with pytest.raises(NotComposableError):
        library.check_composable()
    for funnel in library:
        funnel.inlet = loaded.inlet


def test_ellipsoid_containment_checks():
    S = np.diag([1.0, 4.0, 9.0])
    outer = Ellipsoid(np.zeros(3), S, 1.0)
    assert Ellipsoid(np.zeros(3), S, 0.81).is_subset_of(outer)
    assert not Ellipsoid(np.zeros(3), S, 1.21).is_subset_of(outer)
    assert Ellipsoid(np.array([0.05, 0, 0]), S, 0.8).is_subset_of(outer)
    assert not Ellipsoid(np.array([0.2, 0, 0]), S, 0.8).is_subset_of(outer)
    half = 1.0 / np.sqrt(np.diag(S))
    assert outer.is_subset_of(Box(-half, half))
    assert not outer.is_subset_of(Box(-0.99 * half, half))
    parts = [
        Ellipsoid(np.zeros(3), np.diag([1, 100, 100.0]), 1.0),
        Ellipsoid(np.array([0, 0.01, 0]), np.diag([100, 1, 100.0]), 1.0),
    ]
    hull = sos.enclosing_ellipsoid(parts, np.zeros(3), 0.03)
    assert all(e.is_subset_of(hull) for e in parts)
    assert not hull.is_subset_of(parts[0])


def test_post_solve_check_and_between_samples_check(error_dynamics, left):
    ed = error_dynamics
    builder = sos.SosProgramBuilder(ed, sos.SosFunnelConfig())
    r, rd = reference_and_rate(PRIMITIVES["left"], np.array([0.7]))
    i = int(round(0.7 / left.metadata["step"]))
    P, rho = left.arrays["P"][i], left.arrays["rho"][i]
    A, B = jacobians(ed, r, rd)
    weights = np.exp(left.metadata["shape_log_weights"])
    Pdot = sos.shape_rhs(P, A[0], B[0], GAMMA, weights)
    taylor = builder.taylor(r[0], rd[0])
    sigma, lam_min, residual, _ = builder.solve(taylor, np.linalg.cholesky(P), Pdot, rho, GAMMA)
    assert lam_min >= 0.5 * builder.config.gram_margin
    assert residual < 1e-3 * builder.config.gram_margin
    assert sos.SampleCertificate(sigma, 0.0, lam_min, residual, 0.0).checked
    assert not sos.SampleCertificate(sigma, 0.0, 1e-9, 1e-8, 0.0).checked
    # A larger level makes the nonlinearity and the Taylor remainder matter more.
    rem = [remainder_rate(ed, P, s * rho, GAMMA, r[0], rd[0]) for s in (1, 4)]
    assert 0 < rem[0] < rem[1]
    # The between-samples check flags a rate that is too small.
    K = len(left.times) - 1
    ref, ref_rate = reference_and_rate(PRIMITIVES["left"], left.times)
    A0, B0 = jacobians(ed, ref, ref_rate)
    Pdots = np.stack(
        [sos.shape_rhs(left.arrays["P"][j], A0[j], B0[j], GAMMA, weights) for j in range(K + 1)]
    )
    rate = np.log(left.arrays["rho"][1:] / left.arrays["rho"][:-1]) / left.metadata["step"]
    args = (ed, left.arrays["P"], Pdots, left.arrays["rho"])
    good = between_samples_check(*args, rate, ref, ref_rate, GAMMA, builder.config)
    bad = between_samples_check(*args, rate - 5.0, ref, ref_rate, GAMMA, builder.config)
    assert good["violations"] == 0
    assert bad["violations"] > 0


def test_a_sample_that_misses_the_post_solve_check_is_solved_again_with_a_larger_margin(
    error_dynamics, monkeypatch
):
    """Where the solver's Gram matrix misses the check (its PSD violation above the margin),
    the sample is solved again with 10x, then 100x the margin; the first that passes is kept,
    and the solve times add up. Three misses return the last (the caller raises)."""
    builder = sos.SosProgramBuilder(error_dynamics, sos.SosFunnelConfig(gram_margin=1e-6))
    margins = []

    def fake(taylor, L, Pdot, rho, gamma, margin, passes_at):
        margins.append(margin)
        lam_min = margin if margin >= passes_at else -margin
        return (0.5, lam_min, 1e-9, 1.0)

    monkeypatch.setattr(builder, "solve_once", lambda *a: fake(*a, passes_at=1e-5 * (1 - 1e-9)))
    sigma, lam_min, residual, elapsed = builder.solve(None, None, None, 1.0, None)
    assert margins == pytest.approx([1e-6, 1e-5]) and lam_min >= residual and elapsed == 2.0
    margins.clear()
    monkeypatch.setattr(builder, "solve_once", lambda *a: fake(*a, passes_at=1.0))
    sigma, lam_min, residual, elapsed = builder.solve(None, None, None, 1.0, None)
    assert margins == pytest.approx([1e-6, 1e-5, 1e-4]) and lam_min < residual
    assert not sos.SampleCertificate(sigma, 0.0, lam_min, residual, elapsed).checked


def test_bad_input(error_dynamics):
    p = PRIMITIVES["keep"]
    inlet = Ellipsoid(np.zeros(3), np.eye(3) * 400, 1.0)

    def run(**kw):
        args = dict(
            primitive=p,
            error_dynamics=error_dynamics,
            inlet=inlet,
            disturbance_bound=GAMMA,
            nominal_map=car.nominal_state_from_reference,
        )
        return sos.integrate_sos_funnel(**(args | kw))

    with pytest.raises(TypeError, match="Box or Ellipsoid"):
        run(inlet=Parallelotope.from_box(Box(-np.ones(3), np.ones(3))))
    with pytest.raises(ValueError, match="disturbance bound"):
        run(disturbance_bound=[0.5, 1.0])
    with pytest.raises(ValueError, match="positive"):
        run(disturbance_bound=[0.5, 0.0, 0.25])
    with pytest.raises(ValueError, match="dimensions"):
        run(inlet=Ellipsoid(np.zeros(2), np.eye(2), 1.0))
    with pytest.raises(ValueError, match="multiple"):
        run(config=sos.SosFunnelConfig(step=0.3))
    with pytest.raises(ValueError, match="taylor_order"):
        run(config=sos.SosFunnelConfig(taylor_order=5))
    with pytest.raises(ValueError, match="solver"):
        sos.SosFunnelConfig(solver="mosek")
    with pytest.raises(ValueError, match="certificate_stride"):
        sos.SosFunnelConfig(certificate_stride=0)
    with pytest.raises(ValueError, match="margin"):
        sos.compute_sos_library(car.funnel_problem(inlet=inlet), PRIMITIVES, margin=0.0)
    with pytest.raises(TypeError, match="Ellipsoid"):
        sos.compute_sos_library(car.funnel_problem(), PRIMITIVES)
