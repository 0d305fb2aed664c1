"""Benchmark: time per car interval funnel, against baselines run in the same process.

Baselines: the same rigorous method with prediction passes off, every step's tube grown one
step at a time (``lookahead=1``) and eight steps per evaluation (the default), and the wall
time of 1,000 batched twin rollouts of the same primitive (what a sampling-based estimate of
the same set would cost at the least). Also reports the tightness of each funnel against a
bang-bang search and the lane fit.

    python tools/bench_funnels.py [--repeats 3] [--out out/bench_funnels.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from drake_funnels import cli


def build_parser() -> argparse.ArgumentParser:
    """The command line (standard library only: ``--help`` imports no Drake)."""
    parser = cli.argument_parser(__doc__)
    parser.add_argument(
        "--repeats", type=int, default=3, help="timed runs of each funnel (the best is kept)"
    )
    parser.add_argument("--out", default="out/bench_funnels.json", help="JSON report to write")
    return parser


def main(argv=None):
    """Runs the benchmark (module docstring) and writes its rows to ``--out``."""
    args = build_parser().parse_args(argv)
    # here, not at the top: --help imports no Drake
    from drake_funnels.funnels import interval
    from drake_funnels.robots import car
    from drake_funnels.rollouts import disturbances
    from drake_funnels.rollouts.twin import simulate_batch

    library = car.funnel_library()
    primitives = car.primitive_library()
    problem = car.funnel_problem(primitives[0], inlet=library.inlet)
    dynamics = problem.dynamics()
    started = time.perf_counter()
    interval.interval_error_dynamics(problem)  # prepared once, shared by every primitive
    prepare_s = time.perf_counter() - started

    def funnel_time(primitive, config):
        best = np.inf
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            funnel = interval.compute_interval_funnel(problem.with_primitive(primitive), config)
            best = min(best, time.perf_counter() - t0)
        return best, funnel

    rows = []
    rng = np.random.default_rng(0)
    for primitive in primitives:
        fast, funnel = funnel_time(primitive, interval.IntervalFunnelConfig())
        slow, _ = funnel_time(
            primitive, interval.IntervalFunnelConfig(prediction_passes=0, lookahead=1)
        )
        grown, _ = funnel_time(primitive, interval.IntervalFunnelConfig(prediction_passes=0))
        signal = disturbances.bang_bang(1000, funnel.disturbance_bound, 2.0, 1 / 32, rng, 0.1)
        t0 = time.perf_counter()
        roll = simulate_batch(dynamics, primitive.reference, np.zeros((1000, 3)), signal, 2.0)
        twin_s = time.perf_counter() - t0
        reached = np.abs(roll.states - primitive.nominal_state(roll.times)).max(axis=(0, 1))
        bound = funnel.deviation_bounds().max(axis=0)
        rows.append(
            {
                "primitive": primitive.name,
                "funnel_s": fast,
                "per_step_tubes_s": slow,
                "grown_8_steps_at_a_time_s": grown,
                "twin_1000_rollouts_s": twin_s,
                "ratio_per_step_over_default": slow / fast,
                "ratio_grown_over_default": grown / fast,
                "ratio_funnel_over_twin_1000": fast / twin_s,
                "deviation_bound": bound.tolist(),
                "bang_bang_from_nominal_start": reached.tolist(),
                "lane_fit_m": float(bound[1] + 2.5 * np.sin(bound[2]) + np.cos(bound[2])),
                "guard_slack_min": funnel.metadata["guard_slack_min"],
            }
        )
    print(f"symbolic preparation (once per closed-loop structure): {prepare_s:.2f} s")
    print(
        f"{'primitive':9s} {'funnel[s]':>9s} {'per-step[s]':>11s} {'ratio':>6s} "
        f"{'grown-8[s]':>10s} {'ratio':>6s} {'twin1000[s]':>11s} {'lane fit':>8s}"
    )
    for r in rows:
        print(
            f"{r['primitive']:9s} {r['funnel_s']:9.2f} {r['per_step_tubes_s']:11.2f} "
            f"{r['ratio_per_step_over_default']:6.2f} {r['grown_8_steps_at_a_time_s']:10.2f} "
            f"{r['ratio_grown_over_default']:6.2f} {r['twin_1000_rollouts_s']:11.2f} "
            f"{r['lane_fit_m']:8.3f}"
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"prepare_s": prepare_s, "rows": rows}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
