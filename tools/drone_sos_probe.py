"""Probe: does the SOS method fit the drone? (Issue 7: "if it fits within a few minutes a funnel".)

The drone's SOS funnels are not implemented (``drone.funnel_library(method="sos")`` says so);
this measures why, on the pieces the method would be made of, at one primitive (``--primitive``,
default "x+0.0") under ``--fraction`` (default ``drone.FUNNEL_DISTURBANCE_FRACTION``) of the
paper's box, from the ellipsoid inscribed in the interval library's initial inlet
(``drone.initial_inlet``: ``{x : |D^-1 M (x - x_nom(0))| <= 1}``):

* **The polynomial.** SymPy cannot differentiate the quadrotor's expression trees, so each
  sample's expansion comes from second-order Taylor models (``arithmetic/taylor_model.py``) on
  the interval tape's graph (``IntervalTape``) over the sample's set ``e = sqrt(rho) L y``,
  ``w = diag(gamma) v``, ``(y, v)`` in [-1, 1]^18: ``F`` lies within ``delta`` of ``c + l z +
  z'Q z``; the interval part ``delta`` would enter the rate as ``2 sqrt(delta'|S/rho| delta)``
  ("remainder rate").
* **The SDP.** ``sigma - V'/rho - lambda(y) (1 - y'y) - sum_j mu_j (1 - v_j^2)`` in the PSD cone
  (``sos``) and in its scaled-diagonally-dominant inner approximation (``sdsos``), Drake's
  ``MathematicalProgram`` with Clarabel: at t = 0 with the quadratic terms (97 monomials), and
  one certificate step later (1/64 s) for the linear part alone (19 monomials), whose exact
  answer is ``sigma <= 0`` (the shape ODE makes the linearisation's ellipsoid invariant).
* **The shape.** The ellipsoidal-reachability ODE ``P' = A P + P A' + sum_j (pi_j P +
  gamma_j^2 b_j b_j' / pi_j)`` (``funnels.sos.integrate_shape``, W = I) along the primitive:
  its box half widths at the end over the interval funnel's (the cached library's, when there),
  for W = I and for the diagonal W found by coordinate descent on the largest end-box ratio
  over the linearisation's exact reachable box at the end (:func:`linear_reach_at_end`; the
  car's grid search over W would be 7^11 points here, and
  ``funnels.sos.linear_reachable_half_widths`` inverts the state-transition matrices, which
  for the drone's stiff attitude loop, e^(-80 t), are singular in floating point).

    python tools/drone_sos_probe.py [--primitive x+0.0] [--fraction 0.8] [--skip-psd]
"""

from __future__ import annotations

import argparse
import itertools
import math
import time

import numpy as np

from drake_funnels import cli
from drake_funnels.funnels.arithmetic import taylor_model as tm
from drake_funnels.funnels.arithmetic.interval_arithmetic import Interval

#: ``MathematicalProgram.NonnegativePolynomial`` of each cone.
CONES = {"sos": "kSos", "sdsos": "kSdsos"}
STEP = 1.0 / 256.0
CERTIFICATE_STRIDE = 4


def taylor_models(tape, r, M, gamma):
    """(c, l, Q, delta): ``F(M y, diag(gamma) v, r)`` within ``delta`` of ``c + l z + z'Q z``
    for every ``z = (y, v)`` in [-1, 1]^(n+d), by Taylor models on the tape's graph."""
    n, d = tape.n, tape.d
    p = n + d
    eps = np.finfo(float).eps

    def linear(coefficients, err):
        l = np.zeros(p)
        l[: len(coefficients)] = coefficients
        return tm.TaylorModel(0.0, l, None, -err, err, p, True)

    e_models = [linear(M[a], tm.round_up((n + 2) * eps * np.abs(M[a]).sum())) for a in range(n)]
    w_models = [linear(np.eye(p)[n + j] * gamma[j], 0.0) for j in range(d)]
    refs = [tm.TaylorModel.constant(Interval(float(v)), p) for v in r]
    zero = tm.TaylorModel(0.0, None, None, 0.0, 0.0, p, False)
    at_set = tape.taylor_models(e_models, w_models, refs)
    at_zero = tape.taylor_models([zero] * n, [zero] * d, refs)
    F = [at_set[o] + at_zero[o].scale(-1.0) for o in tape.outputs]
    c = np.array([float(u.c) for u in F])
    l = np.stack([np.zeros(p) if u.l is None else u.l for u in F])
    Q = np.stack([np.zeros((p, p)) if u.Q is None else u.Q for u in F])
    delta = np.array([max(-float(u.lo), float(u.hi), 0.0) for u in F])
    return c, l, Q, delta


def vdot_polynomial(y, v, l, Q, L, Pdot, rho):
    """V'/rho in (y, v): ``y'(-L^-1 P' L^-T) y + 2 y' M^-1 (l z + z'Q z)``, M = sqrt(rho) L."""
    # here, not at the top: --help imports no Drake or SciPy
    from pydrake.symbolic import Expression, Monomial, Polynomial, Variables

    n, d = len(y), len(v)
    Linv = np.linalg.inv(L)
    Minv = Linv / math.sqrt(rho)
    quad = -Linv @ Pdot @ Linv.T + 2.0 * Minv @ l[:, :n]
    bilinear = 2.0 * Minv @ l[:, n:]
    cubic = 2.0 * np.einsum("ia,abc->ibc", Minv, Q)
    zs = [Monomial(yi) for yi in y] + [Monomial(vj) for vj in v]
    terms: dict = {}
    for i, j in itertools.product(range(n), repeat=2):
        terms[zs[i] * zs[j]] = terms.get(zs[i] * zs[j], 0.0) + quad[i, j]
    for i, j in itertools.product(range(n), range(d)):
        terms[zs[i] * zs[n + j]] = terms.get(zs[i] * zs[n + j], 0.0) + bilinear[i, j]
    for i, b, c in zip(*np.nonzero(cubic), strict=True):
        m = zs[i] * zs[b] * zs[c]
        terms[m] = terms.get(m, 0.0) + cubic[i, b, c]
    poly = Polynomial({m: Expression(float(c)) for m, c in terms.items() if c != 0.0})
    poly.SetIndeterminates(Variables(np.concatenate([y, v])))
    return poly


def smallest_rate(y, v, vdot, basis_degree: int, cone: str) -> tuple[float, float, int]:
    """(sigma, solve seconds, basis size): the smallest sigma with
    ``sigma - vdot - lambda(y)(1 - y'y) - sum_j mu_j (1 - v_j^2)`` in ``cone``."""
    # here, not at the top: --help imports no Drake or SciPy
    from pydrake.solvers import ClarabelSolver, MathematicalProgram, SolverOptions
    from pydrake.symbolic import Monomial, MonomialBasis, Polynomial, Variables

    yv = Variables(np.concatenate([y, v]))
    prog = MathematicalProgram()
    prog.AddIndeterminates(y)
    prog.AddIndeterminates(v)
    sigma = prog.NewContinuousVariables(1, "sigma")[0]
    lam = prog.NewFreePolynomial(Variables(y), 2 * basis_degree - 2)
    mu = prog.NewContinuousVariables(len(v), "mu")
    prog.AddBoundingBoxConstraint(0.0, np.inf, mu)
    one = Polynomial(1.0)
    yy = Polynomial(sum(yi * yi for yi in y), yv)
    box = Polynomial(0.0)
    for j, vj in enumerate(v):
        box += Polynomial(mu[j]) * (one - Polynomial(vj * vj, yv))
    p = sigma * one - vdot - lam * (one - yy) - box
    p.SetIndeterminates(yv)
    basis = np.array(list(MonomialBasis(Variables(y), basis_degree)) + [Monomial(vj) for vj in v])
    prog.AddSosConstraint(p, basis, getattr(MathematicalProgram.NonnegativePolynomial, CONES[cone]))
    prog.AddLinearCost(sigma)
    started = time.perf_counter()
    result = ClarabelSolver().Solve(prog, None, SolverOptions())
    elapsed = time.perf_counter() - started
    value = float(result.GetSolution(sigma)) if result.is_success() else float("nan")
    return value, elapsed, len(basis)


def linear_reach_at_end(A_mid, B_mid, gamma, P0, h) -> np.ndarray:
    """Half widths (n,) of the exact reachable box at the end of e' = A_k e + B_k w (A, B at
    each step's middle; midpoint rule for the disturbance integral) from {e'P0^-1 e <= 1},
    by support functions, accumulating the transition to the end backwards (no inverses)."""
    # here, not at the top: --help imports no Drake
    from drake_funnels.funnels import sos

    phi, half = sos.expm_series(A_mid * h), sos.expm_series(A_mid * h / 2)
    back = np.eye(P0.shape[0])
    spread = np.zeros(P0.shape[0])
    for i in reversed(range(len(A_mid))):
        spread += h * np.abs(back @ half[i] @ B_mid[i]) @ gamma
        back = back @ phi[i]
    return np.sqrt(np.diag(back @ P0 @ back.T)) + spread


def search_weights(P0, A3, B3, gamma, target, rounds: int = 3) -> np.ndarray:
    """Log-weights (first fixed at 0) of a diagonal W minimising the largest ratio of the
    ellipsoid's box at the end to ``target``: coordinate descent on 7-point lines."""
    # here, not at the top: --help imports no Drake
    from drake_funnels.funnels import sos

    n = P0.shape[0]

    def objective(log_w):  # (K, n) -> (K,)
        P = sos.integrate_shape(P0, A3, B3, gamma, np.exp(log_w), STEP)[-1]
        return np.max(np.sqrt(np.diagonal(P, axis1=-2, axis2=-1)) / target, axis=-1)

    best, span = np.zeros(n), 4.0
    value = objective(best[None])[0]
    for _ in range(rounds):
        for j in range(1, n):
            line = np.repeat(best[None], 7, axis=0)
            line[:, j] += np.linspace(-span, span, 7)
            values = objective(line)
            if values.min() < value:
                value, best = float(values.min()), line[int(np.argmin(values))]
        span /= 3.0
    return best


def state_tape():
    """The drone's ``IntervalTape`` in state coordinates (the error itself, no change of
    variables)."""
    # here, not at the top: ``--help`` imports no Drake
    from drake_funnels.funnels.error_dynamics.tape import IntervalTape
    from drake_funnels.robots import drone

    problem = drone.funnel_problem(coordinates="state")
    return IntervalTape(problem.dynamics(), problem.nominal_map)


def jacobians(tape, primitive, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A (T, n, n), B (T, n, d): the error dynamics' Jacobians at e = w = 0 at times t."""
    n, d = tape.n, tape.d
    r = primitive.reference(t)
    zero = [np.zeros(len(t))] * (n + d)
    J = np.moveaxis(
        np.array(tape.jac_ew_point(*zero, *[r[:, j] for j in range(r.shape[1])])), -1, 0
    )
    return J[:, :, :n], J[:, :, n:]


def shape_along(tape, primitive, gamma, P0, weights, num_steps: int | None = None):
    """(times, P, A0, B0): the shape ODE from P0 on the grid of :data:`STEP` (the first
    ``num_steps`` steps, default the whole primitive) and the Jacobians at the grid times."""
    # here, not at the top: --help imports no Drake
    from drake_funnels.funnels import sos

    n, d = tape.n, tape.d
    total = int(round(primitive.duration / STEP))
    times = np.arange((total if num_steps is None else num_steps) + 1) * STEP
    t3 = np.stack([times[:-1], times[:-1] + STEP / 2, times[1:]], axis=1).ravel()
    A3, B3 = jacobians(tape, primitive, t3)
    k = len(times) - 1
    A3, B3 = A3.reshape(k, 3, n, n), B3.reshape(k, 3, n, d)
    P = sos.integrate_shape(P0, A3, B3, gamma, weights, STEP)
    A0, B0 = jacobians(tape, primitive, times)
    return times, P, A0, B0, A3, B3


def inlet_ellipsoid_shape(fraction: float) -> np.ndarray:
    """P0 of the ellipsoid ``{e : e'P0^-1 e <= 1}`` inscribed in ``drone.initial_inlet``."""
    # here, not at the top: --help imports no Drake
    from drake_funnels.robots import drone

    scaled = drone.inlet_shape() / drone.inlet_guess(fraction)[:, None]
    return np.linalg.inv(scaled.T @ scaled)


def build_parser() -> argparse.ArgumentParser:
    """The command line (standard library only: ``--help`` imports no Drake)."""
    parser = cli.argument_parser(__doc__)
    parser.add_argument("--primitive", default="x+0.0", help="the primitive's name")
    parser.add_argument(
        "--fraction",
        type=float,
        default=cli.DRONE_FUNNEL_DISTURBANCE_FRACTION,
        help="disturbance box as a fraction of the paper's (drone.FUNNEL_DISTURBANCE_FRACTION)",
    )
    parser.add_argument("--skip-psd", action="store_true", help="skip the ~7 min PSD solve")
    return parser


def main(argv=None) -> None:
    """Prints the measurements of the module docstring."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not (0 < args.fraction <= 1):
        parser.error(f"--fraction must lie in (0, 1], got {args.fraction}")
    # here, not at the top: --help imports no Drake or SciPy
    from pydrake.symbolic import Variable

    from drake_funnels.funnels import sos
    from drake_funnels.robots import drone

    library = drone.primitive_library()
    if args.primitive not in library.names:
        parser.error(f"unknown primitive {args.primitive!r}; available: {library.names}")
    primitive = library[args.primitive]
    gamma = args.fraction * drone.DISTURBANCE_BOX.half_widths
    n, d = drone.NUM_STATES, drone.NUM_DISTURBANCES

    tape = state_tape()
    P0 = inlet_ellipsoid_shape(args.fraction)
    weights = np.ones(n)
    times, P, A0, B0, A3, B3 = shape_along(tape, primitive, gamma, P0, weights)
    y = np.array([Variable(f"y{i}") for i in range(n)])
    v = np.array([Variable(f"v{j}") for j in range(d)])

    print(f"{args.primitive!r} at {args.fraction:g} of the paper's box, inlet ellipsoid rho = 1")
    for i in (0, CERTIFICATE_STRIDE):
        L = np.linalg.cholesky(P[i])
        Pdot = sos.shape_rhs(P[i], A0[i], B0[i], gamma, weights)
        c, l, Q, delta = taylor_models(tape, primitive.reference(times[i]), L, gamma)
        Minv = np.linalg.inv(L)
        bound = np.abs(c) + delta
        rate = 2.0 * math.sqrt(bound @ np.abs(Minv.T @ Minv) @ bound)
        print(f"t = {times[i]:.4f} s: Taylor-model remainder rate {rate:.3g} 1/s")
        linear = vdot_polynomial(y, v, l, 0.0 * Q, L, Pdot, 1.0)
        for cone in ("sos", "sdsos"):
            sigma, seconds, size = smallest_rate(y, v, linear, 1, cone)
            print(
                f"  linear part, {cone:5s}, {size} monomials: sigma {sigma:+.3g} 1/s, "
                f"{seconds:.2f} s"
            )
        if i == 0:
            full = vdot_polynomial(y, v, l, Q, L, Pdot, 1.0)
            for cone in ("sdsos",) if args.skip_psd else ("sdsos", "sos"):
                sigma, seconds, size = smallest_rate(y, v, full, 2, cone)
                print(
                    f"  second order, {cone:5s}, {size} monomials: sigma {sigma:+.3g} 1/s, "
                    f"{seconds:.1f} s"
                )

    def show(label, values):
        print(f"{label:48s}", np.array2string(values, precision=3, max_line_width=200))

    half = np.sqrt(np.diagonal(P, axis1=1, axis2=2))
    linear_reach = linear_reach_at_end(A3[:, 1], B3[:, 1], gamma, P0, STEP)
    log_w = search_weights(P0, A3, B3, gamma, linear_reach)
    searched = np.sqrt(np.diagonal(sos.integrate_shape(P0, A3, B3, gamma, np.exp(log_w), STEP)[-1]))
    show("ellipsoid box, end over start (W = I):", half[-1] / half[0])
    show("linear reach at the end [m, rad, m/s, rad/s]:", linear_reach)
    show("end box over the linear reach (W = I):", half[-1] / linear_reach)
    show("end box over the linear reach (W searched):", searched / linear_reach)
    path = drone.library_cache_path()
    if path is not None and (path / "library.json").exists():
        bounds = drone.funnel_library()[args.primitive].deviation_bounds()
        show("interval funnel's box, end over start:", bounds[-1] / bounds[0])
        show("end box over the interval funnel's (W = I):", half[-1] / bounds[-1])
        show("end box over the interval funnel's (W searched):", searched / bounds[-1])


if __name__ == "__main__":
    main()
