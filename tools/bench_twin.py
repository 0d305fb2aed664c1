"""Times the batched numpy twin against Drake ``Simulator`` rollouts in the same process.

Timing: ``--twin-rollouts`` rollouts of one primitive (initial states uniform in a small box
around the nominal start, uniform random piecewise-constant disturbances in the car's box,
``car.funnel_problem(primitive).disturbance``, switching every 1/16 s) through the twin
(fixed-step RK3, 1/256 s, every step stored), against the first ``--sim-rollouts`` of the same
rollouts through Drake's ``Simulator`` on the closed-loop Diagram, (a) with the same fixed-step
RK3 1/256 s settings and (b) with the error-controlled default (RK3, accuracy 1e-6, max step
0.01 s). The Simulator reads the state every 1/16 s (at the disturbance switches); the
agreement of both with the twin at those samples is reported. Set-up (symbolic extraction,
lambdify, Diagram and Simulator construction) is timed separately and is not in the per-rollout
times.

Worst case: for every primitive, ``--twin-rollouts`` bang-bang disturbances (random switches
on the 1/16 s grid, plus the 8 constant corners of the box) through the twin, from the nominal
start and from the initial-state box; reported are max |y - y_nom| and the footprint lane use
``|dy| + (L/2) sin|dth| + (W/2) cos(dth)`` (L = 5 m, W = 2 m).

    .venv/bin/python tools/bench_twin.py --twin-rollouts 10000 --sim-rollouts 1000
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from drake_funnels import cli

if TYPE_CHECKING:
    from drake_funnels.robots import car
    from drake_funnels.rollouts.disturbances import PiecewiseConstantDisturbance

SWITCH_PERIOD = 1.0 / 16.0  # [s]; also the Simulator's sample period


def footprint_lane_use(dy, dth, length: float, width: float):
    return np.abs(dy) + 0.5 * length * np.sin(np.abs(dth)) + 0.5 * width * np.cos(dth)


def with_corners(signal: PiecewiseConstantDisturbance, bound) -> PiecewiseConstantDisturbance:
    """``signal`` plus the 8 constant corner signals on the same switch grid."""
    # Here, not at the top: --help imports no Drake.
    from drake_funnels.rollouts import disturbances
    from drake_funnels.rollouts.disturbances import PiecewiseConstantDisturbance

    corners = disturbances.constant_corners(bound, 1.0).values  # (8, 1, d)
    corners = np.repeat(corners, signal.values.shape[1], axis=1)
    return PiecewiseConstantDisturbance(signal.breaks, np.concatenate([signal.values, corners]))


def time_simulator(primitive, settings, x0, signal, sample_times) -> tuple[float, float, list]:
    """(set-up seconds, seconds per rollout, sampled states) for the first len(x0) rollouts."""
    # Here, not at the top: --help imports no Drake.
    from drake_funnels.robots import car
    from drake_funnels.rollouts.simulator import ClosedLoopSimulator

    start = time.perf_counter()
    sim = ClosedLoopSimulator(car.closed_loop(primitive), settings)
    setup = time.perf_counter() - start
    start = time.perf_counter()
    out = [sim.rollout(x0[i], signal, sample_times, index=i) for i in range(len(x0))]
    return setup, (time.perf_counter() - start) / len(x0), out


def worst_case(dynamics, primitive, x0, signal, params: car.CarParams) -> dict:
    """The largest deviations and lane use over the twin's rollouts from ``x0`` under
    ``signal`` ([m], [rad], [m])."""
    # Here, not at the top: --help imports no Drake.
    from drake_funnels.rollouts.twin import simulate_batch

    batch = simulate_batch(dynamics, primitive.reference, x0, signal, primitive.duration)
    nominal = primitive.nominal_state(batch.times)
    dy = batch.states[:, :, 1] - nominal[None, :, 1]
    dth = batch.states[:, :, 2] - nominal[None, :, 2]
    use = footprint_lane_use(dy, dth, params.bicycle.length, params.bicycle.width)
    return {
        "rollouts": int(len(x0)),
        "max_abs_dy": float(np.abs(dy).max()),
        "max_abs_dtheta": float(np.abs(dth).max()),
        "max_lane_use": float(use.max()),
    }


def build_parser() -> argparse.ArgumentParser:
    """The command line (standard library only: ``--help`` imports no Drake)."""
    parser = cli.argument_parser(__doc__)
    parser.add_argument("--primitive", default="left", help="primitive timed")
    parser.add_argument(
        "--twin-rollouts", type=int, default=10000, help="rollouts through the batched twin"
    )
    parser.add_argument(
        "--sim-rollouts",
        type=int,
        default=1000,
        help="the first this many of them also through Drake's Simulator",
    )
    parser.add_argument(
        "--x0-box",
        type=float,
        nargs=3,
        default=[0.2, 0.2, 0.05],
        metavar=("DX", "DY", "DTH"),
        help="half-widths of the initial-state box around the nominal start [m, m, rad]",
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of the initial states and disturbances"
    )
    parser.add_argument(
        "--out", type=Path, default=Path("out/bench_twin.json"), help="JSON report to write"
    )
    return parser


def main(argv: list[str] | None = None) -> dict:
    """Runs the benchmark (module docstring); returns the report written to ``--out``."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.twin_rollouts < 1 or not (1 <= args.sim_rollouts <= args.twin_rollouts):
        parser.error("need 1 <= --sim-rollouts <= --twin-rollouts")
    # Here, not at the top: --help imports no Drake.
    from drake_funnels.robots import car
    from drake_funnels.rollouts import disturbances
    from drake_funnels.rollouts.simulator import ERROR_CONTROLLED, IntegratorSettings
    from drake_funnels.rollouts.twin import DEFAULT_STEP, simulate_batch
    from drake_funnels.systems.symbolic_dynamics import ClosedLoopDynamics

    fixed_step = IntegratorSettings("runge_kutta3", DEFAULT_STEP)

    params = car.CarParams()
    library = car.primitive_library(params)
    primitive = library[args.primitive]
    bound = car.funnel_problem(primitive, params).disturbance.half_widths
    box = np.asarray(args.x0_box, dtype=float)
    rng = np.random.default_rng(args.seed)
    n, duration = args.twin_rollouts, primitive.duration
    x0 = primitive.nominal_state(0.0) + rng.uniform(-1.0, 1.0, (n, 3)) * box
    signal = disturbances.uniform_random(n, bound, duration, SWITCH_PERIOD, rng)

    # Twin: set-up (symbolic form + lambdify), then one warm batch.
    start = time.perf_counter()
    dynamics = ClosedLoopDynamics.from_diagram(car.closed_loop(primitive, params, True))
    dynamics.numpy_function()
    twin_setup = time.perf_counter() - start
    start = time.perf_counter()
    batch = simulate_batch(dynamics, primitive.reference, x0, signal, duration)
    twin_per = (time.perf_counter() - start) / n

    m = args.sim_rollouts
    stride = int(round(SWITCH_PERIOD / DEFAULT_STEP))
    sample_times = batch.times[::stride]
    results = {}
    for label, settings in (("fixed_step_rk3", fixed_step), ("error_controlled", ERROR_CONTROLLED)):
        setup, per, states = time_simulator(primitive, settings, x0[:m], signal, sample_times)
        diff = np.abs(np.stack(states) - batch.states[:m, ::stride]).max()
        results[label] = {
            "setup_s": setup,
            "per_rollout_s": per,
            "ratio_to_twin": per / twin_per,
            "max_abs_diff_to_twin": float(diff),
        }

    print(f"primitive {primitive.name!r}, {duration} s, RK3 step {DEFAULT_STEP} s")
    print(
        f"{'twin':<17}: {n:6d} rollouts, {twin_per * 1e6:10.1f} us/rollout "
        f"(set-up {twin_setup:.2f} s)"
    )
    for label, r in results.items():
        print(
            f"{label:<17}: {m:6d} rollouts, {r['per_rollout_s'] * 1e6:10.1f} us/rollout, "
            f"{r['ratio_to_twin']:7.1f} x twin, max |sim - twin| {r['max_abs_diff_to_twin']:.1e}"
        )

    worst = {}
    print(f"bang-bang worst case over {n} + 8 corner twin rollouts per primitive:")
    print(
        f"{'primitive':<10}{'start':<8}{'max|dy| [m]':>13}{'max|dth| [rad]':>16}"
        f"{'lane use [m]':>14}"
    )
    for p in library:
        dyn = (
            dynamics
            if p is primitive
            else ClosedLoopDynamics.from_diagram(car.closed_loop(p, params, True))
        )
        bb = with_corners(disturbances.bang_bang(n, bound, p.duration, SWITCH_PERIOD, rng), bound)
        start0 = np.tile(p.nominal_state(0.0), (bb.num_rollouts, 1))
        boxed = start0 + rng.uniform(-1.0, 1.0, start0.shape) * box
        worst[p.name] = {}
        for start_label, x0_bb in (("nominal", start0), ("box", boxed)):
            r = worst_case(dyn, p, x0_bb, bb, params)
            worst[p.name][start_label] = r
            print(
                f"{p.name:<10}{start_label:<8}{r['max_abs_dy']:>13.4f}"
                f"{r['max_abs_dtheta']:>16.4f}{r['max_lane_use']:>14.4f}"
            )

    report = {
        "primitive": primitive.name,
        "duration_s": duration,
        "step_s": DEFAULT_STEP,
        "switch_period_s": SWITCH_PERIOD,
        "disturbance_bound": bound.tolist(),
        "x0_box": box.tolist(),
        "seed": args.seed,
        "twin": {"rollouts": n, "setup_s": twin_setup, "per_rollout_s": twin_per},
        "simulator": {"rollouts": m, **results},
        "bang_bang_worst_case": worst,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
