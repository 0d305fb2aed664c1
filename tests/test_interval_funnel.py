"""The interval funnel method on the car: containment against the real closed loop, the
saturation proof, and bad input. Budget: ~60 s.

Containment: rollouts of the batched twin from the inlet's corners and interior under random,
bang-bang and corner disturbances must stay inside the funnel at every twin sample; the
worst rollouts are replayed in Drake's Simulator on the Diagram itself.
"""

import dataclasses

import numpy as np
import pytest

from drake_funnels.funnels.interval import (
    IntervalFunnelConfig,
    SaturationError,
    compute_interval_funnel,
)
from drake_funnels.funnels.sets import Box
from drake_funnels.robots import car
from drake_funnels.rollouts import disturbances
from drake_funnels.rollouts.simulator import ClosedLoopSimulator, IntegratorSettings
from drake_funnels.rollouts.twin import simulate_batch
from drake_funnels.systems.symbolic_dynamics import ClosedLoopDynamics

LIBRARY = car.primitive_library()
INLET = Box.from_center([0.0, 0.0, 0.0], [0.05, 0.1, 0.05])


@pytest.fixture(scope="module")
def problem():
    """The car's problem around "keep" from INLET (its error dynamics prepared once)."""
    return car.funnel_problem(LIBRARY["keep"], inlet=INLET)


def _keep(problem, config=None):
    return compute_interval_funnel(problem, config)


#: The default (predicted tubes), and tubes grown on the way, eight steps per evaluation.
CONFIGS = {
    "predicted": IntervalFunnelConfig(),
    "grown": IntervalFunnelConfig(prediction_passes=0, lookahead=8),
}


@pytest.fixture(scope="module", params=list(CONFIGS))
def keep_funnel(problem, request):
    return _keep(problem, CONFIGS[request.param])


def test_tubes_grown_eight_steps_at_a_time_match_step_by_step(problem):
    """Guessing eight steps' tubes at once (the last box extrapolated) needs a fraction of the
    evaluations of growing them one by one, and gives nearly the same funnel."""
    one = _keep(problem, IntervalFunnelConfig(prediction_passes=0, lookahead=1))
    eight = _keep(problem, IntervalFunnelConfig(prediction_passes=0, lookahead=8))
    steps = len(one.times) - 1
    assert one.metadata["tube_evaluations"] >= steps
    assert eight.metadata["tube_evaluations"] < steps / 4
    np.testing.assert_allclose(
        eight.outlet.hi - eight.outlet.lo, one.outlet.hi - one.outlet.lo, rtol=1e-3
    )
    np.testing.assert_allclose(
        eight.deviation_bounds().max(axis=0), one.deviation_bounds().max(axis=0), rtol=1e-3
    )


def _rollouts(primitive, x0, signal):
    dynamics = ClosedLoopDynamics.from_diagram(car.closed_loop(primitive, reference_as_input=True))
    return simulate_batch(dynamics, primitive.reference, x0, signal, primitive.duration)


def test_keep_funnel_contains_rollouts(keep_funnel):
    rng = np.random.default_rng(3)
    corners = INLET.corners()
    interior = rng.uniform(INLET.lo, INLET.hi, (40, 3))
    starts = np.vstack([corners, interior])
    bound = car.DISTURBANCE_BOX.half_widths
    signals = [
        disturbances.uniform_random(len(starts), bound, 2.0, 1 / 32, rng),
        disturbances.bang_bang(len(starts), bound, 2.0, 1 / 32, rng),
        disturbances.bang_bang(len(starts), bound, 2.0, 1 / 8, rng, switch_probability=0.5),
    ]
    worst = (np.inf, None)
    for signal in signals:
        roll = _rollouts(LIBRARY["keep"], starts, signal)
        inside = keep_funnel.contains(roll.times[None, :], roll.states)
        assert inside.all(), f"{(~inside).sum()} samples escaped the funnel"
        lo, hi = keep_funnel.bounding_box(roll.times)
        margin = np.minimum(roll.states - lo, hi - roll.states).min(axis=(1, 2))
        i = int(np.argmin(margin))
        if margin[i] < worst[0]:
            worst = (margin[i], (starts[i], signal.select([i])))
    # Constant disturbances at the box corners from every inlet corner.
    corner_signals = disturbances.constant_corners(bound, 2.0)
    x0 = np.repeat(corners, corner_signals.num_rollouts, axis=0)
    tiled = disturbances.PiecewiseConstantDisturbance(
        corner_signals.breaks, np.tile(corner_signals.values, (len(corners), 1, 1))
    )
    roll = _rollouts(LIBRARY["keep"], x0, tiled)
    assert keep_funnel.contains(roll.times[None, :], roll.states).all()
    # The worst case, replayed on the Diagram with Drake's Simulator (same fixed-step RK3).
    start, signal = worst[1]
    sim = ClosedLoopSimulator(car.closed_loop(LIBRARY["keep"]), IntegratorSettings())
    times = np.arange(0, 513) / 256
    states = sim.rollout(start, signal, times)
    assert keep_funnel.contains(times, states).all()


def test_funnel_is_not_trivially_wide(keep_funnel):
    """The funnel's lateral bound stays within 2x of a bang-bang worst case reached, and the
    footprint lane fit stays under half a lane (2 m)."""
    rng = np.random.default_rng(5)
    roll = _rollouts(
        LIBRARY["keep"],
        np.zeros((200, 3)),
        disturbances.bang_bang(200, car.DISTURBANCE_BOX.half_widths, 2.0, 1 / 32, rng, 0.05),
    )
    reached = np.abs(roll.states - LIBRARY["keep"].nominal_state(roll.times)).max(axis=(0, 1))
    bound = keep_funnel.deviation_bounds().max(axis=0)
    assert np.all(bound >= reached)
    assert bound[1] < 2.0 * reached[1]
    lane_fit = bound[1] + 2.5 * np.sin(bound[2]) + 1.0 * np.cos(bound[2])
    assert lane_fit < 2.0


def test_funnel_save_load_roundtrip(keep_funnel, tmp_path):
    path = keep_funnel.save(tmp_path / "keep")
    loaded = type(keep_funnel).load(path)
    np.testing.assert_array_equal(loaded.interval_lo, keep_funnel.interval_lo)
    assert loaded.method == "interval" and "rigorous" in loaded.soundness
    assert loaded.outlet.is_subset_of(Box(loaded.outlet.lo - 1e-9, loaded.outlet.hi + 1e-9))


def test_active_saturation_is_reported(problem):
    """A lane change from a wide inlet asks for steering near the pi/3 clip: the method must
    refuse rather than linearise through the clip."""
    with pytest.raises(SaturationError, match="saturation may be active"):
        wide = Box.from_center([0, 0, 0], [0.1, 0.35, 0.15])
        compute_interval_funnel(problem.with_primitive(LIBRARY["left"]).with_inlet(wide))


def test_bad_input(problem):
    with pytest.raises(ValueError, match="inverted"):
        Box([0.1, 0, 0], [0.0, 1, 1])
    with pytest.raises(ValueError, match="finite"):
        Box([np.nan, 0, 0], [0.0, 1, 1])
    with pytest.raises(ValueError, match="non-negative"):
        dataclasses.replace(problem, disturbance=[-0.5, 1.0, 0.25])
    with pytest.raises(ValueError, match="2 entries"):
        compute_interval_funnel(dataclasses.replace(problem, disturbance=[0.5, 1.0]))
    with pytest.raises(ValueError, match="step must be positive"):
        IntervalFunnelConfig(step=-0.01)
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match=f"lookahead must be an integer >= 1, got {bad!r}"):
            IntervalFunnelConfig(lookahead=bad)
    for bad in (0, 2.5, True):
        with pytest.raises(
            ValueError, match=f"remainder_lookahead must be an integer >= 1, got {bad!r}"
        ):
            IntervalFunnelConfig(remainder_lookahead=bad)
        with pytest.raises(ValueError, match=f"input_pieces must be an integer >= 1, got {bad!r}"):
            IntervalFunnelConfig(input_pieces=bad)
    with pytest.raises(ValueError, match="time_varying must be True, False or None, got 'yes'"):
        IntervalFunnelConfig(time_varying="yes")
    # the car's error dynamics have no remainder model in time: asking for it is an error
    with pytest.raises(ValueError, match="time_varying=True needs error dynamics"):
        compute_interval_funnel(problem, IntervalFunnelConfig(time_varying=True))


#: A stiff, badly scaled 3x3 closed loop (a quadrotor-like attitude loop: 30 rad/s, gain 4000
#: from a slow mode): its inf-norm at 1/512 s is far beyond the exponential series' radius.
BADLY_SCALED = np.array([[0.0, 1.0, 0.0], [-900.0, -60.0, 4000.0], [0.0, 0.0, -2.0]])


def test_exponential_enclosure_of_a_badly_scaled_matrix():
    """The enclosure contains expm for a matrix whose inf-norm is far beyond the series'
    radius unbalanced (as a quadrotor's attitude loop is), and its bound is tight."""
    import mpmath  # 40-digit reference (scipy's expm is itself off by ~1 ulp here)

    from drake_funnels.funnels.interval import expm_enclosure

    A = BADLY_SCALED
    value, err = expm_enclosure(A[None], 1 / 512, order=12)
    with mpmath.workdps(40):
        exact = mpmath.expm(mpmath.matrix((A / 512).tolist()))
        residual = np.array((mpmath.matrix(value[0].tolist()) - exact).tolist(), dtype=float)
    assert np.all(np.abs(residual) <= err[0])
    assert err[0].max() < 1e-12


def test_time_varying_linearisation_encloses_its_first_order_term():
    """``linearisation_in_time``'s ``C = int_0^h e^{A(h-s)} A1 (s - h/2) e^{As} ds`` (Van
    Loan's block exponential) holds the exact integral (30-digit Gauss-Legendre quadrature)
    within its error bound, and ``e^{Ah} + C`` is the transition matrix of ``e' = (A + (t -
    h/2) A1) e`` over the step to second order: 100x closer than ``e^{Ah}`` on the badly
    scaled matrix above with a fast-changing A1 (measured 0.13 against 1.3e-3)."""
    import mpmath
    from scipy.integrate import solve_ivp

    from drake_funnels.funnels.interval.linear import expm_enclosure, linearisation_in_time

    A = BADLY_SCALED
    A1 = np.random.default_rng(2).normal(size=(3, 3)) * np.array([[1.0], [3e4], [10.0]])
    h = 1 / 512

    from types import SimpleNamespace

    def jacobian(*args):  # of error dynamics whose Jacobian is A + t A1 (reference r = t)
        t = np.asarray(args[4])
        J = A[:, :, None] + A1[:, :, None] * t[None, None, :]
        return np.concatenate([J, np.zeros((3, 1, len(t)))], axis=1).tolist()

    dynamics = SimpleNamespace(n=3, d=1, k=1, jac_ew_point=jacobian)

    def derivative(order):  # of the reference r(t) = t
        return SimpleNamespace(value=lambda t: np.array([[1.0 if order == 1 else 0.0]]))

    time_as_reference = SimpleNamespace(
        reference_derivative_order=0,
        reference_trajectory=SimpleNamespace(rows=lambda: 1, derivative=derivative),
        reference=lambda t: np.asarray(t, dtype=float)[:, None],
    )
    times = np.array([0.0, h])
    _, C, C_err, AB_time = linearisation_in_time(
        dynamics, time_as_reference, times, A[None], order=12
    )
    assert np.allclose(AB_time[0, :, :3], 0.5 * h * A1) and np.all(AB_time[0, :, 3] == 0)
    with mpmath.workdps(30):
        nodes, weights = np.polynomial.legendre.leggauss(30)
        MA, MA1, H = mpmath.matrix(A.tolist()), mpmath.matrix(A1.tolist()), mpmath.mpf(h)
        exact = mpmath.zeros(3, 3)
        for x, w in zip(nodes, weights, strict=True):
            s = H * (1 + mpmath.mpf(x)) / 2
            exact += (
                mpmath.expm(MA * (H - s))
                * MA1
                * mpmath.expm(MA * s)
                * (s - H / 2)
                * (mpmath.mpf(w) * H / 2)
            )
        exact = np.array(exact.tolist(), dtype=float)
    assert np.all(np.abs(exact - C[0]) <= C_err[0])
    assert np.all(C_err[0] <= 1e-8 * np.abs(C[0]).max())

    def rhs(t, y):
        return ((A + (t - h / 2) * A1) @ y.reshape(3, 3)).ravel()

    sol = solve_ivp(rhs, (0, h), np.eye(3).ravel(), method="DOP853", rtol=1e-13, atol=1e-15)
    transition = sol.y[:, -1].reshape(3, 3)
    Phi = expm_enclosure(A[None], h, 12)[0][0]
    assert np.abs(transition - Phi - C[0]).max() < 0.02 * np.abs(transition - Phi).max()


def test_step_set_holds_the_exact_motion_over_a_step():
    """``step_set`` encloses e(s) = e^{A s} e_k + int_0^s e^{A (s - u)} v du for every s in
    [0, h], e_k in the zonotope and |v| <= v_mag: exact (mpmath) solutions from vertices and
    random points of the zonotope, v at the box's corners, on the badly scaled matrix above
    and the drone's step (1/512 s); membership by linear programming. And it is tight: its
    half widths are within 10 % of the reachable set's box."""
    import mpmath
    import scipy.linalg
    from scipy.optimize import linprog

    from drake_funnels.funnels.interval.linear import (
        expm_enclosure,
        step_box,
        step_set,
        within_step_bounds,
    )

    rng = np.random.default_rng(5)
    A = BADLY_SCALED
    h = 1 / 512
    Phi, Phi_err = expm_enclosure(A[None], h, order=12)
    within = within_step_bounds(A[None], h, 12)
    c = np.array([0.01, -0.2, 0.001])
    G = rng.normal(size=(3, 5)) * np.array([[0.01], [0.3], [0.002]])
    v_mag = np.array([0.0, 5.0, 0.01])
    centre, generators, box, hU = step_set(c, G, Phi[0], Phi_err[0], within, 0, h)
    box = step_box(box, hU, v_mag)
    m = generators.shape[1]

    def exact(e0, s, v):  # e^{A s} e0 + A^-1 (e^{A s} - I) v, 30 digits
        with mpmath.workdps(30):
            E = mpmath.expm(mpmath.matrix((A * s).tolist()))
            x = E * mpmath.matrix(e0.tolist())
            x += (
                mpmath.inverse(mpmath.matrix(A.tolist()))
                * (E - mpmath.eye(3))
                * mpmath.matrix(v.tolist())
            )
            return np.array(x.tolist(), dtype=float).ravel()

    def inside(x):  # x in centre + generators beta + [-box, box] for some |beta| <= 1
        bounds = [(-1, 1)] * m + [(-b, b) for b in box]
        A_eq = np.hstack([generators, np.eye(3)])
        return linprog(np.zeros(m + 3), A_eq=A_eq, b_eq=x - centre, bounds=bounds).status == 0

    E_bound, U_bound = within[0][0], within[1][0]
    with mpmath.workdps(30):
        Eh = mpmath.expm(mpmath.matrix((A * h).tolist()))
        for s in np.linspace(0.0, h, 9):
            Es = mpmath.expm(mpmath.matrix((A * s).tolist()))
            bend = Es - mpmath.eye(3) - (Eh - mpmath.eye(3)) * (s / h)
            assert np.all(np.abs(np.array(bend.tolist(), dtype=float)) <= E_bound)
            assert np.all(np.abs(np.array(Es.tolist(), dtype=float)) <= U_bound)
    starts = [c + G @ np.sign(rng.normal(size=5)) for _ in range(10)]
    starts += [c + G @ rng.uniform(-1, 1, 5) for _ in range(10)]
    for e0 in starts:
        for s in np.linspace(0.0, h, 5):
            assert inside(exact(e0, s, v_mag * rng.choice([-1.0, 1.0], 3))), (e0, s)
    # Tightness against the reachable set's own box: its support along each axis, over a
    # fine grid of s (a lower bound of the truth); the set measured 1.00-1.04x of it.
    support_hw = np.zeros(3)
    for s in np.linspace(0.0, h, 201):
        E = scipy.linalg.expm(A * s)
        spread = np.abs(E @ G).sum(axis=1) + np.abs(np.linalg.solve(A, E - np.eye(3))) @ v_mag
        support_hw = np.maximum(support_hw, np.abs(E @ c - centre) + spread)
    set_hw = np.abs(generators).sum(axis=1) + box
    assert np.all(set_hw <= 1.1 * support_hw), (set_hw, support_hw)


def test_input_maps_hold_the_exact_input_integral_and_are_tight():
    """``input_maps``: ``int_0^h e^{A (h-s)} v(s) ds`` lies within ``h vary |v|`` of
    ``sum_q maps_q int_{piece q} v ds`` for inputs switching many times within the step (exact
    integrals, 30 digits, on the badly scaled matrix above at 1/512 s), for 1, 2 and 4 pieces.
    And ``vary`` is within 1.4x, entry by entry, of the true mean variation (quadrature; the
    pointwise bound at the step's ends, ``e^{|A| h/2} - I``, is 2x), and halves with twice the
    pieces."""
    import mpmath
    import scipy.linalg

    from drake_funnels.funnels.interval.linear import input_maps

    rng = np.random.default_rng(11)
    A = BADLY_SCALED
    h = 1 / 512
    v_mag = np.array([0.3, 5.0, 0.01])
    with mpmath.workdps(30):
        Am = mpmath.matrix(A.tolist())
        Ainv = mpmath.inverse(Am)

    def flow(a, b, v):  # int_a^b e^{A (h - s)} v ds for a constant v, 30 digits
        with mpmath.workdps(30):
            Ea = mpmath.expm(Am * (h - a))
            Eb = mpmath.expm(Am * (h - b))
            return Ainv * (Ea - Eb) * mpmath.matrix(v.tolist())

    totals = {}
    for pieces in (1, 2, 4):
        maps, vary = input_maps(A[None], h, pieces, 12)
        sub = h / pieces
        for _ in range(6):
            switches = np.sort(rng.uniform(0.0, h, 7))
            edges = np.unique(np.concatenate([[0.0, h], switches, sub * np.arange(pieces)]))
            exact = np.zeros(3)
            approx = np.zeros(3)
            for a, b in zip(edges[:-1], edges[1:], strict=True):
                v = v_mag * rng.choice([-1.0, 1.0], 3)
                exact += np.array(flow(a, b, v).tolist(), dtype=float).ravel()
                q = min(int((0.5 * (a + b)) // sub), pieces - 1)
                approx += maps[0, q] @ v * (b - a)
            assert np.all(np.abs(exact - approx) <= h * vary[0] @ v_mag), (pieces, exact - approx)
        s = (np.arange(2000) + 0.5) * h / 2000
        true = np.zeros((3, 3))
        for q in range(pieces):
            for si in s[(s >= q * sub) & (s < (q + 1) * sub)]:
                true += np.abs(scipy.linalg.expm(A * (h - si)) - maps[0, q]) / len(s)
        significant = true > 1e-12  # zero entries: quadrature noise against ~1e-23 bounds
        assert np.all(vary[0][significant] <= 1.4 * true[significant]), (pieces, vary, true)
        assert np.all(vary[0][significant] >= 0.999 * true[significant])
        totals[pieces] = vary[0].sum()
    assert totals[2] <= 0.55 * totals[1] and totals[4] <= 0.55 * totals[2], totals


def test_remainder_batch_reuses_bounds_only_over_boxes_it_covers():
    """``remainder_batch`` (``IntervalFunnelConfig.remainder_lookahead``): a batch's bounds
    are used for a later step only when that step's set box (and residual bound) lies inside
    the box the batch was bounded over; otherwise the step is bounded alone (None)."""
    from drake_funnels.funnels.arithmetic.interval_arithmetic import Interval
    from drake_funnels.funnels.interval.remainder import REMAINDER_MARGIN, remainder_batch

    calls = []

    class Model:
        @staticmethod
        def steps(steps, Tf, lo, hi, delta, AB, AB_time):
            calls.append((steps.copy(), lo.copy(), hi.copy(), delta.copy()))
            return Interval(-np.ones((len(steps), 2)), np.ones((len(steps), 2)))

    p = 3
    box = Interval(np.array([-1.0, -2.0, 0.0]), np.array([1.0, 1.0, 3.0]))
    delta = np.full(p, 1e-15)
    shape = (np.eye(p), box, delta, None)
    basis = {"T": np.eye(p), "Tinv": np.eye(p)}
    AB = np.zeros((10, 2, p))
    batch = remainder_batch(None, Model, 4, shape, basis, AB, None, 8)
    steps, lo, hi, deltas = calls[-1]
    assert list(steps) == [4, 5, 6, 7] and batch["start"] == 4 and batch["until"] == 8
    assert np.array_equal(lo[0], box.lo) and np.array_equal(hi[0], box.hi)  # exact for step 4
    grown = box.rad * (1 + REMAINDER_MARGIN)
    assert np.all(lo[1:] <= box.mid - grown) and np.all(hi[1:] >= box.mid + grown)
    # a later step whose box shrank, or grew by less than the margin: the batch's bounds
    inner = Interval(box.mid - 1.01 * box.rad, box.mid + 1.01 * box.rad)
    assert (
        remainder_batch(batch, Model, 5, (np.eye(p), inner, delta, None), basis, AB, None, 9)
        is batch
    )
    # grown past the margin in one coordinate, or a larger residual bound: bounded alone
    outer = Interval(box.lo, box.hi + np.array([0.0, 0.0, 0.1]))
    assert (
        remainder_batch(batch, Model, 6, (np.eye(p), outer, delta, None), basis, AB, None, 10)
        is None
    )
    assert (
        remainder_batch(batch, Model, 6, (np.eye(p), box, 10 * delta, None), basis, AB, None, 10)
        is None
    )
    assert len(calls) == 1


def test_reference_in_time_holds_the_reference_over_each_step():
    """``reference_in_time``'s ``c + a tau + [-b, b]`` holds r(t) = (sigma, sigma', ...) at
    sampled times of every step: on the drone's sharpest turn (one polynomial segment; b is
    then second order, far below |a|) and on a cubic spline whose break falls inside a step
    (there r'' jumps: that step falls back to the box of r, a = 0)."""
    from types import SimpleNamespace

    from pydrake.trajectories import PiecewisePolynomial

    from drake_funnels.funnels.interval.reference import reference_in_time
    from drake_funnels.robots import drone

    def check(primitive, times, k):
        c, a, b = reference_in_time(primitive, times, k)
        traj, order = primitive.reference_trajectory, primitive.reference_derivative_order
        rng = np.random.default_rng(3)
        for i in range(len(times) - 1):
            t = np.concatenate([times[i : i + 2], rng.uniform(times[i], times[i + 1], 6)])
            tau = (2 * t - times[i] - times[i + 1]) / (times[i + 1] - times[i])
            for tj, tauj in zip(t, tau, strict=True):
                r = np.concatenate(
                    [np.ravel(traj.derivative(m).value(tj)) for m in range(order + 1)]
                )[:k]
                assert np.all(np.abs(r - c[i] - a[i] * tauj) <= b[i] * (1 + 1e-9) + 1e-15)
        return a, b

    turn = drone.primitive_library()["x+0.6"]
    h = 1 / 64
    a, b = check(turn, np.arange(0, 65) * h, 20)
    assert b[:, 4].max() < 0.05 * np.abs(a[:, 4]).max()  # the lateral velocity
    breaks = [0.0, 0.3, 1.0]
    spline = PiecewisePolynomial.CubicShapePreserving(
        breaks, np.array([[0.0, 1.0, -0.5]]), zero_end_point_derivatives=True
    )
    straddling = SimpleNamespace(reference_trajectory=spline, reference_derivative_order=1)
    times = np.linspace(0.0, 1.0, 5)  # step 1, [0.25, 0.5], holds the break at 0.3
    a, b = check(straddling, times, 2)
    assert np.all(a[1] == 0.0) and np.all(a[[0, 2, 3]] != 0.0)


def test_reference_enclosure_holds_every_derivative_and_is_tight_late_in_a_segment():
    """``enclose_reference`` holds (r, r', ..., r^(order)) at sampled times of every step (on
    the drone's sharpest turn, one degree-9 segment, and on a spline whose break falls inside a
    step), and late in a segment it is as narrow as the reference's true range: at the last
    1/1024 s step of "x+0.6" the lateral position moves ~1e-11 m (its velocity and acceleration
    vanish at the end); the direct Horner and mean-value forms alone gave 1.4 mm there."""
    from pydrake.trajectories import PiecewisePolynomial

    from drake_funnels.funnels.reference_enclosure import enclose_reference
    from drake_funnels.robots import drone

    def check(traj, times, order):
        R = enclose_reference(traj, order, times[:-1], times[1:])
        rng = np.random.default_rng(5)
        for i in range(len(times) - 1):
            for t in np.concatenate([times[i : i + 2], rng.uniform(times[i], times[i + 1], 5)]):
                r = np.concatenate([np.ravel(traj.EvalDerivative(t, m)) for m in range(order + 1)])
                # the sample's own floating-point error: a few ulps of the terms' size
                slack = 1e-13 * (1 + np.abs(r))
                assert np.all(R.lo[i] <= r + slack) and np.all(r - slack <= R.hi[i]), (i, t)
        return R

    turn = drone.primitive_library()["x+0.6"]
    traj = turn.reference_trajectory
    order = turn.reference_derivative_order + 1
    times = np.concatenate([np.arange(0, 17) / 16, 1 - np.arange(3, -1, -1) / 1024])
    times = np.unique(times)
    check(traj, times, order)
    last = enclose_reference(traj, order, np.array([1 - 1 / 1024]), np.array([1.0]))
    samples = [traj.value(t)[0, 0] for t in np.linspace(1 - 1 / 1024, 1.0, 33)]
    true_range = max(samples) - min(samples)
    assert last.hi[0, 0] - last.lo[0, 0] < 1e-9 and true_range < 1e-9
    spline = PiecewisePolynomial.CubicShapePreserving(
        [0.0, 0.3, 1.0], np.array([[0.0, 1.0, -0.5]]), zero_end_point_derivatives=True
    )
    check(spline, np.linspace(0.0, 1.0, 5), 2)  # the step [0.25, 0.5] holds the break
