"""How tight is the drone's linearisation remainder? Enclosures against sampled values.

    .venv/bin/python tools/drone_remainder.py                      # full box, "x+0.6"
    .venv/bin/python tools/drone_remainder.py --fraction 0.1 --primitive x+0.0
    .venv/bin/python tools/drone_remainder.py --bang-bang          # the closed loop itself

On the reachable set of the closed loop's linearisation along the primitive (a zonotope, the
set the funnel method bounds the remainder on; two passes, the second from the first's
outlet box), at a few steps, for the angular-acceleration rows (tape coordinates):

* ``sampled``: the largest ``|F(z, rho) - AB z|`` at 4,000 support points of the set (each the
  maximiser of a random direction) with disturbance corners: a lower bound of the truth;
* ``taylor``: the rigorous second-order Taylor-model enclosure (``IntervalTape.remainder_model``);
* ``hessian``: the rigorous interval-Hessian form (quadratic in shape coordinates, Hessian
  over the set's box), which the Taylor models are intersected with;
* ``point``: the point Hessian's quadratic boxed in shape coordinates, no third-order term:
  not rigorous, the best any method that boxes the remainder every step can do.

``--bang-bang`` prints how far the closed loop itself gets: the largest deviation from the
nominal per state over 8,000 batched-twin rollouts from the nominal start under random
bang-bang disturbances at the box's corners (switching periods 10-100 ms).

``--propagate`` runs that best case as a funnel: the zonotope of the linearisation plus, each
step, the boxed point-Hessian quadratic as a further disturbance (not rigorous), from a tiny
inlet, and prints every 64 steps the remainder over the disturbance (largest row) and the
angular-rate half widths, or the step where it diverges. ``--wp``/``--wr`` set the gains.
"""

from __future__ import annotations

import argparse

import numpy as np

from drake_funnels import cli
from drake_funnels.funnels.arithmetic.interval_arithmetic import Interval


def linear_reachable_sets(tape, primitive, gamma, h, steps, inlet):
    """Generators (tape coordinates) of the linearisation's reachable set at ``steps`` from
    ``inlet`` (a Parallelotope, e.g. ``drone.initial_inlet()``)."""
    # here, not at the top: --help imports no Drake or SciPy
    from scipy.linalg import expm

    n, d, k = tape.n, tape.d, tape.k
    mid = (np.arange(round(primitive.duration / h)) + 0.5) * h
    ref = primitive.reference(mid)[:, :k]
    J = np.array(tape.jac_ew_point(*[np.zeros(len(mid))] * (n + d), *ref.T))
    J = np.moveaxis(J.reshape(n, n + d, len(mid)), -1, 0)
    Minv = np.linalg.inv(inlet.M)
    G = tape.P @ Minv @ np.diag(0.5 * (inlet.hi - inlet.lo))
    X = np.linalg.inv(tape.P)
    sets = {}
    for rep in range(2):
        for i in range(len(mid)):
            A, B = J[i][:, :n], J[i][:, n:]
            G = np.hstack([expm(A * h) @ G, h * expm(A * h / 2) @ B * gamma[None, :]])
            if rep == 1 and i in steps:
                sets[i] = G.copy()
        # The outlet's box in the inlet's coordinates M x is the next inlet.
        G = tape.P @ Minv @ np.diag(np.abs(inlet.M @ X @ G).sum(axis=1))
    return sets, J, ref


def propagate_best_case(tape, primitive, gamma, h, params):
    """The boxed point-Hessian propagation of ``--propagate`` (see the module docstring)."""
    # here, not at the top: --help imports no Drake or SciPy
    from scipy.linalg import expm

    from drake_funnels.funnels import interval as iv
    from drake_funnels.robots import drone

    n, d, k = tape.n, tape.d, tape.k
    W = Interval(-gamma, gamma)
    mid = (np.arange(round(primitive.duration / h)) + 0.5) * h
    ref = primitive.reference(mid)[:, :k]
    zero = [Interval(np.zeros(len(mid)))] * (n + d)
    J = np.array(tape.jac_ew_point(*[np.zeros(len(mid))] * (n + d), *ref.T))
    J = np.moveaxis(J.reshape(n, n + d, len(mid)), -1, 0)
    H_lo, H_hi = tape.hessian_bounds(*zero, *ref.T)
    H = np.moveaxis(0.5 * (H_lo + H_hi), -1, 0)
    X = np.linalg.inv(tape.P)
    c = np.zeros(n)
    inlet = drone.initial_inlet(params)  # a tiny inlet: 1 % of the library's first guess
    G = tape.P @ np.linalg.inv(inlet.M) @ np.diag(0.005 * (inlet.hi - inlet.lo))
    for i in range(len(mid)):
        A, B = J[i][:, :n], J[i][:, n:]
        shape = iv.shape_coordinates(c, G, np.zeros(n), W, n)
        quad = iv.quadratic_in_shape_coordinates(H[i], H[i], shape)
        ratio = np.max(quad.rad / np.maximum(np.abs(B) @ gamma, 1e-12))
        Phi, Phi_half = expm(A * h), expm(A * h / 2)
        c = Phi @ c + h * Phi_half @ quad.mid
        G = np.hstack([Phi @ G, h * Phi_half @ B * gamma[None, :], h * Phi_half * quad.rad])
        rates = np.abs(X @ G).sum(axis=1)[9:]
        if not np.all(np.isfinite(rates)) or rates.max() > 100.0:
            print(f"diverged at step {i} (rpy' half widths > 100 rad/s)")
            return
        if i % 64 == 0 or i == len(mid) - 1:
            print(f"step {i:4d}: remainder / disturbance {ratio:6.3f}, rpy' half widths {rates}")


def bang_bang_worst_case(params, primitive, gamma, step) -> np.ndarray:
    """Largest |x - x_nom| per state over batched-twin rollouts (see the module docstring)."""
    # here, not at the top: --help imports no Drake
    from drake_funnels.robots import drone
    from drake_funnels.rollouts import disturbances
    from drake_funnels.rollouts.twin import simulate_batch
    from drake_funnels.systems.symbolic_dynamics import ClosedLoopDynamics

    dynamics = ClosedLoopDynamics.from_diagram(
        drone.closed_loop(primitive, params, reference_as_input=True)
    )
    num = 2000
    x0 = np.tile(primitive.nominal_state(0.0), (num, 1))
    worst = np.zeros(len(x0[0]))
    for seed, period in enumerate((0.01, 0.02, 0.05, 0.1)):
        rng = np.random.default_rng(seed)
        signal = disturbances.bang_bang(num, gamma, primitive.duration, period, rng, 0.5)
        out = simulate_batch(dynamics, primitive.reference, x0, signal, primitive.duration, step)
        nominal = np.array([primitive.nominal_state(t) for t in out.times])
        worst = np.maximum(worst, np.abs(out.states - nominal[None]).max(axis=(0, 1)))
    return worst


def build_parser() -> argparse.ArgumentParser:
    """The command line (standard library only: ``--help`` imports no Drake)."""
    parser = cli.argument_parser(__doc__)
    parser.add_argument(
        "--fraction",
        type=float,
        default=1.0,
        help="disturbance box as a fraction of the paper's (drone.DISTURBANCE_BOX)",
    )
    parser.add_argument("--primitive", default="x+0.6", help="the primitive's name")
    parser.add_argument(
        "--step",
        type=float,
        default=cli.DRONE_LIBRARY_STEP,
        help="time step [s] of the sets, the propagation and the twin (drone.LIBRARY_STEP)",
    )
    parser.add_argument(
        "--propagate", action="store_true", help="run the best case as a funnel (module doc)"
    )
    parser.add_argument(
        "--bang-bang",
        action="store_true",
        help="print how far the closed loop itself gets under bang-bang disturbances",
    )
    parser.add_argument(
        "--wp",
        type=float,
        default=None,
        help="position loop frequency [rad/s] (default: MellingerGains().position_frequency)",
    )
    parser.add_argument(
        "--wr",
        type=float,
        default=None,
        help="attitude loop frequency [rad/s] (default: MellingerGains().attitude_frequency)",
    )
    return parser


def main(argv=None) -> None:
    """Prints the enclosures, or with ``--bang-bang`` / ``--propagate`` those reports."""
    args = build_parser().parse_args(argv)
    # here, not at the top: ``--help`` imports no Drake
    from drake_funnels.funnels import interval as iv
    from drake_funnels.funnels.error_dynamics.tape import IntervalTape
    from drake_funnels.robots import drone
    from drake_funnels.systems.mellinger import MellingerGains

    gains = MellingerGains()
    wp = gains.position_frequency if args.wp is None else args.wp
    wr = gains.attitude_frequency if args.wr is None else args.wr
    params = drone.DroneParams(gains=MellingerGains(position_frequency=wp, attitude_frequency=wr))
    problem = drone.funnel_problem(params=params, coordinates="diagonal")
    tape = IntervalTape(problem.dynamics(), problem.nominal_map, problem.coordinates)
    primitive = drone.primitive_library(params)[args.primitive]
    n, d, k = tape.n, tape.d, tape.k
    gamma = args.fraction * drone.DISTURBANCE_BOX.half_widths
    if args.bang_bang:
        worst = bang_bang_worst_case(params, primitive, gamma, args.step)
        print(f"{primitive.name}, {args.fraction:g} of the box: largest |x - x_nom| over 8,000")
        print("bang-bang rollouts (p [m], rpy [rad], p' [m/s], rpy' [rad/s]):")
        print(np.array2string(worst, precision=4))
        return
    if args.propagate:
        np.set_printoptions(precision=3)
        return propagate_best_case(tape, primitive, gamma, args.step, params)
    W = Interval(-gamma, gamma)
    num = round(primitive.duration / args.step)
    steps = [num // 8, num // 4, num // 2, num - 1]
    inlet = drone.initial_inlet(params, args.fraction)
    sets, J, ref = linear_reachable_sets(tape, primitive, gamma, args.step, steps, inlet)
    rng = np.random.default_rng(0)
    print(f"{primitive.name}, {args.fraction:g} of the disturbance box, rows rpy'' (tape coords)")
    print(f"{'step':>5} {'sampled':>24} {'taylor':>24} {'hessian':>24} {'point':>24}")
    for i, G in sets.items():
        AB = J[i]
        S = 4000
        lam, V = np.linalg.eigh(G @ G.T)
        directions = (V / np.sqrt(np.maximum(lam, 1e-30))) @ rng.standard_normal((n, S))
        y = G @ np.sign(G.T @ directions)
        w = rng.choice([-1.0, 1.0], size=(d, S)) * gamma[:, None]
        r_cols = [np.full(S, ref[i, j]) for j in range(k)]

        def value(e, w, r_cols=r_cols):
            out = tape.evaluate([Interval(v) for v in e], [Interval(v) for v in w], r_cols, False)
            return tape.P @ np.array([0.5 * (o.v.lo + o.v.hi) for o in out])

        F = value(y, w) - value(np.zeros((n, S)), np.zeros((d, S)))
        sampled = np.abs(F - AB @ np.vstack([y, w])).max(axis=1)
        shape = iv.shape_coordinates(np.zeros(n), G, np.zeros(n), W, n)
        R = Interval(ref[i : i + 1], ref[i : i + 1])
        taylor = tape.remainder_model(R)(0, shape, AB).mag
        box = np.abs(G).sum(axis=1)
        tape.clear_cache()
        H_lo, H_hi = tape.hessian_bounds(
            *[Interval(-box[j : j + 1], box[j : j + 1]) for j in range(n)],
            *[Interval(-gamma[j : j + 1], gamma[j : j + 1]) for j in range(d)],
            *[np.array([ref[i, j]]) for j in range(k)],
        )
        H_lo, H_hi = H_lo[..., 0], H_hi[..., 0]
        hessian = iv.quadratic_in_shape_coordinates(H_lo, H_hi, shape).mag
        Hc = 0.5 * (H_lo + H_hi)
        point = iv.quadratic_in_shape_coordinates(Hc, Hc, shape).mag

        def fmt(v):
            return " ".join(f"{x:7.4f}" for x in v[9:12])

        print(f"{i:5d} {fmt(sampled)} {fmt(taylor)} {fmt(hessian)} {fmt(point)}")


if __name__ == "__main__":
    main()
