"""tools/drone_sos_probe.py: the pieces behind its finding that SOS does not fit the drone.

Budget: about 30 s (the tape and the closed loop's numeric form are built once).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from pydrake.symbolic import Variable

from drake_funnels.funnels import sos
from drake_funnels.robots import drone
from drake_funnels.systems.symbolic_dynamics import ClosedLoopDynamics

FRACTION = drone.FUNNEL_DISTURBANCE_FRACTION
GAMMA = drone.DISTURBANCE_BOX.scaled(FRACTION).half_widths


@pytest.fixture(scope="module")
def probe():
    path = Path(__file__).parents[1] / "tools" / "drone_sos_probe.py"
    spec = importlib.util.spec_from_file_location("drone_sos_probe", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def tape(probe):
    return probe.state_tape()


@pytest.fixture(scope="module")
def primitive():
    return drone.primitive_library()["x+0.6"]


def test_linear_reach_at_end_is_the_exact_sum_where_inverting_the_transition_fails(probe):
    """A stiff scalar loop e' = -a e + w, |w| <= g, from |e(0)| <= s: the midpoint-rule reach
    at the end is s e^(-aT) + g h e^(-ah/2) (1 - e^(-aT)) / (1 - e^(-ah)) in closed form."""
    a, g, s, h, K = 80.0, 0.3, 0.01, probe.STEP, 256
    A = np.full((K, 1, 1), -a)
    B = np.ones((K, 1, 1))
    got = probe.linear_reach_at_end(A, B, np.array([g]), np.array([[s**2]]), h)
    T = K * h
    exact = s * np.exp(-a * T) + g * h * np.exp(-a * h / 2) * (1 - np.exp(-a * T)) / (
        1 - np.exp(-a * h)
    )
    np.testing.assert_allclose(got, [exact], rtol=1e-12)
    # The car's estimate (inverting the state-transition matrices) agrees where it is well
    # conditioned (a 1 s decay of e^-2) and not where the transition is e^(-80 T).
    mild = probe.linear_reach_at_end(A / 40, B, np.array([g]), np.array([[s**2]]), h)
    mild_car = sos.linear_reachable_half_widths(A / 40, B, np.array([g]), np.eye(1) * s**2, 1, h)
    np.testing.assert_allclose(mild, mild_car[-1], rtol=1e-9)


def test_taylor_models_enclose_the_error_dynamics_over_the_set(probe, tape, primitive):
    """F(M y, diag(gamma) v) lies within delta of c + l z + z'Q z at random and corner z,
    with F from the real Diagram's numeric form, f(x_nom + e, w, r) - f(x_nom, 0, r)."""
    dynamics = ClosedLoopDynamics.from_diagram(
        drone.closed_loop(primitive, reference_as_input=True)
    )
    f = dynamics.numpy_function()
    t = 0.37
    r = primitive.reference(t)
    x_nom = primitive.nominal_state(t)
    M = np.linalg.cholesky(probe.inlet_ellipsoid_shape(FRACTION))
    c, l, Q, delta = probe.taylor_models(tape, r, M, GAMMA)
    rng = np.random.default_rng(0)
    n = drone.NUM_STATES
    z = np.concatenate([rng.uniform(-1, 1, (400, 18)), rng.choice([-1.0, 1.0], (400, 18))])
    e, w = z[:, :n] @ M.T, z[:, n:] * GAMMA
    F = f(x_nom + e, w, r) - f(np.broadcast_to(x_nom, e.shape), np.zeros_like(w), r)
    model = c + z @ l.T + np.einsum("mb,ibc,mc->mi", z, Q, z)
    assert np.all(np.abs(F - model) <= delta)
    # The quadratic part matters and the interval part is smaller: the model is not vacuous.
    quadratic = np.abs(np.einsum("mb,ibc,mc->mi", z, Q, z)).max(axis=0)
    assert np.all(delta[9:] < quadratic[9:])


def test_linear_part_is_invariant_in_the_psd_cone_but_not_in_sdsos(probe, tape, primitive):
    """One certificate step into the shape ODE, the linearisation's ellipsoid is invariant
    (sigma ~ 0 in the PSD cone); SDSOS cannot see it (the probe's finding, +10 1/s)."""
    n, d = drone.NUM_STATES, drone.NUM_DISTURBANCES
    P0 = probe.inlet_ellipsoid_shape(FRACTION)
    weights = np.ones(n)
    i = probe.CERTIFICATE_STRIDE
    times, P, A0, B0, _, _ = probe.shape_along(tape, primitive, GAMMA, P0, weights, i)
    L = np.linalg.cholesky(P[i])
    Pdot = sos.shape_rhs(P[i], A0[i], B0[i], GAMMA, weights)
    _, l, Q, _ = probe.taylor_models(tape, primitive.reference(times[i]), L, GAMMA)
    y = np.array([Variable(f"y{j}") for j in range(n)])
    v = np.array([Variable(f"v{j}") for j in range(d)])
    linear = probe.vdot_polynomial(y, v, l, 0.0 * Q, L, Pdot, 1.0)
    psd, _, size = probe.smallest_rate(y, v, linear, 1, "sos")
    sdsos, _, _ = probe.smallest_rate(y, v, linear, 1, "sdsos")
    assert size == 1 + n + d
    assert abs(psd) < 1e-5
    assert sdsos > 1.0
