"""Second-order Taylor models (funnels/arithmetic/taylor_model.py) and the drone's remainder.

Pointwise soundness: at every sampled point of the box the exact value lies in the model's
polynomial plus its remainder interval. Then the drone: the remainder enclosure of one step
contains ``F(z, rho) - AB z`` at points of the error set, and it is several times narrower
than the interval-Hessian form it is intersected with; in time (the time-varying
linearisation), it contains ``F(z, rho(t)) - (AB + tau AB_time) z`` at points of the set and of
the step, and is narrower than the frozen one on a turn. Budget: ~40 s (the tape, ~10 s).
"""

from __future__ import annotations

import numpy as np
import pytest

from drake_funnels.funnels import interval as iv
from drake_funnels.funnels.arithmetic import taylor_model as tm
from drake_funnels.funnels.arithmetic.interval_arithmetic import Interval
from drake_funnels.funnels.error_dynamics.tape import IntervalTape
from drake_funnels.robots import drone

M_Q, M_R = 3, 2


def _inputs(rng, K):
    """Three xi-inputs and two rho-inputs as models and as functions of the unit box
    (``K=None``: scalar models, without the K axis)."""
    c = rng.uniform(-0.5, 0.5, size=M_Q + M_R)
    r = rng.uniform(0.05, 0.3, size=M_Q + M_R)
    r[M_Q:] = 0.01  # the reference's variation over a step is small: products go to I
    models = []
    shape = () if K is None else (K,)
    for j in range(M_Q + M_R):
        l = np.zeros((M_Q + M_R, *shape))
        l[j] = r[j]
        zero = np.zeros(shape)[()]
        models.append(tm.TaylorModel(np.full(shape, c[j])[()], l, None, zero, zero, M_Q, j < M_Q))
    return c, r, models


def _first(model):
    """(c, l, Q, lo, hi) of a model's first (or only) entry."""
    if np.ndim(model.c) == 0:
        return model.c, model.l, model.Q, model.lo, model.hi
    return model.c[0], model.l[:, 0], model.Q[:, :, 0], model.lo[0], model.hi[0]


def _expression(x, sin, cos, power):
    """A mix of every operation the quadrotor's tape uses."""
    a = sin(x[0] * x[1] + x[3])
    b = power(x[2] * x[2] + x[4] + 2.0, 1, 2)  # sqrt
    inv = power(cos(x[0]) + 1.5, -1, 1)
    return a * b * inv + x[1] * x[1] * x[1] - power(x[2] + 3.0, -3, 2)


def _tm_expression(models):
    const = [tm.TaylorModel.constant(Interval(v), M_Q) for v in (2.0, 1.5, 3.0)]
    x = models

    a = tm.tm_sin(x[0] * x[1] + x[3])
    b = tm.tm_power(x[2] * x[2] + x[4] + const[0], 1, 2)
    inv = tm.tm_power(tm.tm_cos(x[0]) + const[1], -1, 1)
    cube = x[1] * x[1] * x[1]
    tail = tm.tm_power(x[2] + const[2], -3, 2).scale(-1.0)
    return a * b * inv + cube + tail


@pytest.mark.parametrize("K", [1, None], ids=["vector", "scalar"])
def test_taylor_model_encloses_the_function_pointwise(K):
    rng = np.random.default_rng(0)
    for _trial in range(5):
        c, r, models = _inputs(rng, K)
        model = _tm_expression(models)
        m_c, m_l, m_Q, m_lo, m_hi = _first(model)
        # corners and random points of the unit box
        v = rng.uniform(-1, 1, size=(4000, M_Q + M_R))
        v[:64] = rng.choice([-1.0, 1.0], size=(64, M_Q + M_R))
        x = [c[j] + r[j] * v[:, j] for j in range(M_Q + M_R)]
        exact = _expression(x, np.sin, np.cos, lambda u, p, q: u ** (p / q))
        xi = v[:, :M_Q]
        poly = m_c + v @ m_l + np.einsum("si,ij,sj->s", xi, m_Q, xi)
        assert np.all(exact >= poly + m_lo) and np.all(exact <= poly + m_hi)
        box = model.bound()
        assert np.all(exact >= box.lo) and np.all(exact <= box.hi)
        # the remainder is third order: far narrower than the function's range
        assert m_hi - m_lo < 0.2 * (exact.max() - exact.min())


def _timed_inputs(rng):
    """Three xi-inputs and two reference inputs that move with the time tau (index M_Q of
    the variables, then one small independent variable each), as scalar models."""
    c = rng.uniform(-0.5, 0.5, size=M_Q + M_R)
    r = rng.uniform(0.05, 0.3, size=M_Q)
    slope = rng.uniform(0.02, 0.05, size=M_R)  # the reference's change over half a step
    rest = np.full(M_R, 1e-4)
    m = M_Q + 1 + M_R
    models = []
    for j in range(M_Q):
        l = np.zeros(m)
        l[j] = r[j]
        models.append(tm.TaylorModel(c[j], l, None, 0.0, 0.0, M_Q, True, tau=True))
    for j in range(M_R):
        l = np.zeros(m)
        l[M_Q], l[M_Q + 1 + j] = slope[j], rest[j]
        models.append(tm.TaylorModel(c[M_Q + j], l, None, 0.0, 0.0, M_Q, False, tau=True))

    def values(v):  # v: (S, m) points of the unit box (xi, tau, rho)
        x = [c[j] + r[j] * v[:, j] for j in range(M_Q)]
        x += [c[M_Q + j] + slope[j] * v[:, M_Q] + rest[j] * v[:, M_Q + 1 + j] for j in range(M_R)]
        return x

    return models, values, m


def test_taylor_models_in_time_enclose_pointwise_and_keep_the_time_products():
    """With ``tau`` the models keep ``xi tau`` (T) and ``tau^2`` (S) terms: pointwise sound
    (the polynomial with T and S, plus the remainder, holds the function at every sampled
    point), and the remainder is narrower than the same expression's without the time
    variable (where those products go to the interval)."""
    rng = np.random.default_rng(2)
    for _trial in range(5):
        models, values, m = _timed_inputs(rng)
        model = _tm_expression(models)
        assert model.T is not None and model.S is not None
        v = rng.uniform(-1, 1, size=(4000, m))
        v[:64] = rng.choice([-1.0, 1.0], size=(64, m))
        exact = _expression(values(v), np.sin, np.cos, lambda u, p, q: u ** (p / q))
        xi, tau = v[:, :M_Q], v[:, M_Q]
        poly = (
            model.c
            + v @ model.l
            + np.einsum("si,ij,sj->s", xi, model.Q, xi)
            + tau * (xi @ model.T)
            + model.S * tau**2
        )
        assert np.all(exact >= poly + model.lo) and np.all(exact <= poly + model.hi)
        box = model.bound()
        assert np.all(exact >= box.lo) and np.all(exact <= box.hi)
        # the same inputs with tau as a plain reference variable (no T, S)
        plain = [tm.TaylorModel(u.c, u.l, None, u.lo, u.hi, M_Q, u.xi, tau=False) for u in models]
        untimed = _tm_expression(plain)
        assert model.hi - model.lo < untimed.hi - untimed.lo
        # products xi tau and tau^2 are kept exactly: only the small rest goes to the interval
        mixed, mixed_plain = (x[0] * x[3] + x[1] * x[4] + x[3] * x[4] for x in (models, plain))
        assert mixed.hi - mixed.lo < 0.05 * (mixed_plain.hi - mixed_plain.lo)


def test_scalar_taylor_models_compute_what_vector_ones_do():
    """The drone's per-step remainder runs on scalar models (no K axis, for speed): the same
    operations, so the same coefficients and remainders, to the bit."""
    vector = _tm_expression(_inputs(np.random.default_rng(5), 1)[2])
    scalar = _tm_expression(_inputs(np.random.default_rng(5), None)[2])
    assert np.ndim(scalar.c) == np.ndim(scalar.lo) == 0 and scalar.l.ndim == 1
    for a, b in zip(_first(vector), _first(scalar), strict=True):
        assert np.array_equal(a, b)
    assert vector.bound().lo[0] == scalar.bound().lo and vector.bound().hi[0] == scalar.bound().hi


def test_taylor_model_remainder_shrinks_cubically():
    """Halving the box divides the remainder by about eight (third order), not four."""
    widths = []
    for scale in (0.2, 0.1, 0.05):
        l = np.zeros((1, 1))
        l[0] = scale
        x = tm.TaylorModel(np.array([0.3]), l, None, np.zeros(1), np.zeros(1), 1, True)
        y = tm.tm_sin(x * x + tm.TaylorModel.constant(Interval(0.2), 1))
        widths.append(y.hi[0] - y.lo[0])
    assert widths[0] / widths[1] > 6 and widths[1] / widths[2] > 6


def test_atan2_of_reference_values_encloses_and_refuses_the_branch_cut():
    rng = np.random.default_rng(4)
    l_y, l_x = np.zeros((2, 1)), np.zeros((2, 1))
    l_y[0], l_x[1] = 0.1, 0.05  # two reference variables (m_q = 0: no xi)
    y = tm.TaylorModel(np.array([0.3]), l_y, None, np.zeros(1), np.zeros(1), 0, False)
    x = tm.TaylorModel(np.array([2.0]), l_x, None, np.zeros(1), np.zeros(1), 0, False)
    model = tm.tm_atan2(y, x)
    v = rng.uniform(-1, 1, size=(2000, 2))
    exact = np.arctan2(0.3 + 0.1 * v[:, 0], 2.0 + 0.05 * v[:, 1])
    poly = model.c[0] + v @ model.l[:, 0]
    assert np.all(exact >= poly + model.lo[0]) and np.all(exact <= poly + model.hi[0])
    x_cut = tm.TaylorModel(np.array([0.02]), l_x, None, np.zeros(1), np.zeros(1), 0, False)
    with pytest.raises(ValueError, match="atan2 needs x > 0"):
        tm.tm_atan2(y, x_cut)


def test_eigen_quadratic_range_encloses_and_is_exact_for_a_definite_rank_one_form():
    """xi'Q xi over the box: the eigen bound holds at random and corner points (one Q and a
    batch), is exact for Q = q q' (where the entrywise bound reaches -(sum |q|)^2 below), and
    ``quadratic_range`` is the intersection of both, never wider than either."""
    rng = np.random.default_rng(5)
    m, K = 18, 6
    A = rng.normal(size=(m, m, K)) * np.logspace(-3, 2, m)[:, None, None]
    Q = 0.5 * (A + np.swapaxes(A, 0, 1))
    xi = np.concatenate([rng.uniform(-1, 1, (2000, m)), rng.choice([-1.0, 1.0], (2000, m))])
    values = np.einsum("pi,ijk,pj->pk", xi, Q, xi)  # (points, K)
    lo, hi = tm.eigen_quadratic_range(Q)
    assert lo.shape == hi.shape == (K,)
    assert np.all(values >= lo) and np.all(values <= hi)
    one_lo, one_hi = tm.eigen_quadratic_range(Q[..., 2])
    assert np.isclose(one_lo, lo[2], rtol=1e-12) and np.isclose(one_hi, hi[2], rtol=1e-12)
    q = rng.normal(size=m)
    r_lo, r_hi = tm.eigen_quadratic_range(np.outer(q, q))
    exact = np.abs(q).sum() ** 2
    assert -1e-12 * exact <= r_lo <= 0.0
    assert exact <= r_hi <= exact * (1 + 1e-9)
    model = tm.TaylorModel(0.0, None, np.outer(q, q), 0.0, 0.0, m, True)
    b_lo, b_hi = model.quadratic_range()
    assert b_lo == pytest.approx(r_lo, abs=1e-12 * exact) and b_hi <= r_hi
    entrywise = tm.TaylorModel(0.0, None, Q, np.zeros(K), np.zeros(K), m, True)
    q_lo, q_hi = entrywise.quadratic_range()
    assert np.all(q_lo >= lo) and np.all(q_hi <= hi)
    assert np.all(values >= q_lo) and np.all(values <= q_hi)


def test_inverse_enclosure_contains_the_exact_inverse():
    rng = np.random.default_rng(1)
    T = rng.standard_normal((6, 6)) + 3 * np.eye(6)
    X, delta = tm.inverse_enclosure(T)
    import sympy

    exact = sympy.Matrix(6, 6, [sympy.Rational(v) for v in T.ravel()]).inv()
    error = exact - sympy.Matrix(6, 6, [sympy.Rational(v) for v in X.ravel()])
    assert max(abs(v) for v in error) <= sympy.Rational(delta)
    with pytest.raises(ValueError, match="singular"):
        tm.inverse_enclosure(np.array([[1.0, 1.0], [1.0, 1.0]]))


def _step_problem_params():
    from drake_funnels.systems.mellinger import MellingerGains

    return drone.DroneParams(gains=MellingerGains(attitude_frequency=30.0))


@pytest.fixture(scope="module")
def step_problem():
    """One step of "x+0.6" at t = 0.5 s with the error set of the full disturbance box in the
    linearisation (what the remainder is bounded on), with the attitude gain wR = 30 rad/s
    at which the ratios below were measured (the default wR = 60 keeps the set's attitude
    errors smaller; there the remainder model comes out 1.6-1.9x narrower than the Hessian form)."""
    params = _step_problem_params()
    problem = drone.funnel_problem(params=params, coordinates="diagonal")
    tape = IntervalTape(problem.dynamics(), problem.nominal_map, problem.coordinates)
    tape.ed = tape.error_dynamics()
    primitive = drone.primitive_library(params)["x+0.6"]
    n, d, k = 12, 6, 20
    t = np.array([0.5])
    ref = primitive.reference(t)[:, :k]
    R = Interval(ref - 1e-4 * (np.abs(ref) + 1), ref + 1e-4 * (np.abs(ref) + 1))
    J = np.array(tape.jac_ew_point(*[0.0] * (n + d), *ref[0])).reshape(n, n + d)
    gamma = drone.DISTURBANCE_BOX.half_widths
    W = Interval(-gamma, gamma)
    # The frozen-time linearisation's reachable set over 1 s: a set shaped like a funnel's.
    from scipy.linalg import expm

    h = 1.0 / 64.0
    A, B = J[:, :n], J[:, n:]
    G = np.hstack([h * expm(A * h * j) @ B * gamma[None, :] for j in range(64)])
    shape = iv.shape_coordinates(np.zeros(n), G, np.zeros(n), W, n)
    return tape, R, J, W, G, shape


def _points_of_the_set(shape, rng, S):
    """S points z = (e, w) of a step's set: its box in shape coordinates, 500 corners first."""
    Tf, yz = shape[0], shape[1]
    p = len(yz.lo)
    y = yz.lo[:, None] + (yz.hi - yz.lo)[:, None] * rng.uniform(size=(p, S))
    y[:, :500] = np.where(rng.uniform(size=(p, 500)) < 0.5, yz.lo[:, None], yz.hi[:, None])
    return Tf @ y


def _tape_difference(tape, z, r_cols):
    """``F(z, r) - F(0, r)`` at the points z (columns) and references ``r_cols``, enclosed by
    the tape, in tape coordinates ``y' = P e'``."""
    n, d = 12, 6
    S = z.shape[1]

    def tape_value(e, w):
        e_cols = [Interval(e[j]) for j in range(n)]
        out = tape.evaluate(e_cols, [Interval(w[j]) for j in range(d)], r_cols, False)
        return Interval(np.stack([o.v.lo for o in out]), np.stack([o.v.hi for o in out]))

    F = tape_value(z[:n], z[n:]) - tape_value(np.zeros((n, S)), np.zeros((d, S)))
    # tape coordinates: y' = P e' (P diagonal, powers of two: exact)
    assert np.all(np.diag(np.diag(tape.P)) == tape.P)
    return Interval(np.diag(tape.P)[:, None] * F.lo, np.diag(tape.P)[:, None] * F.hi)


def test_drone_remainder_model_encloses_sampled_remainders(step_problem):
    tape, R, AB, W, G, shape = step_problem
    k = 20
    rem = tape.remainder_model(R)(0, shape, AB)
    rng = np.random.default_rng(3)
    S = 3000
    z = _points_of_the_set(shape, rng, S)
    r = R.lo[0][:, None] + (R.hi - R.lo)[0][:, None] * rng.uniform(size=(k, S))
    Fy = _tape_difference(tape, z, [r[j] for j in range(k)])
    lin = AB @ z
    remainder = Fy - Interval(lin - 1e-12 * np.abs(lin), lin + 1e-12 * np.abs(lin))
    # every sampled remainder's enclosure meets the model's enclosure
    assert np.all(remainder.hi >= rem.lo[:, None]) and np.all(remainder.lo <= rem.hi[:, None])
    # and the model is not vacuous: the sampled values reach a good part of it in the
    # angular-acceleration rows
    sampled = np.maximum(np.abs(remainder.lo), np.abs(remainder.hi)).max(axis=1)
    assert np.all(sampled[9:] > 0.05 * rem.mag[9:])


def test_drone_remainder_model_is_tighter_than_the_interval_hessian(step_problem):
    """The interval Hessian over the set's box is what limited the drone's funnels."""
    tape, R, AB, W, G, shape = step_problem
    n, d = 12, 6
    rem = tape.remainder_model(R)(0, shape, AB)
    box = np.abs(G).sum(axis=1)
    args = [Interval(-box[j : j + 1], box[j : j + 1]) for j in range(n)]
    args += [Interval(W.lo[j : j + 1], W.hi[j : j + 1]) for j in range(d)]
    args += [Interval(R.lo[0, j : j + 1], R.hi[0, j : j + 1]) for j in range(tape.k)]
    tape.clear_cache()
    H_lo, H_hi = (H[..., 0] for H in tape.hessian_bounds(*args))
    quad = iv.quadratic_in_shape_coordinates(H_lo, H_hi, shape)
    # measured 2.0-2.4x here (4-9x on the full box's linear reachable set, see
    # tools/drone_remainder.py)
    assert np.all(rem.mag[9:] < quad.mag[9:] / 2)


def test_drone_interval_hessian_is_symmetric_and_holds_difference_quotients(step_problem):
    """The tape stores Hessians as their upper triangle: the full array it returns is
    symmetric, and over a box it holds every central difference quotient of the Jacobian
    (rigorous Jacobian enclosures at points inside the box: the quotient is the mean of the
    Hessian over a segment in the box, so it must meet the Hessian's enclosure)."""
    tape, R, AB, W, G, shape = step_problem
    n, d, k = 12, 6, 20
    p = n + d
    box = np.abs(G).sum(axis=1)
    half = np.concatenate([box, W.hi])
    args = [Interval(-half[j : j + 1], half[j : j + 1]) for j in range(p)]
    args += [Interval(R.lo[0, j : j + 1], R.hi[0, j : j + 1]) for j in range(k)]
    tape.clear_cache()
    H_lo, H_hi = (H[..., 0] for H in tape.hessian_bounds(*args))
    assert np.array_equal(H_lo, np.swapaxes(H_lo, 1, 2))
    assert np.array_equal(H_hi, np.swapaxes(H_hi, 1, 2))
    rng = np.random.default_rng(8)
    S, s = 8, 0.25
    z = rng.uniform(-(1 - s), 1 - s, size=(p, S)) * half[:, None]
    step = s * half
    # columns: point, direction b, sign
    plus = np.repeat(z[:, :, None], p, axis=2) + np.eye(p)[:, None, :] * step[:, None, None]
    minus = plus - 2 * np.eye(p)[:, None, :] * step[:, None, None]
    cols = np.concatenate([plus.reshape(p, -1), minus.reshape(p, -1)], axis=1)
    ref = 0.5 * (R.lo[0] + R.hi[0])
    tape.clear_cache()
    J = tape.jac_ew_interval(
        *[Interval(cols[j]) for j in range(p)], *[np.full(cols.shape[1], ref[j]) for j in range(k)]
    )
    half_cols = cols.shape[1] // 2
    for i in range(n):
        for a in range(p):
            Jp = Interval(J[i][a].lo[:half_cols], J[i][a].hi[:half_cols])
            Jm = Interval(J[i][a].lo[half_cols:], J[i][a].hi[half_cols:])
            quotient = (Jp - Jm) / np.repeat(2 * step[None, :], S, axis=0).ravel()
            quotient = Interval(quotient.lo.reshape(S, p), quotient.hi.reshape(S, p))
            assert np.all(quotient.hi >= H_lo[i, a][None, :]), (i, a)
            assert np.all(quotient.lo <= H_hi[i, a][None, :]), (i, a)


def test_tube_bounds_from_the_tapes_arrays_equal_the_nested_lists(step_problem):
    """``tube.tube_bounds`` reads the drone tape's Jacobian and Hessian as arrays
    (``ErrorDynamics.jacobian_hessian_bounds``); the generic path builds nested lists of
    intervals and restacks them. Both must give the same floats."""
    import dataclasses

    tape, R, AB, W, G, shape = step_problem
    n, k = 12, tape.k
    rng = np.random.default_rng(11)
    rad = np.abs(G).sum(axis=1) * rng.uniform(0.5, 1.5, (3, n))
    tube = Interval(-rad, rad)
    r_cols = [Interval(np.repeat(R.lo[0, j], 3), np.repeat(R.hi[0, j], 3)) for j in range(k)]
    rdot_cols = [Interval(np.zeros(3)) for _ in range(k)]
    AB3 = np.repeat(AB[None], 3, axis=0)
    nested = dataclasses.replace(tape.ed, jacobian_hessian_bounds=None)
    tape.clear_cache()
    fast = iv.tube.tube_bounds(tape.ed, tube, W, r_cols, rdot_cols, AB3)
    tape.clear_cache()
    slow = iv.tube.tube_bounds(nested, tube, W, r_cols, rdot_cols, AB3)
    assert fast.keys() == slow.keys()
    for key in fast:
        assert fast[key].shape[0] == 3
        assert np.array_equal(fast[key], slow[key]), key


def _timed_step(step_problem, h=1 / 512, scale=0.25):
    """The step of ``step_problem`` as a real step [0.5 - h/2, 0.5 + h/2] of "x+0.6" (the
    reference enclosed over it, also in time), with the set scaled by ``scale`` (a set the
    size of the library's, where the linearisation's time variation is a large part of the
    remainder)."""
    from drake_funnels.funnels.reference_enclosure import enclose_reference

    tape, _, AB, W, G, _ = step_problem
    n, k = 12, tape.k
    primitive = drone.primitive_library(_step_problem_params())["x+0.6"]
    times = np.array([0.5 - h / 2, 0.5 + h / 2])
    order = primitive.reference_derivative_order
    R = enclose_reference(primitive.reference_trajectory, order + 1, times[:-1], times[1:])[:, :k]
    shape = iv.shape_coordinates(np.zeros(n), scale * G, np.zeros(n), W, n)
    _, _, _, AB_time = iv.linear.linearisation_in_time(
        tape.ed, primitive, times, AB[None, :, :n], 12
    )
    in_time = iv.reference.reference_in_time(primitive, times, k)
    return tape, primitive, times, R, shape, AB, AB_time[0], in_time


def test_drone_remainder_in_time_encloses_sampled_remainders(step_problem):
    """``remainder_model(R, reference_in_time=...)`` encloses ``F(z, rho(t)) - (AB + tau
    AB_time) z`` at points z of the set and times t of the step (tau = (2 t - t_k -
    t_{k+1}) / h), the remainder of the time-varying linearisation."""
    tape, primitive, times, R, shape, AB, AB_time, in_time = _timed_step(step_problem)
    k = tape.k
    rem = tape.remainder_model(R, reference_in_time=in_time)(0, shape, AB, AB_time)
    rng = np.random.default_rng(4)
    S = 3000
    z = _points_of_the_set(shape, rng, S)
    t = rng.uniform(times[0], times[1], size=S)
    t[:100] = np.repeat(times, 50)
    tau = (2 * t - times[0] - times[1]) / (times[1] - times[0])
    r = primitive.reference(t)[:, :k].T
    Fy = _tape_difference(tape, z, [r[j] for j in range(k)])
    lin = AB @ z + tau[None, :] * (AB_time @ z)
    remainder = Fy - Interval(lin - 1e-12 * np.abs(lin), lin + 1e-12 * np.abs(lin))
    assert np.all(remainder.hi >= rem.lo[:, None]) and np.all(remainder.lo <= rem.hi[:, None])
    sampled = np.maximum(np.abs(remainder.lo), np.abs(remainder.hi)).max(axis=1)
    assert np.all(sampled[9:] > 0.05 * rem.mag[9:])


def test_drone_remainder_in_time_is_tighter_than_the_frozen_one_on_a_turn(step_problem):
    """On the sharpest turn the frozen linearisation's remainder holds the reference's
    first-order variation over the step, ``(J(rho(t)) - J(rho_mid)) z``; the time-varying one
    subtracts it (measured 0.61-0.67 of the frozen bound in the angular-acceleration rows)."""
    tape, primitive, times, R, shape, AB, AB_time, in_time = _timed_step(step_problem)
    frozen = tape.remainder_model(R)(0, shape, AB)
    timed = tape.remainder_model(R, reference_in_time=in_time)(0, shape, AB, AB_time)
    assert np.all(timed.mag[9:] < 0.8 * frozen.mag[9:])
    with pytest.raises(ValueError, match="AB_time goes with"):
        tape.remainder_model(R)(0, shape, AB, AB_time)


def test_drone_remainder_for_several_steps_at_once_matches_one_at_a_time(step_problem):
    """``remainder.steps`` (the vectorised bound of ``IntervalFunnelConfig.remainder_lookahead``)
    gives, for each step over its own box, the bound ``remainder`` gives for that step alone
    (to rounding: the same operations, summed in another order), here for the two halves of a
    step with the set's box shrunk for the second."""
    tape, _, AB, W, G, _ = step_problem
    n, k = 12, tape.k
    h = 1 / 1024
    primitive = drone.primitive_library(_step_problem_params())["x+0.6"]
    times = np.array([0.5 - h, 0.5, 0.5 + h])
    from drake_funnels.funnels.reference_enclosure import enclose_reference

    order = primitive.reference_derivative_order
    R = enclose_reference(primitive.reference_trajectory, order + 1, times[:-1], times[1:])[:, :k]
    J = np.repeat(AB[None], 2, axis=0)
    _, _, _, AB_time = iv.linear.linearisation_in_time(tape.ed, primitive, times, J[:, :, :n], 12)
    model = tape.remainder_model(
        R, reference_in_time=iv.reference.reference_in_time(primitive, times, k)
    )
    shape = iv.shape_coordinates(np.zeros(n), 0.25 * G, np.zeros(n), W, n)
    Tf, yz, delta, _ = shape
    lo = np.stack([yz.lo, 0.9 * yz.lo])
    hi = np.stack([yz.hi, 0.9 * yz.hi])
    both = model.steps(np.arange(2), Tf, lo, hi, np.stack([delta, delta]), J, AB_time)
    for i in range(2):
        box = Interval(lo[i], hi[i])
        alone = model(i, (Tf, box, delta, iv.shape.outer_interval(box)), J[i], AB_time[i])
        np.testing.assert_allclose(both.lo[i], alone.lo, rtol=1e-12, atol=1e-300)
        np.testing.assert_allclose(both.hi[i], alone.hi, rtol=1e-12, atol=1e-300)
    # the smaller box gives the smaller bound (it is not the first step's, reused)
    assert np.all(both.mag[1, 9:] < both.mag[0, 9:])


# -- the compiled operations (funnels/arithmetic/taylor_kernel.py) -----------------------------
def _kernel_expression(store, rows):
    """``_tm_expression`` as a ``taylor_kernel`` program on ``store``, whose ``rows`` 0..7 hold
    the five inputs and the constants 2, 1.5, 3; returns the result's row."""
    from drake_funnels.funnels.arithmetic import taylor_kernel as tk

    x, c = rows[:5], rows[5:]
    program, next_row = [], [8]

    def op(code, a, b=-1, num=0, den=1):
        program.append((code, next_row[0], a, b, num, den))
        next_row[0] += 1
        return next_row[0] - 1

    a = op(tk.SIN, op(tk.ADD, op(tk.MUL, x[0], x[1]), x[3]))
    b = op(tk.POW, op(tk.ADD, op(tk.ADD, op(tk.MUL, x[2], x[2]), x[4]), c[0]), num=1, den=2)
    inv = op(tk.POW, op(tk.ADD, op(tk.COS, x[0]), c[1]), num=-1, den=1)
    cube = op(tk.MUL, op(tk.MUL, x[1], x[1]), x[1])
    tail = op(tk.SCALE, op(tk.POW, op(tk.ADD, x[2], c[2]), num=-3, den=2), num=0)
    out = op(tk.ADD, op(tk.ADD, op(tk.MUL, op(tk.MUL, a, b), inv), cube), tail)
    store.run(np.array(program, dtype=np.int64), constants=[-1.0])
    return out


def _assert_models_equal(a, b):
    def terms(u):
        zero = np.zeros_like
        return (
            u.c,
            u.l,
            zero(b.Q if b.Q is not None else a.Q) if u.Q is None else u.Q,
            np.zeros(u.m_q) if u.T is None else u.T,
            0.0 if u.S is None else u.S,
        )

    for x, y in zip(terms(a), terms(b), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-15)
    # the remainder intervals: equal up to rounding of sums taken in another order
    scale = a.magnitude()
    np.testing.assert_allclose([a.lo, a.hi], [b.lo, b.hi], rtol=1e-9, atol=1e-13 * scale)
    np.testing.assert_allclose(
        [a.bound().lo, a.bound().hi], [b.bound().lo, b.bound().hi], rtol=1e-12
    )


@pytest.mark.parametrize("timed", [False, True], ids=["frozen", "in-time"])
def test_compiled_taylor_operations_match_taylor_model_and_enclose(timed):
    """Every compiled operation (additions, products, sin, cos, powers, scaling) gives the
    model ``TaylorModel`` gives for the same expression, to rounding, and the result encloses
    the function at sampled points of the box."""
    from drake_funnels.funnels.arithmetic.taylor_kernel import ModelStore

    rng = np.random.default_rng(5)
    for _trial in range(3):
        if timed:
            models, values, m = _timed_inputs(rng)
        else:
            c, r, models = _inputs(rng, None)
            m = M_Q + M_R

            def values(v, c=c, r=r):
                return [c[j] + r[j] * v[:, j] for j in range(M_Q + M_R)]

        const = [tm.TaylorModel.constant(Interval(v), M_Q, tau=timed) for v in (2.0, 1.5, 3.0)]
        store = ModelStore(40, m, M_Q, timed)
        for row, model in enumerate(models + const):
            store.put(row, model)
        row = _kernel_expression(store, list(range(8)))
        compiled, expected = store.get(row), _tm_expression(models)
        _assert_models_equal(compiled, expected)
        v = rng.uniform(-1, 1, size=(4000, m))
        v[:64] = rng.choice([-1.0, 1.0], size=(64, m))
        exact = _expression(values(v), np.sin, np.cos, lambda u, p, q: u ** (p / q))
        box = compiled.bound()
        assert np.all(exact >= box.lo) and np.all(exact <= box.hi)


def test_compiled_taylor_operations_refuse_undefined_ranges():
    """A square root over a range reaching below zero, and a store whose quadratic variables
    do not fit, are errors that say so (not NaN)."""
    from drake_funnels.funnels.arithmetic import taylor_kernel as tk

    store = tk.ModelStore(4, M_Q + M_R, M_Q, False)
    l = np.zeros(M_Q + M_R)
    l[0] = 1.0  # x in [-0.5, 1.5]
    store.put(0, tm.TaylorModel(0.5, l, None, 0.0, 0.0, M_Q, True))
    program = np.array([(tk.POW, 1, 0, -1, 1, 2)], dtype=np.int64)
    with pytest.raises(ValueError, match="sqrt of an interval reaching below zero"):
        store.run(program)
    with pytest.raises(ValueError, match="m_q = 6 does not fit m = 5"):
        tk.ModelStore(4, 5, 6, False)


@pytest.mark.parametrize("timed", [False, True], ids=["frozen", "in-time"])
def test_drone_remainder_compiled_matches_the_numpy_taylor_models(step_problem, timed):
    """The drone's remainder bound with its Taylor models run as one compiled program
    (``IntervalTape.compiled_remainder``, the default) equals the bound from ``TaylorModel``'s numpy
    operations, to rounding, frozen and in time."""
    tape, primitive, times, R, shape, AB, AB_time, in_time = _timed_step(step_problem)
    args = (0, shape, AB, AB_time) if timed else (0, shape, AB)
    bounds = {}
    try:
        for compiled in (False, True):
            tape.compiled_remainder = compiled
            model = tape.remainder_model(R, reference_in_time=in_time if timed else None)
            bounds[compiled] = model(*args)
    finally:
        tape.compiled_remainder = True
    np.testing.assert_allclose(bounds[True].lo, bounds[False].lo, rtol=1e-12)
    np.testing.assert_allclose(bounds[True].hi, bounds[False].hi, rtol=1e-12)


def _tube_args(step_problem, rng, K, offset):
    """Tube boxes of K steps around the set of ``step_problem`` (scaled per step; shifted by
    ``offset`` radii, so that with offset > 1 they no longer hold 0), W and the reference."""
    tape, R, AB, W, G, shape = step_problem
    n, d, k = 12, 6, tape.k
    rad = np.abs(G).sum(axis=1)[:, None] * rng.uniform(0.5, 1.5, (n, K))
    centre = offset * rad
    e = [Interval(centre[j] - rad[j], centre[j] + rad[j]) for j in range(n)]
    w = [Interval(np.full(K, W.lo[j]), np.full(K, W.hi[j])) for j in range(d)]
    r = [Interval(np.repeat(R.lo[0, j], K), np.repeat(R.hi[0, j], K)) for j in range(k)]
    return (*e, *w, *r)


@pytest.mark.parametrize("offset", [0.0, 1.5], ids=["holds-zero", "off-zero"])
def test_compiled_tube_derivatives_match_the_numpy_duals(step_problem, offset):
    """The tube's Jacobian and Hessian from ``arithmetic.dual_kernel`` (``compiled_duals``,
    the default) equal those of the numpy duals (``evaluate_nodes``) to rounding: 1e-12 of
    each output row's largest entry, with (a tube holding 0) and without the mean-value
    tightening, with and without second derivatives."""
    tape = step_problem[0]
    args = _tube_args(step_problem, np.random.default_rng(21), 5, offset)
    results = {}
    try:
        for compiled in (False, True):
            tape.compiled_duals = compiled
            for second in (False, True):
                tape.clear_cache()
                _, J, H = tape.tube_derivatives(args, second)
                results[compiled, second] = (J, H)
    finally:
        tape.compiled_duals = True
        tape.clear_cache()
    for second in (False, True):
        pairs = [(results[True, second][0], results[False, second][0])]
        if second:
            pairs.append((results[True, True][1], results[False, True][1]))
        for (lo, hi), (lo_ref, hi_ref) in pairs:
            assert lo.shape == lo_ref.shape
            axes = tuple(range(1, lo.ndim - 1))  # per output row and step
            scale = np.max(np.maximum(np.abs(lo_ref), np.abs(hi_ref)), axis=axes, keepdims=True)
            assert np.all(np.abs(lo - lo_ref) <= 1e-12 * scale)
            assert np.all(np.abs(hi - hi_ref) <= 1e-12 * scale)
            assert np.all(hi - lo > 0)  # not collapsed: the tube has width


def test_compiled_tube_jacobian_holds_difference_quotients_of_the_dynamics(step_problem):
    """Independent of both derivative codes: over a tube, the compiled Jacobian holds every
    central difference quotient of F (values from the numpy tape at points of the tube: the
    quotient is the mean of the derivative over a segment in the tube)."""
    tape = step_problem[0]
    n, d = 12, 6
    p = n + d
    rng = np.random.default_rng(22)
    args = _tube_args(step_problem, rng, 1, 0.0)
    tape.clear_cache()
    J_lo, J_hi, _, _ = tape.jacobian_hessian_bounds(*args)
    lo = np.array([a.lo[0] for a in args[:p]])
    hi = np.array([a.hi[0] for a in args[:p]])
    S, s = 6, 0.2
    z = lo[:, None] + (hi - lo)[:, None] * rng.uniform(s, 1 - s, size=(p, S))
    step = s * (hi - lo)
    r_mid = [0.5 * (a.lo + a.hi) for a in args[p:]]

    def values(points):  # (p, m) -> F in tape coordinates as an Interval (n, m)
        m = points.shape[1]
        out = tape.evaluate(
            [Interval(points[j]) for j in range(n)],
            [Interval(points[n + j]) for j in range(d)],
            [np.full(m, r[0]) for r in r_mid],
            False,
        )
        F = Interval(np.stack([o.v.lo for o in out]), np.stack([o.v.hi for o in out]))
        return Interval(np.diag(tape.P)[:, None] * F.lo, np.diag(tape.P)[:, None] * F.hi)

    for a in range(p):
        shift = np.zeros((p, 1))
        shift[a] = step[a]
        quotient = (values(z + shift) - values(z - shift)) / (2 * step[a])
        assert np.all(quotient.hi >= J_lo[:, a, :1]), a
        assert np.all(quotient.lo <= J_hi[:, a, :1]), a


def test_shape_basis_sums_equal_numpys_on_a_slice():
    """``shape.shape_basis``'s compiled row sums (``_generator_sums``) equal numpy's formulas on
    a non-contiguous slice of a generator array, as ``propagate.propagate`` passes it."""
    rng = np.random.default_rng(23)
    n = 12
    G = rng.standard_normal((n, 900))[:, :700] * np.logspace(-6, 0, n)[:, None]
    c = rng.standard_normal(n)
    basis = iv.shape.shape_basis(c, G, n)
    T, Tinv = basis["T"], basis["Tinv"]
    Gy, cy = Tinv @ G, Tinv @ c
    np.testing.assert_allclose(basis["cy"], cy, rtol=1e-14)
    np.testing.assert_allclose(basis["abs_Gy"], np.abs(Gy).sum(axis=1), rtol=1e-12)
    # the residual of T Gy = G is itself rounding-sized: it may differ by what
    # ``shape.shape_with_box`` adds for rounding, 4 (n + 2) u (|T| |Gy| + |G|)
    expected = np.abs(G - T @ Gy).sum(axis=1) + np.abs(c - T @ cy)
    rounding = 4 * (n + 2) * 2.0**-53 * (np.abs(T) @ np.abs(Gy).sum(axis=1) + basis["magnitude"])
    assert np.all(np.abs(basis["resid"] - expected) <= rounding)
    assert np.all(basis["resid"] > 0)
    np.testing.assert_allclose(basis["magnitude"], np.abs(G).sum(axis=1) + np.abs(c), rtol=1e-12)


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "numpy"])
def test_tube_derivatives_over_a_tube_where_the_dynamics_are_undefined_raise(
    step_problem, compiled
):
    """A tube wide enough that a divisor's range reaches zero (cos(pitch), the thrust's
    norm) raises the ValueError that ``funnels.interval`` turns into FunnelBlowUpError."""
    tape = step_problem[0]
    args = _tube_args(step_problem, np.random.default_rng(24), 2, 0.0)
    n = 12
    wide = tuple(Interval(a.lo * 1e4, a.hi * 1e4) for a in args[:n]) + args[n:]
    tape.compiled_duals = compiled
    try:
        tape.clear_cache()
        with pytest.raises(ValueError, match="undefined over a tube"):
            tape.jacobian_hessian_bounds(*wide)
    finally:
        tape.compiled_duals = True
        tape.clear_cache()
