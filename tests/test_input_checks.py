"""Bad input to the public constructors and entry points raises an error naming the bad value.

Each case is (callable, error type, regex the message must match). Without its check, each
case here would be silently accepted or refused with an unclear error.
"""

from __future__ import annotations

import json
import types

import numpy as np
import pytest

from drake_funnels.funnels import library
from drake_funnels.funnels.funnel import Funnel
from drake_funnels.funnels.sets import Box, Ellipsoid, Parallelotope, Zonotope, set_from_dict
from drake_funnels.funnels.sos import SosFunnelConfig
from drake_funnels.funnels.verify import VerificationConfig, initial_states, shrink_funnel
from drake_funnels.learning import bound_log, es, evaluation, expert, pac_bayes, policy
from drake_funnels.learning.backends import (
    InProcessBackend,
    ProcessPoolBackend,
    TargetDistanceCost,
    make_backend,
    split_blocks,
)
from drake_funnels.learning.certificate import Certificate, compute_certificate
from drake_funnels.learning.seeds import SeedPlan, SeedRange
from drake_funnels.planning import planner
from drake_funnels.primitives import drone_primitives, lane_change
from drake_funnels.robots import car
from drake_funnels.rollouts import disturbances as dist
from drake_funnels.rollouts import twin
from drake_funnels.rollouts.simulator import IntegratorSettings
from drake_funnels.scenarios.highway import HighwayScenarioConfig

NAN, INF = float("nan"), float("inf")
RNG = np.random.default_rng(0)


def _ids(cases):
    return [c[0] for c in cases]


def _check(make, error, match):
    with pytest.raises(error, match=match):
        make()


# -- sets -----------------------------------------------------------------------------------
SET_CASES = [
    (
        "box nan",
        lambda: Box([0.0, NAN], [1, 1]),
        ValueError,
        r"Box\.lo must be finite, got lo\[1\] = nan",
    ),
    (
        "box inf hi",
        lambda: Box([0, 0], [1, INF]),
        ValueError,
        r"Box\.hi must be finite, got hi\[1\] = inf",
    ),
    (
        "box inverted",
        lambda: Box([0, 2], [1, 1]),
        ValueError,
        r"inverted in dimensions \[1\]: lo\[1\] = 2\.0 > hi\[1\] = 1\.0",
    ),
    (
        "box from_center nan",
        lambda: Box.from_center([0, 0], [0.1, NAN]),
        ValueError,
        r"half_width must be finite, got half_width\[1\] = nan",
    ),
    (
        "box from_center negative",
        lambda: Box.from_center([0, 0], [0.1, -0.2]),
        ValueError,
        r"non-negative, got half_width\[1\] = -0\.2",
    ),
    (
        "box from_center size",
        lambda: Box.from_center([0, 0, 0], [0.1, 0.2]),
        ValueError,
        r"half_width must be a scalar or have 3 entries.*\(2,\)",
    ),
    (
        "ellipsoid nan center",
        lambda: Ellipsoid([NAN, 0], np.eye(2), 1.0),
        ValueError,
        r"Ellipsoid\.center must be finite, got center\[0\] = nan",
    ),
    (
        "ellipsoid matrix center",
        lambda: Ellipsoid(np.zeros((2, 1)), np.eye(2), 1.0),
        ValueError,
        r"Ellipsoid\.center must be a non-empty vector, got shape \(2, 1\)",
    ),
    (
        "ellipsoid nan S",
        lambda: Ellipsoid([0, 0], [[1, 0], [0, NAN]], 1.0),
        ValueError,
        r"Ellipsoid\.S must be finite, got S\[1, 1\] = nan",
    ),
    (
        "ellipsoid S shape",
        lambda: Ellipsoid([0, 0], np.eye(3), 1.0),
        ValueError,
        r"S must be 2x2, got \(3, 3\)",
    ),
    (
        "ellipsoid non-symmetric S",
        lambda: Ellipsoid([0, 0], [[1, 0.5], [0, 1]], 1.0),
        ValueError,
        r"symmetric, got S\[0, 1\] = 0\.5 and S\[1, 0\] = 0\.0",
    ),
    (
        "ellipsoid indefinite S",
        lambda: Ellipsoid([0, 0], np.diag([1.0, -2.0]), 1.0),
        ValueError,
        r"positive definite, got smallest eigenvalue -2",
    ),
    (
        "ellipsoid nan rho",
        lambda: Ellipsoid([0, 0], np.eye(2), NAN),
        ValueError,
        r"rho must be positive and finite, got nan",
    ),
    (
        "ellipsoid string rho",
        lambda: Ellipsoid([0, 0], np.eye(2), "1"),
        TypeError,
        r"Ellipsoid\.rho must be a real number, got '1'",
    ),
    (
        "zonotope nan center",
        lambda: Zonotope([0, NAN], np.eye(2)),
        ValueError,
        r"Zonotope\.center must be finite, got center\[1\] = nan",
    ),
    (
        "zonotope nan generator",
        lambda: Zonotope([0, 0], [[1, 0], [NAN, 1]]),
        ValueError,
        r"generators must be finite, got generators\[1, 0\] = nan",
    ),
    (
        "zonotope transposed generators",
        lambda: Zonotope([0, 0], np.ones((3, 2))),
        ValueError,
        r"generators must have shape \(n, m\) with n = 2.*got \(3, 2\)",
    ),
    (
        "parallelotope nan M",
        lambda: Parallelotope([[1, 0], [0, NAN]], [0, 0], [1, 1]),
        ValueError,
        r"M must be finite, got M\[1, 1\] = nan",
    ),
    (
        "parallelotope singular M",
        lambda: Parallelotope(np.zeros((2, 2)), [0, 0], [1, 1]),
        ValueError,
        r"ill-conditioned: cond\(M\) = inf",
    ),
    (
        "parallelotope nan lo",
        lambda: Parallelotope(np.eye(2), [NAN, 0], [1, 1]),
        ValueError,
        r"parallelotope\.lo must be finite, got lo\[0\] = nan",
    ),
    (
        "box contains wrong size",
        lambda: Box(-np.ones(3), np.ones(3)).contains([0.5]),
        ValueError,
        r"Box\.contains: points must have 3 components, got \(1,\)",
    ),
    (
        "box translate wrong size",
        lambda: Box(-np.ones(3), np.ones(3)).translate([0.5]),
        ValueError,
        r"Box\.translate: offset must have 3 entries, got shape \(1,\)",
    ),
    (
        "ellipsoid contains wrong size",
        lambda: Ellipsoid(np.zeros(2), np.eye(2), 1.0).contains(np.zeros((4, 3))),
        ValueError,
        r"Ellipsoid\.contains: points must have 2 components, got \(4, 3\)",
    ),
    (
        "zonotope translate nan",
        lambda: Zonotope([0, 0], np.eye(2)).translate([0.0, NAN]),
        ValueError,
        r"Zonotope\.translate offset must be finite, got offset\[1\] = nan",
    ),
    (
        "parallelotope translate wrong size",
        lambda: Parallelotope.from_box(Box(-np.ones(2), np.ones(2))).translate(np.zeros(3)),
        ValueError,
        r"Parallelotope\.translate: offset must have 2 entries, got shape \(3,\)",
    ),
    (
        "box in box of another dimension",
        lambda: Box([0.0], [1.0]).is_subset_of(Box(-np.ones(3), np.ones(3))),
        ValueError,
        r"cannot test a 1-dimensional Box against a 3-dimensional Box",
    ),
    (
        "set_from_dict missing key",
        lambda: set_from_dict({"type": "box", "lo": [0]}),
        ValueError,
        r"box dict lacks \['hi'\]",
    ),
    (
        "set_from_dict no type",
        lambda: set_from_dict({"lo": [0]}),
        ValueError,
        r"unknown set type None",
    ),
    ("set_from_dict not a dict", lambda: set_from_dict([0, 1]), TypeError, r"got list"),
]


@pytest.mark.parametrize("name,make,error,match", SET_CASES, ids=_ids(SET_CASES))
def test_sets(name, make, error, match):
    _check(make, error, match)


# -- Funnel ---------------------------------------------------------------------------------
def _funnel(**kw) -> Funnel:
    args = dict(
        primitive="keep",
        times=[0.0, 1.0, 2.0],
        interval_lo=-np.ones((2, 3)),
        interval_hi=np.ones((2, 3)),
        nominal=np.zeros((3, 3)),
        inlet=Box(-np.ones(3), np.ones(3)),
        outlet=Box(-np.ones(3), np.ones(3)),
        method="test",
        soundness="none",
        disturbance_bound=np.zeros(3),
    )
    return Funnel(**(args | kw))


def _lo(i, j, value):
    lo = -np.ones((2, 3))
    lo[i, j] = value
    return lo


FUNNEL_CASES = [
    (
        "nan time",
        dict(times=[0.0, NAN, 2.0]),
        ValueError,
        r"Funnel\.times must be finite, got times\[1\] = nan",
    ),
    (
        "inf time",
        dict(times=[0.0, 1.0, INF]),
        ValueError,
        r"Funnel\.times must be finite, got times\[2\] = inf",
    ),
    (
        "decreasing times",
        dict(times=[0.0, 2.0, 1.0]),
        ValueError,
        r"strictly increasing, got times\[2\] = 1\.0 after times\[1\] = 2\.0",
    ),
    ("one time", dict(times=[0.0]), ValueError, r"at least 2 points, got shape \(1,\)"),
    ("box rows", dict(times=[0.0, 1.0]), ValueError, r"shape \(1, n\) for 2 times, got \(2, 3\)"),
    (
        "vector boxes",
        dict(interval_lo=np.zeros(2), interval_hi=np.ones(2)),
        ValueError,
        r"shape \(2, n\) for 3 times, got \(2,\)",
    ),
    (
        "nan box",
        dict(interval_lo=_lo(1, 2, NAN)),
        ValueError,
        r"interval_lo has a NaN: interval_lo\[1, 2\] = nan",
    ),
    (
        "inverted box",
        dict(interval_lo=_lo(0, 1, 3.0)),
        ValueError,
        r"inverted: interval_lo\[0, 1\] = 3\.0 > interval_hi\[0, 1\] = 1\.0",
    ),
    (
        "nominal shape",
        dict(nominal=np.zeros((3, 1))),
        ValueError,
        r"nominal must have shape \(3, 3\).*got \(3, 1\)",
    ),
    (
        "nan nominal",
        dict(nominal=np.full((3, 3), NAN)),
        ValueError,
        r"nominal must be finite, got nominal\[0, 0\] = nan",
    ),
    (
        "inlet dimension",
        dict(inlet=Box(-np.ones(2), np.ones(2))),
        ValueError,
        r"Funnel\.inlet has 2 dimensions, the funnel's states 3",
    ),
    (
        "outlet dimension",
        dict(outlet=Ellipsoid(np.zeros(4), np.eye(4), 1.0)),
        ValueError,
        r"Funnel\.outlet has 4 dimensions",
    ),
    (
        "inlet type",
        dict(inlet=(-1.0, 1.0)),
        TypeError,
        r"Funnel\.inlet must be a Box, Ellipsoid.*got tuple",
    ),
    (
        "negative disturbance bound",
        dict(disturbance_bound=[0.0, -0.1, 0.0]),
        ValueError,
        r"non-negative, got disturbance_bound\[1\] = -0\.1",
    ),
    (
        "nan disturbance bound",
        dict(disturbance_bound=[NAN, 0.0, 0.0]),
        ValueError,
        r"disturbance_bound must be finite, got disturbance_bound\[0\] = nan",
    ),
    (
        "matrix disturbance bound",
        dict(disturbance_bound=np.zeros((3, 1))),
        ValueError,
        r"disturbance_bound must be a vector, got shape \(3, 1\)",
    ),
]


@pytest.mark.parametrize("name,kw,error,match", FUNNEL_CASES, ids=_ids(FUNNEL_CASES))
def test_funnel(name, kw, error, match):
    _check(lambda: _funnel(**kw), error, match)


QUERY_CASES = [
    ("nan time", lambda f: f.bounding_box(np.array([0.5, NAN])), r"time must not be NaN"),
    ("late time", lambda f: f.bounding_box(3.0), r"outside the funnel's horizon \[0\.0, 2\.0\]"),
    ("state size", lambda f: f.contains(0.5, np.zeros(2)), r"states must have 3 components"),
]


@pytest.mark.parametrize("name,query,match", QUERY_CASES, ids=_ids(QUERY_CASES))
def test_funnel_queries(name, query, match):
    funnel = _funnel()
    _check(lambda: query(funnel), ValueError, match)


def _write_not_a_funnel(tmp_path, what: str):
    stem = tmp_path / "f"
    _funnel().save(stem)
    if what == "json garbage":
        (tmp_path / "f.json").write_text("not json {")
    elif what == "json keys":
        (tmp_path / "f.json").write_text(json.dumps({"primitive": "keep"}))
    elif what == "npz garbage":
        (tmp_path / "f.npz").write_bytes(b"not an archive")
    elif what == "npz keys":
        np.savez(tmp_path / "f.npz", times=np.arange(3.0))
    elif what == "missing npz":
        (tmp_path / "f.npz").unlink()
    return stem


LOAD_CASES = [
    ("json garbage", ValueError, r"f\.json' is not a saved funnel"),
    ("json keys", ValueError, r"f\.json' is not a saved funnel: it lacks \['method'"),
    ("npz garbage", ValueError, r"f\.npz' is not a saved funnel"),
    ("npz keys", ValueError, r"f\.npz' is not a saved funnel: it lacks \['interval_lo'"),
    ("missing npz", FileNotFoundError, r"no saved funnel at .*f\.npz' is missing"),
]


@pytest.mark.parametrize("what,error,match", LOAD_CASES, ids=_ids(LOAD_CASES))
def test_funnel_load_of_a_file_that_is_not_one(tmp_path, what, error, match):
    stem = _write_not_a_funnel(tmp_path, what)
    _check(lambda: Funnel.load(stem), error, match)


def test_funnel_round_trip_still_loads(tmp_path):
    funnel = _funnel()
    loaded = Funnel.load(funnel.save(tmp_path / "ok"))
    np.testing.assert_array_equal(loaded.interval_hi, funnel.interval_hi)


# -- verification ---------------------------------------------------------------------------
VERIFY_CASES = [
    (
        "nan step",
        lambda: VerificationConfig(step=NAN),
        ValueError,
        r"VerificationConfig\.step must be positive and finite, got nan",
    ),
    (
        "inf switch period",
        lambda: VerificationConfig(switch_period=INF),
        ValueError,
        r"switch_period must be positive and finite, got inf",
    ),
    (
        "nan switch probability",
        lambda: VerificationConfig(switch_probability=NAN),
        ValueError,
        r"switch_probability must lie in \[0, 1\], got nan",
    ),
    (
        "switch probability > 1",
        lambda: VerificationConfig(switch_probability=1.5),
        ValueError,
        r"switch_probability must lie in \[0, 1\], got 1\.5",
    ),
    (
        "nan target separation",
        lambda: VerificationConfig(target_separation=NAN),
        ValueError,
        r"target_separation must be finite and >= 0, got nan",
    ),
    (
        "negative rounds",
        lambda: VerificationConfig(adversarial_rounds=-1),
        ValueError,
        r"adversarial_rounds must be an integer >= 0, got -1",
    ),
    (
        "fractional rollouts",
        lambda: VerificationConfig(num_uniform=2.5),
        ValueError,
        r"num_uniform must be an integer >= 0, got 2\.5",
    ),
    (
        "nan rollouts",
        lambda: VerificationConfig(num_bang_bang=NAN),
        ValueError,
        r"num_bang_bang must be an integer >= 0, got nan",
    ),
    (
        "zero batch",
        lambda: VerificationConfig(batch_size=0),
        ValueError,
        r"batch_size must be an integer >= 1, got 0",
    ),
    (
        "negative corners",
        lambda: VerificationConfig(max_corners=-2),
        ValueError,
        r"max_corners must be an integer >= 0, got -2",
    ),
    (
        "negative random states",
        lambda: initial_states(Box(-np.ones(2), np.ones(2)), -1, RNG),
        ValueError,
        r"num_random must be an integer >= 0, got -1",
    ),
    (
        "shrink dimension -1",
        lambda: shrink_funnel(_funnel(), -1, 0.5),
        ValueError,
        r"dimension must lie in \[0, 3\).*got -1",
    ),
    (
        "shrink dimension 3",
        lambda: shrink_funnel(_funnel(), 3, 0.5),
        ValueError,
        r"dimension must lie in \[0, 3\).*got 3",
    ),
    (
        "shrink nan start",
        lambda: shrink_funnel(_funnel(), 0, 0.5, NAN),
        ValueError,
        r"start_time must be a finite number \[s\], got nan",
    ),
]


@pytest.mark.parametrize("name,make,error,match", VERIFY_CASES, ids=_ids(VERIFY_CASES))
def test_verification(name, make, error, match):
    _check(make, error, match)


SOS_CASES = [
    (
        "nan stride",
        dict(certificate_stride=NAN),
        r"certificate_stride must be an integer >= 1, got nan",
    ),
    (
        "fractional stride",
        dict(certificate_stride=2.5),
        r"certificate_stride must be an integer >= 1, got 2\.5",
    ),
    ("nan taylor order", dict(taylor_order=NAN), r"taylor_order must be an integer >= 1, got nan"),
    ("inf gram margin", dict(gram_margin=INF), r"gram_margin must be positive and finite, got inf"),
    ("nan gram margin", dict(gram_margin=NAN), r"gram_margin must be positive and finite, got nan"),
    (
        "negative check points",
        dict(check_points=-1),
        r"check_points must be an integer >= 0, got -1",
    ),
    (
        "nan shape weights",
        dict(search_shape=False, shape_weights=(0.0, NAN, 0.0)),
        r"shape_weights must be None or a vector of finite log-weights, got \(0\.0, nan, 0\.0\)",
    ),
    ("nan seed", dict(seed=NAN), r"SosFunnelConfig\.seed must be an integer >= 0, got nan"),
]


@pytest.mark.parametrize("name,kw,match", SOS_CASES, ids=_ids(SOS_CASES))
def test_sos_config(name, kw, match):
    _check(lambda: SosFunnelConfig(**kw), ValueError, match)


# -- disturbances and the simulator ---------------------------------------------------------
DISTURBANCE_CASES = [
    (
        "nan bound",
        lambda: dist.uniform_random(2, [0.1, NAN], 1.0, 0.1, RNG),
        r"disturbance bound must be finite, got bound\[1\] = nan",
    ),
    (
        "negative bound",
        lambda: dist.constant_corners([0.1, -0.2], 1.0),
        r"non-negative, got bound\[1\] = -0\.2",
    ),
    (
        "nan period",
        lambda: dist.uniform_random(2, [0.1], 1.0, NAN, RNG),
        r"switch period must be positive and finite, got switch period = nan",
    ),
    (
        "zero period",
        lambda: dist.bang_bang(2, [0.1], 1.0, 0.0, RNG),
        r"switch period must be positive and finite, got switch period = 0\.0",
    ),
    (
        "inf duration",
        lambda: dist.uniform_random(2, [0.1], INF, 0.1, RNG),
        r"duration must be positive and finite, got duration = inf",
    ),
    (
        "negative count",
        lambda: dist.uniform_random(-2, [0.1], 1.0, 0.1, RNG),
        r"n must be an integer >= 0, got -2",
    ),
    (
        "nan flip probability",
        lambda: dist.bang_bang(2, [0.1], 1.0, 0.1, RNG, NAN),
        r"switch_probability must lie in \[0, 1\], got nan",
    ),
    (
        "flip probability > 1",
        lambda: dist.bang_bang(2, [0.1], 1.0, 0.1, RNG, 1.5),
        r"switch_probability must lie in \[0, 1\], got 1\.5",
    ),
    (
        "nan zero duration",
        lambda: dist.zero(1, 3, NAN),
        r"duration must be positive and finite, got duration = nan",
    ),
    (
        "nan corners duration",
        lambda: dist.constant_corners([0.1], NAN),
        r"duration must be positive and finite, got duration = nan",
    ),
    (
        "nan signs period",
        lambda: dist.from_signs(np.ones((1, 2, 1)), [0.1], NAN),
        r"period must be positive and finite, got period = nan",
    ),
    (
        "signs components",
        lambda: dist.from_signs(np.ones((1, 2, 2)), [0.1], 0.1),
        r"signs must have shape \(N, S, d\) with d = 1.*got \(1, 2, 2\)",
    ),
    (
        "signs out of range",
        lambda: dist.from_signs(np.full((1, 2, 1), 2.0), [0.1], 0.1),
        r"signs must lie in \[-1, 1\], got signs\[0, 0, 0\] = 2\.0",
    ),
    (
        "nan breaks",
        lambda: dist.PiecewiseConstantDisturbance([0.0, NAN], np.zeros((1, 1, 1))),
        r"breaks must be finite, got breaks\[1\] = nan",
    ),
    (
        "unsorted breaks",
        lambda: dist.PiecewiseConstantDisturbance([0.0, 2.0, 1.0], np.zeros((1, 2, 1))),
        r"strictly increasing, got breaks\[2\] = 1\.0 after breaks\[1\] = 2\.0",
    ),
    (
        "nan values",
        lambda: dist.PiecewiseConstantDisturbance([0.0, 1.0], np.full((1, 1, 2), NAN)),
        r"disturbance values must be finite, got values\[0, 0, 0\] = nan",
    ),
    (
        "negative max step",
        lambda: IntegratorSettings(max_step=-0.01),
        r"max_step must be positive and finite, got -0\.01",
    ),
    (
        "nan max step",
        lambda: IntegratorSettings(max_step=NAN),
        r"max_step must be positive and finite, got nan",
    ),
    (
        "negative accuracy",
        lambda: IntegratorSettings(accuracy=-1e-6),
        r"accuracy must be None or positive and finite, got -1e-06",
    ),
]


@pytest.mark.parametrize("name,make,match", DISTURBANCE_CASES, ids=_ids(DISTURBANCE_CASES))
def test_disturbances_and_simulator_settings(name, make, match):
    _check(make, ValueError, match)


def test_simulator_rollout_refuses_bad_states_and_times():
    from drake_funnels.robots import car
    from drake_funnels.rollouts.simulator import ClosedLoopSimulator

    primitive = car.primitive_library()[0]
    sim = ClosedLoopSimulator(car.closed_loop(primitive))
    signal = dist.zero(1, 3, 1.0)
    x0 = primitive.nominal_state(0.0)
    with pytest.raises(ValueError, match=r"x0 must have shape \(3,\), got \(2,\)"):
        sim.rollout(x0[:2], signal, np.array([0.0, 1.0]))
    with pytest.raises(ValueError, match=r"x0 must be finite, got x0\[1\] = nan"):
        sim.rollout(np.array([0.0, NAN, 0.0]), signal, np.array([0.0, 1.0]))
    with pytest.raises(
        ValueError, match=r"non-decreasing.*times\[1\] = 0\.5 after times\[0\] = 1\.0"
    ):
        sim.rollout(x0, signal, np.array([1.0, 0.5]))
    with pytest.raises(ValueError, match=r"finite and >= 0, got times\[1\] = nan"):
        sim.rollout(x0, signal, np.array([0.0, NAN]))


# -- seeds and certificates -----------------------------------------------------------------
SEED_CASES = [
    (
        "default nan start",
        lambda: SeedPlan.default(1, 1, 1, start=NAN),
        ValueError,
        r"start must be a non-negative integer; got nan",
    ),
    (
        "default fractional start",
        lambda: SeedPlan.default(1, 1, 1, start=1.5),
        ValueError,
        r"start must be a non-negative integer; got 1\.5",
    ),
    (
        "default negative size",
        lambda: SeedPlan.default(1, 1, -1),
        ValueError,
        r"n_test must be a non-negative integer; got -1",
    ),
    (
        "range from fractional dict",
        lambda: SeedRange.from_dict({"start": 1.5, "stop": 3, "purpose": "x"}),
        ValueError,
        r"SeedRange\.start must be an integer; got 1\.5",
    ),
    (
        "range from dict without purpose",
        lambda: SeedRange.from_dict({"start": 0, "stop": 3}),
        ValueError,
        r"missing \['purpose'\]",
    ),
    (
        "range from dict with None purpose",
        lambda: SeedRange.from_dict({"start": 0, "stop": 3, "purpose": None}),
        ValueError,
        r"purpose must be a non-empty string; got None",
    ),
    (
        "plan from incomplete dict",
        lambda: SeedPlan.from_dict({"prior": {"start": 0, "stop": 1, "purpose": "prior"}}),
        ValueError,
        r"SeedPlan\.from_dict: missing \['bound', 'test'\]",
    ),
]


@pytest.mark.parametrize("name,make,error,match", SEED_CASES, ids=_ids(SEED_CASES))
def test_seeds(name, make, error, match):
    _check(make, error, match)


PLAN = SeedPlan.default(10, 20, 5)


def _certificate(**kw) -> Certificate:
    args = dict(
        kl_inverse_bound=0.3,
        quadratic_bound=0.4,
        delta_total=0.01,
        delta=0.005,
        n_bounds=2,
        n=20,
        m=2,
        kl=0.1,
        emp_cost=0.2,
        p=(0.25, 0.75),
        seed_plan=PLAN,
        funnel_method="interval",
        funnel_library_hash="h",
        disturbance=car.DISTURBANCE_BOX.to_dict(),
        observe="nominal",
        prior_hash="p",
        policy_seed=0,
        objective="quadratic",
        solver="s",
        guarantee="g",
    )
    return Certificate(**(args | kw))


CERTIFICATE_CASES = [
    (
        "delta_total 1",
        dict(delta_total=1.0, delta=0.5),
        ValueError,
        r"Certificate\.delta_total must lie in \(0, 1\), got 1\.0",
    ),
    ("nan delta", dict(delta=NAN), ValueError, r"Certificate\.delta must lie in \(0, 1\), got nan"),
    (
        "delta not the share",
        dict(delta=0.01),
        ValueError,
        r"delta = 0\.01 must be delta_total / n_bounds = 0\.01 / 2 = 0\.005",
    ),
    ("zero bounds", dict(n_bounds=0), ValueError, r"n_bounds must be an integer >= 1, got 0"),
    (
        "n not the bound seeds",
        dict(n=19),
        ValueError,
        r"Certificate\.n = 19 does not match the 20 seeds of the bound seeds \[10, 30\)",
    ),
    ("p length", dict(p=(1.0,)), ValueError, r"p must hold m = 2 probabilities, got shape \(1,\)"),
    (
        "negative p",
        dict(p=(-0.5, 1.5)),
        ValueError,
        r"p must be >= 0 and finite, got p\[0\] = -0\.5",
    ),
    ("p sum", dict(p=(0.5, 0.6)), ValueError, r"p must sum to 1, got sum\(p\) = 1\.1"),
    (
        "nan emp cost",
        dict(emp_cost=NAN),
        ValueError,
        r"emp_cost must lie in \[0\.0, 1\.0\], got nan",
    ),
    (
        "kl-inverse bound > 1",
        dict(kl_inverse_bound=1.2),
        ValueError,
        r"kl_inverse_bound must lie in \[0\.0, 1\.0\], got 1\.2",
    ),
    ("observe", dict(observe="disturbed"), ValueError, r"observe must be one of .*got 'disturbed'"),
    (
        "seed plan",
        dict(seed_plan={"prior": None}),
        TypeError,
        r"seed_plan must be a SeedPlan, got dict",
    ),
]


@pytest.mark.parametrize("name,kw,error,match", CERTIFICATE_CASES, ids=_ids(CERTIFICATE_CASES))
def test_certificate(name, kw, error, match):
    _check(lambda: _certificate(**kw), error, match)


def test_certificate_load_of_a_file_that_is_not_one(tmp_path):
    good = _certificate()
    good.save(tmp_path / "good.json")
    assert Certificate.load(tmp_path / "good.json") == good
    (tmp_path / "text.json").write_text("no json")
    with pytest.raises(ValueError, match=r"text\.json' is not a certificate \(not JSON\)"):
        Certificate.load(tmp_path / "text.json")
    (tmp_path / "other.json").write_text(json.dumps({"n": 3, "colour": "red"}))
    with pytest.raises(ValueError, match=r"other\.json' is not a valid certificate.*'colour'"):
        Certificate.load(tmp_path / "other.json")
    d = good.to_dict() | {"delta_total": 2.0}
    (tmp_path / "bad.json").write_text(json.dumps(d))
    with pytest.raises(ValueError, match=r"delta_total must lie in \(0, 1\), got 2\.0"):
        Certificate.load(tmp_path / "bad.json")


def test_compute_certificate_refuses_bad_policy_seed(tmp_path):
    from drake_funnels.learning.bound_log import BoundLog

    with pytest.raises(ValueError, match=r"policy_seed must be an integer, got nan"):
        compute_certificate(
            np.full((20, 2), 0.5),
            PLAN,
            PLAN.bound.seeds(),
            0.01,
            BoundLog(tmp_path / "b.jsonl"),
            funnel_method="interval",
            funnel_library_hash="h",
            disturbance=car.DISTURBANCE_BOX,
            funnel_disturbance=car.DISTURBANCE_BOX,
            observe="nominal",
            prior_hash="p",
            policy_seed=NAN,
        )


# -- backends and policies ------------------------------------------------------------------
BACKEND_CASES = [
    (
        "unknown backend",
        lambda: make_backend("threads", 2),
        r"backend must be 'inprocess', 'process' or 'ray', got 'threads'",
    ),
    (
        "zero workers",
        lambda: make_backend("process", 0),
        r"num_workers must be an integer >= 1, got 0",
    ),
    (
        "zero workers in process",
        lambda: make_backend("inprocess", 0),
        r"num_workers must be an integer >= 1, got 0",
    ),
    (
        "fractional workers",
        lambda: make_backend("process", 1.5),
        r"num_workers must be an integer >= 1, got 1\.5",
    ),
    (
        "nan workers",
        lambda: ProcessPoolBackend(NAN),
        r"num_workers must be an integer >= 1, got nan",
    ),
    (
        "fractional blocks",
        lambda: ProcessPoolBackend(1, blocks_per_worker=1.5),
        r"blocks_per_worker must be an integer >= 1, got 1\.5",
    ),
    ("fractional split", lambda: split_blocks(2.5, 4, 2), r"need positive sizes, got P=2\.5"),
    (
        "nan theta",
        lambda: InProcessBackend().evaluate(
            TargetDistanceCost((0.0, 0.0)), [[0.0, 0.0], [NAN, 0.0]], np.arange(3)
        ),
        r"theta contains NaN or inf entries: theta\[1, 0\] = nan",
    ),
    (
        "negative seeds",
        lambda: InProcessBackend().evaluate(
            TargetDistanceCost((0.0, 0.0)), np.zeros((2, 2)), np.array([0, -4])
        ),
        r"env_seeds must be >= 0, got -4",
    ),
    (
        "nan target",
        lambda: TargetDistanceCost((0.0, NAN)),
        r"target must be finite, got target\[1\] = nan",
    ),
    (
        "inf width",
        lambda: TargetDistanceCost((0.0,), width=INF),
        r"width must be positive and finite, got inf",
    ),
    (
        "inf noise",
        lambda: TargetDistanceCost((0.0,), noise=INF),
        r"noise must be >= 0 and finite, got inf",
    ),
]


@pytest.mark.parametrize("name,make,match", BACKEND_CASES, ids=_ids(BACKEND_CASES))
def test_backends(name, make, match):
    _check(make, ValueError, match)


Q = policy.num_parameters()
POLICY_CASES = [
    (
        "short theta",
        lambda: policy.scores(np.zeros(Q - 1), np.zeros((1, 10))),
        rf"theta must have shape \(q,\) or \(P, q\) with q={Q}, got \({Q - 1},\)",
    ),
    (
        "long population",
        lambda: policy.unflatten(np.zeros((2, Q + 1))),
        rf"q={Q}, got \(2, {Q + 1}\)",
    ),
    (
        "nan theta",
        lambda: policy.unflatten(np.where(np.arange(Q) == 7, NAN, 0.0)),
        r"theta contains NaN or inf entries: theta\[7\] = nan",
    ),
    (
        "inf obs",
        lambda: policy.scores(np.zeros(Q), np.full((1, 10), INF)),
        r"obs contains NaN or inf entries: obs\[0, 0\] = inf",
    ),
    (
        "fractional width",
        lambda: policy.PolicyArchitecture(layer_sizes=(10, 2.5, 3)),
        r"layer_sizes must be integers, got 2\.5",
    ),
    (
        "nan score",
        lambda: policy.choose_primitive(np.array([0.0, NAN, 1.0])),
        r"score must be finite, got score\[1\] = nan",
    ),
    (
        "-inf score",
        lambda: policy.choose_primitive(np.array([-INF, -INF]), np.array([False, True])),
        r"score must be finite, got score\[0\] = -inf",
    ),
]


@pytest.mark.parametrize("name,make,match", POLICY_CASES, ids=_ids(POLICY_CASES))
def test_policy(name, make, match):
    _check(make, ValueError, match)


# -- highway scenario -----------------------------------------------------------------------
HIGHWAY_CASES = [
    (
        "nan sentinel",
        dict(far_away_sentinel=(NAN, 0.0)),
        ValueError,
        r"far_away_sentinel must be finite, got \(nan, 0\.0\)",
    ),
    (
        "short sentinel",
        dict(far_away_sentinel=(100.0,)),
        ValueError,
        r"far_away_sentinel must be a pair of numbers, got \(100\.0,\)",
    ),
    (
        "short speed range",
        dict(speed_range=(9.0,)),
        ValueError,
        r"speed_range must be a pair of numbers, got \(9\.0,\)",
    ),
    (
        "nan speed",
        dict(speed_range=(0.0, NAN)),
        ValueError,
        r"speed_range must be finite, got \(0\.0, nan\)",
    ),
    ("string width", dict(lane_width="4"), TypeError, r"lane_width must be a real number, got '4'"),
    (
        "inf duration",
        dict(primitive_duration=INF),
        ValueError,
        r"primitive_duration must be positive, got inf",
    ),
    (
        "nan sensor range",
        dict(sensor_range=NAN),
        ValueError,
        r"sensor_range must be positive, got nan",
    ),
    (
        "nan jitter",
        dict(spacing_jitter=NAN),
        ValueError,
        r"spacing_jitter must be non-negative, got nan",
    ),
]


@pytest.mark.parametrize("name,kw,error,match", HIGHWAY_CASES, ids=_ids(HIGHWAY_CASES))
def test_highway_config(name, kw, error, match):
    _check(lambda: HighwayScenarioConfig(**kw), error, match)


def test_valid_input_is_still_accepted():
    """The checks leave valid input alone (scalar half widths, one generator, int sizes)."""
    assert Box.from_center(np.zeros(3), 0.1).dim == 3
    assert Box(-np.ones(2), np.ones(2)).contains(np.zeros((5, 2))).all()
    moved = Parallelotope.from_box(Box(-np.ones(2), np.ones(2))).translate(1.0)
    np.testing.assert_array_equal(moved.lo, [0.0, 0.0])
    assert Zonotope([0.0, 0.0], [1.0, 0.5]).generators.shape == (2, 1)
    assert Zonotope([0.0, 0.0], np.zeros((2, 0))).generators.shape == (2, 0)
    e = Ellipsoid(np.zeros(2), np.array([[2.0, 1.0 + 1e-12], [1.0, 2.0]]), np.float64(1.0))
    assert e.rho == 1.0 and np.array_equal(e.S, e.S.T)
    assert SeedRange.from_dict({"start": 1.0, "stop": 3, "purpose": "x"}).start == 1
    assert policy.choose_primitive(np.array([0.0, 1.0]), np.array([True, False])) == 0


# -- learning, funnel-library, twin, planner and primitive configurations -------------------
EVALUATION_CONFIG_CASES = [
    (
        "nan alpha",
        dict(alpha=NAN),
        ValueError,
        r"EvaluationConfig\.alpha must lie in \(0, 1\), got nan",
    ),
    (
        "alpha 2",
        dict(alpha=2.0),
        ValueError,
        r"EvaluationConfig\.alpha must lie in \(0, 1\), got 2\.0",
    ),
    ("string alpha", dict(alpha="a"), TypeError, r"alpha must be a real number, got 'a'"),
    ("zero group", dict(group_size=0), ValueError, r"group_size must be an integer >= 1, got 0"),
    (
        "negative signals",
        dict(num_signals=-1),
        ValueError,
        r"num_signals must be an integer >= 1, got -1",
    ),
    (
        "bool signals",
        dict(num_signals=True),
        ValueError,
        r"num_signals must be an integer >= 1, got True",
    ),
    (
        "nan switch period",
        dict(switch_period=NAN),
        ValueError,
        r"EvaluationConfig\.switch_period must be positive and finite, got nan",
    ),
    (
        "negative seed",
        dict(seed=-1),
        ValueError,
        r"EvaluationConfig\.seed must be an integer >= 0, got -1",
    ),
    ("fractional seed", dict(seed=1.5), ValueError, r"seed must be an integer >= 0, got 1\.5"),
    (
        "string kinds",
        dict(kinds="funnel"),
        TypeError,
        r"kinds must be a tuple of kind names, got 'funnel'",
    ),
]


@pytest.mark.parametrize(
    "name,kw,error,match", EVALUATION_CONFIG_CASES, ids=_ids(EVALUATION_CONFIG_CASES)
)
def test_evaluation_config(name, kw, error, match):
    _check(lambda: evaluation.EvaluationConfig(**kw), error, match)


ES_CONFIG_CASES = [
    (
        "bool iterations",
        dict(iterations=True),
        ValueError,
        r"ESConfig\.iterations must be an int >= 0, got True",
    ),
    (
        "bool pairs",
        dict(num_pairs=True),
        ValueError,
        r"ESConfig\.num_pairs must be an int >= 1, got True",
    ),
    ("bool seed", dict(seed=False), ValueError, r"ESConfig\.seed must be an int >= 0, got False"),
    (
        "bool minibatch",
        dict(envs_per_iteration=True),
        ValueError,
        r"envs_per_iteration must be None or an int >= 1, got True",
    ),
    (
        "string learning rate",
        dict(learning_rate="a"),
        TypeError,
        r"ESConfig\.learning_rate must be a real number, got 'a'",
    ),
    (
        "string init sigma",
        dict(init_sigma="2"),
        TypeError,
        r"ESConfig\.init_sigma must be a real number, got '2'",
    ),
    (
        "string betas",
        dict(betas="ab"),
        ValueError,
        r"ESConfig\.betas must be two numbers in \[0, 1\), got 'ab'",
    ),
]


@pytest.mark.parametrize("name,kw,error,match", ES_CONFIG_CASES, ids=_ids(ES_CONFIG_CASES))
def test_es_config(name, kw, error, match):
    _check(lambda: es.ESConfig(**kw), error, match)


GAUSSIAN_PRIOR_CASES = [
    (
        "nan mu",
        ([0.0, NAN, 0.0], [1.0, 1.0, 1.0]),
        r"GaussianPrior\.mu must be finite, got mu\[1\] = nan",
    ),
    (
        "negative sigma",
        ([0.0, 0.0, 0.0], [1.0, 1.0, -1.0]),
        r"GaussianPrior\.sigma must be positive and finite, got sigma\[2\] = -1\.0",
    ),
    ("inf sigma", ([0.0, 0.0, 0.0], [INF, 1.0, 1.0]), r"got sigma\[0\] = inf"),
]


@pytest.mark.parametrize(
    "name,mu_sigma,match", GAUSSIAN_PRIOR_CASES, ids=_ids(GAUSSIAN_PRIOR_CASES)
)
def test_gaussian_prior(name, mu_sigma, match):
    mu, sigma = mu_sigma
    _check(lambda: es.GaussianPrior(np.array(mu), np.array(sigma)), ValueError, match)


@pytest.mark.parametrize("num", [-1, 2.5, True, NAN], ids=["negative", "fractional", "bool", "nan"])
def test_gaussian_prior_sample(num):
    prior = es.GaussianPrior(np.zeros(3), np.ones(3))
    match = rf"GaussianPrior\.sample: num must be an integer >= 0, got {num!r}"
    _check(lambda: prior.sample(num, 0), ValueError, match)


CLONE_CONFIG_CASES = [
    ("nan seed", dict(seed=NAN), ValueError, r"CloneConfig\.seed must be an int >= 0, got nan"),
    (
        "fractional seed",
        dict(seed=1.5),
        ValueError,
        r"CloneConfig\.seed must be an int >= 0, got 1\.5",
    ),
    (
        "bool epochs",
        dict(epochs=True),
        ValueError,
        r"CloneConfig\.epochs must be an int >= 1, got True",
    ),
    (
        "bool batch",
        dict(batch_size=True),
        ValueError,
        r"CloneConfig\.batch_size must be an int >= 1, got True",
    ),
    (
        "string learning rate",
        dict(learning_rate="a"),
        TypeError,
        r"CloneConfig\.learning_rate must be a real number, got 'a'",
    ),
]


@pytest.mark.parametrize("name,kw,error,match", CLONE_CONFIG_CASES, ids=_ids(CLONE_CONFIG_CASES))
def test_clone_config(name, kw, error, match):
    _check(lambda: expert.CloneConfig(**kw), error, match)


KL_DIVERGENCE_CASES = [
    (
        "p sums to 1.8",
        [0.9, 0.9],
        [0.5, 0.5],
        r"p must be a probability vector summing to 1 .*got sum\(p\) = 1\.8",
    ),
    (
        "p0 sums to 0.6",
        [0.5, 0.5],
        [0.3, 0.3],
        r"p0 must be a probability vector .*got sum\(p0\) = 0\.6",
    ),
    ("nan p", [0.5, NAN], [0.5, 0.5], r"p must be finite and non-negative; got p\[1\] = nan"),
    (
        "negative p0",
        [0.5, 0.5],
        [1.5, -0.5],
        r"p0 must be finite and non-negative; got p0\[1\] = -0\.5",
    ),
]


@pytest.mark.parametrize("name,p,p0,match", KL_DIVERGENCE_CASES, ids=_ids(KL_DIVERGENCE_CASES))
def test_kl_divergence(name, p, p0, match):
    _check(lambda: pac_bayes.kl_divergence(p, p0), ValueError, match)


GIBBS_CASES = [
    ("nan lambda", [0.1, 0.2], NAN, ValueError, r"lam must be >= 0 \(inf allowed\); got lam = nan"),
    (
        "-inf lambda",
        [0.1, 0.2],
        -INF,
        ValueError,
        r"lam must be >= 0 \(inf allowed\); got lam = -inf",
    ),
    ("string lambda", [0.1, 0.2], "1", TypeError, r"lam must be a real number; got lam = '1'"),
    (
        "nan cost",
        [0.1, NAN],
        1.0,
        ValueError,
        r"policy_costs must be finite; got policy_costs\[1\] = nan",
    ),
]


@pytest.mark.parametrize("name,costs,lam,error,match", GIBBS_CASES, ids=_ids(GIBBS_CASES))
def test_gibbs_posterior(name, costs, lam, error, match):
    _check(lambda: pac_bayes.gibbs_posterior(np.array(costs), lam), error, match)


def _square() -> Parallelotope:
    return Parallelotope(np.array([[1.0, 0.5], [0.0, 1.0]]), [-1.0, -1.0], [1.0, 1.0])


ENCLOSE_CASES = [
    (
        "negative margin",
        [Zonotope([0.0, 0.0], 0.1 * np.eye(2))],
        -0.5,
        ValueError,
        r"margin must be finite and >= 0 .*got -0\.5",
    ),
    (
        "nan margin",
        [Zonotope([0.0, 0.0], 0.1 * np.eye(2))],
        NAN,
        ValueError,
        r"margin must be finite and >= 0 .*got nan",
    ),
    (
        "string margin",
        [Zonotope([0.0, 0.0], 0.1 * np.eye(2))],
        "0.1",
        TypeError,
        r"margin must be a real number, got '0\.1'",
    ),
    ("no zonotopes", [], 0.1, ValueError, r"needs at least one zonotope, got none"),
    (
        "zonotope dimension",
        [Zonotope(np.zeros(3), np.eye(3))],
        0.1,
        ValueError,
        r"the inlet has 2 dimensions, the zonotopes \[3\]",
    ),
]


@pytest.mark.parametrize(
    "name,zonotopes,margin,error,match", ENCLOSE_CASES, ids=_ids(ENCLOSE_CASES)
)
def test_enclose_in_inlet_shape(name, zonotopes, margin, error, match):
    _check(lambda: library.enclose_in_inlet_shape(zonotopes, _square(), margin), error, match)


@pytest.mark.parametrize("workers", [True], ids=["bool"])
def test_check_workers(workers):
    _check(
        lambda: library.check_workers(workers),
        ValueError,
        rf"workers must be a positive integer, got {workers!r}",
    )


def _write_not_a_library(tmp_path, what: str):
    folder = tmp_path / "lib"
    if what != "missing folder":
        folder.mkdir()
    if what == "json garbage":
        (folder / "library.json").write_text("not json {")
    elif what == "json keys":
        (folder / "library.json").write_text(json.dumps({"names": []}))
    elif what == "json list":
        (folder / "library.json").write_text(json.dumps([1, 2]))
    return folder


LIBRARY_LOAD_CASES = [
    ("empty folder", FileNotFoundError, r"no funnel library at .*lib' \(library\.json missing\)"),
    ("missing folder", FileNotFoundError, r"no funnel library at .*lib' \(library\.json missing\)"),
    ("json garbage", ValueError, r"library\.json' is not a funnel library"),
    ("json keys", ValueError, r"is not a funnel library: it lacks \['end_displacements', 'inlet'"),
    ("json list", ValueError, r"is not a funnel library: it lacks \['names'"),
]


@pytest.mark.parametrize("what,error,match", LIBRARY_LOAD_CASES, ids=_ids(LIBRARY_LOAD_CASES))
def test_funnel_library_load_of_a_folder_that_is_not_one(tmp_path, what, error, match):
    folder = _write_not_a_library(tmp_path, what)
    _check(lambda: library.FunnelLibrary.load(folder), error, match)


#: What ``simulate_batch`` reads of the dynamics before it integrates.
_SIZES_ONLY = types.SimpleNamespace(num_states=3, num_disturbances=1, num_reference=0)

SIMULATE_CASES = [
    (
        "nan step",
        dict(duration=1.0, step=NAN),
        ValueError,
        r"step must be positive and finite \[s\], got nan",
    ),
    (
        "nan duration",
        dict(duration=NAN),
        ValueError,
        r"duration must be positive and finite \[s\], got nan",
    ),
    (
        "inf duration",
        dict(duration=INF),
        ValueError,
        r"duration must be positive and finite \[s\], got inf",
    ),
    (
        "string step",
        dict(duration=1.0, step="0.1"),
        TypeError,
        r"step must be a real number \[s\], got '0\.1'",
    ),
]


@pytest.mark.parametrize("name,kw,error,match", SIMULATE_CASES, ids=_ids(SIMULATE_CASES))
def test_simulate_batch(name, kw, error, match):
    def run():
        return twin.simulate_batch(_SIZES_ONLY, None, np.zeros((1, 3)), dist.zero(1, 1, 1.0), **kw)

    _check(run, error, match)


NOMINAL_BOX_CASES = [
    (
        "nan step",
        dict(step=NAN),
        ValueError,
        r"NominalBoxFunnels\.step must be positive and finite \[s\], got nan",
    ),
    (
        "negative slack",
        dict(inlet_slack=-0.05),
        ValueError,
        r"NominalBoxFunnels\.inlet_slack must be finite and >= 0 .*got -0\.05",
    ),
    (
        "nan slack",
        dict(inlet_slack=NAN),
        ValueError,
        r"NominalBoxFunnels\.inlet_slack must be finite and >= 0 .*got nan",
    ),
    (
        "string slack",
        dict(inlet_slack="0"),
        TypeError,
        r"inlet_slack must be a real number, got '0'",
    ),
]


@pytest.mark.parametrize("name,kw,error,match", NOMINAL_BOX_CASES, ids=_ids(NOMINAL_BOX_CASES))
def test_nominal_box_funnels(name, kw, error, match):
    _check(lambda: planner.NominalBoxFunnels(car.primitive_library(), **kw), error, match)


ROLLOUT_MODEL_CASES = [
    ("nan step", NAN, r"RolloutModel\.step must be positive and finite \[s\], got nan"),
    ("zero step", 0.0, r"RolloutModel\.step must be positive and finite \[s\], got 0\.0"),
    ("step not dividing", 0.3, r"RolloutModel\.step = 0\.3 s must divide the duration 2\.0 s"),
]


@pytest.mark.parametrize("name,step,match", ROLLOUT_MODEL_CASES, ids=_ids(ROLLOUT_MODEL_CASES))
def test_rollout_model(name, step, match):
    primitives = tuple(car.primitive_library())
    # The dynamics are not read before the step is checked.
    _check(
        lambda: planner.RolloutModel(primitives, (None,) * len(primitives), step), ValueError, match
    )


def _bound_record(**kw) -> bound_log.BoundRecord:
    args = dict(m=4, n=10, prior_hash="h", policy_seed=0, delta_total=0.05, bound_seeds=(0, 10))
    return bound_log.BoundRecord(**(args | kw))


BOUND_RECORD_CASES = [
    (
        "nan delta",
        dict(delta_total=NAN),
        ValueError,
        r"BoundRecord\.delta_total must lie in \(0, 1\), got nan",
    ),
    (
        "delta 1",
        dict(delta_total=1.0),
        ValueError,
        r"BoundRecord\.delta_total must lie in \(0, 1\), got 1\.0",
    ),
    ("zero m", dict(m=0), ValueError, r"BoundRecord\.m must be an integer >= 1, got 0"),
    (
        "zero n",
        dict(n=0, bound_seeds=(0, 0)),
        ValueError,
        r"BoundRecord\.n must be an integer >= 1, got 0",
    ),
    (
        "n not the bound seeds",
        dict(n=5, bound_seeds=(0, 1)),
        ValueError,
        r"BoundRecord\.n = 5 does not match the 1 seeds of bound_seeds \[0, 1\)",
    ),
    ("inverted seeds", dict(bound_seeds=(10, 0)), ValueError, r"0 <= start <= stop, got \(10, 0\)"),
    (
        "one seed",
        dict(bound_seeds=(10,)),
        ValueError,
        r"bound_seeds must be a pair of integers .*got \(10,\)",
    ),
    (
        "fractional policy seed",
        dict(policy_seed=1.5),
        ValueError,
        r"BoundRecord\.policy_seed must be an integer, got 1\.5",
    ),
    (
        "prior hash",
        dict(prior_hash=None),
        TypeError,
        r"BoundRecord\.prior_hash must be a string, got None",
    ),
]


@pytest.mark.parametrize("name,kw,error,match", BOUND_RECORD_CASES, ids=_ids(BOUND_RECORD_CASES))
def test_bound_record(name, kw, error, match):
    _check(lambda: _bound_record(**kw), error, match)


LANE_CHANGE_CASES = [
    (
        "nan samples",
        dict(samples=NAN),
        ValueError,
        r"LaneChangeConfig\.samples must be an integer >= 4, got nan",
    ),
    (
        "fractional samples",
        dict(samples=4.5),
        ValueError,
        r"LaneChangeConfig\.samples must be an integer >= 4, got 4\.5",
    ),
    (
        "nan offset",
        dict(lateral_offsets=(("left", 4.0), ("keep", NAN))),
        ValueError,
        r"LaneChangeConfig\.lateral_offsets must be finite, got 'keep' = nan",
    ),
    (
        "duplicate names",
        dict(lateral_offsets=(("left", 4.0), ("left", -4.0))),
        ValueError,
        r"LaneChangeConfig\.lateral_offsets has duplicate names \['left'\]",
    ),
    (
        "string offset",
        dict(lateral_offsets=(("left", "4"),)),
        TypeError,
        r"LaneChangeConfig\.lateral_offsets must hold real numbers \[m\], got \['4'\]",
    ),
    (
        "offsets not pairs",
        dict(lateral_offsets=(4.0, 0.0)),
        ValueError,
        r"\(name, offset\) pairs .*got \(4\.0, 0\.0\)",
    ),
]


@pytest.mark.parametrize("name,kw,error,match", LANE_CHANGE_CASES, ids=_ids(LANE_CHANGE_CASES))
def test_lane_change_config(name, kw, error, match):
    _check(lambda: lane_change.LaneChangeConfig(**kw), error, match)


DRONE_PRIMITIVE_CASES = [
    (
        "nan samples",
        dict(samples=NAN),
        ValueError,
        r"DronePrimitiveConfig\.samples must be an integer >= 4, got nan",
    ),
    (
        "fractional samples",
        dict(samples=4.5),
        ValueError,
        r"DronePrimitiveConfig\.samples must be an integer >= 4, got 4\.5",
    ),
    (
        "string offset",
        dict(lateral_offsets=("a",)),
        TypeError,
        r"DronePrimitiveConfig\.lateral_offsets must hold real numbers \[m\], got \('a',\)",
    ),
    (
        "nan offset",
        dict(lateral_offsets=(0.2, NAN)),
        ValueError,
        r"DronePrimitiveConfig\.lateral_offsets must be finite, got lateral_offsets\[1\] = nan",
    ),
    (
        "string speed",
        dict(forward_speed="1"),
        ValueError,
        r"DronePrimitiveConfig\.forward_speed must be positive, got '1'",
    ),
]


@pytest.mark.parametrize(
    "name,kw,error,match", DRONE_PRIMITIVE_CASES, ids=_ids(DRONE_PRIMITIVE_CASES)
)
def test_drone_primitive_config(name, kw, error, match):
    _check(lambda: drone_primitives.DronePrimitiveConfig(**kw), error, match)


def test_valid_configurations_are_still_accepted(tmp_path):
    """The checks above leave valid input alone (numpy integers, zero margins and slack, a
    posterior normalised by rounding, lam = inf)."""
    config = evaluation.EvaluationConfig(num_signals=np.int64(2), seed=np.int64(3))
    assert config.seed == 3 and type(config.seed) is int
    assert es.ESConfig(seed=np.int64(1), betas=np.array([0.9, 0.99])).betas == (0.9, 0.99)
    assert expert.CloneConfig(seed=np.int64(2)).seed == 2
    assert es.GaussianPrior(np.zeros(3), np.ones(3)).sample(0, 0).shape == (0, 3)
    m = 7
    assert pac_bayes.kl_divergence(np.full(m, 1.0 / m), np.full(m, 1.0 / m)) == 0.0
    np.testing.assert_array_equal(pac_bayes.gibbs_posterior(np.array([0.2, 0.1]), INF), [0, 1])
    np.testing.assert_allclose(pac_bayes.gibbs_posterior(np.array([0.2, 0.1]), 0), [0.5, 0.5])
    zonotopes = [Zonotope([0.1, 0.0], 0.2 * np.eye(2))]
    inlet = library.enclose_in_inlet_shape(zonotopes, _square(), 0)
    assert zonotopes[0].is_subset_of(inlet)
    assert library.check_workers(np.int64(2)) == 2
    primitives = car.primitive_library()
    funnels = planner.NominalBoxFunnels(primitives, inlet_slack=0.0, step=np.float64(0.25))
    assert funnels["keep"].times[-1] == 2.0
    assert planner.RolloutModel(tuple(primitives), (None,) * 3).step == twin.DEFAULT_STEP
    assert _bound_record(n=np.int64(10), bound_seeds=[0, 10]).bound_seeds == (0, 10)
    assert lane_change.LaneChangeConfig(lateral_offsets=(("up", 2), ("down", -2.0))).samples == 401
    assert drone_primitives.DronePrimitiveConfig(lateral_offsets=(-0.2, 0, 0.2)).samples == 201
