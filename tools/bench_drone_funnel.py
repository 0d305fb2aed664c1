"""Benchmark: time per drone interval funnel, against baselines run in the same process.

The funnel: ``--primitive`` (default "x+0.6", the sharpest turn; "all" for the seven) from
the library's first inlet guess (``drone.initial_inlet``: a parallelotope in the controller's
error coordinates, scaled with ``--fraction``), at
``--fraction`` (default ``drone.FUNNEL_DISTURBANCE_FRACTION``) of the paper's box, step
``--step`` (default ``drone.LIBRARY_STEP``). The baselines: 1,000
batched-twin rollouts of the same primitive under bang-bang disturbances (what a
sampling-based estimate of the same set would cost at the least) and, with
``--per-step-baseline``, the same funnel with its tubes grown one step per evaluation
(``IntervalFunnelConfig.lookahead=1``); with ``--frozen-baseline``, the same funnel with the
linearisation frozen at each step's midpoint (``time_varying=False``); with
``--remainder-lookahead L``, the same funnel with its Taylor-model remainder bounded L steps
per vectorised call (``IntervalFunnelConfig.remainder_lookahead``); with ``--box-baseline``,
the same funnel from the shaped inlet's axis-aligned bounding box (a box in state coordinates
instead of ``drone.inlet_shape``); with ``--numpy-remainder-baseline``, the same funnel with
the Taylor-model remainder in ``TaylorModel``'s numpy operations instead of the compiled
program (``tape.compiled_remainder = False`` on the problem's ``IntervalTape``); with
``--numpy-duals-baseline``, the same funnel with the tube bounds' interval derivatives in
numpy (``evaluate_nodes``) instead of ``funnels.arithmetic.dual_kernel``
(``tape.compiled_duals = False``); with ``--lookahead-baseline L``, the same funnel with its
tubes guessed L steps at a time (the drone's default is 32).
``--whole-box``: the primitives of ``drone.WHOLE_BOX_PRIMITIVES`` (default "x+0.24") at the
paper's whole box. Also prints the outlet's half widths over the inlet's (per row of the
inlet's M) and each state's widest box half width over the funnel.

    python tools/bench_drone_funnel.py [--primitive all] [--per-step-baseline] [--repeats 1]
    python tools/bench_drone_funnel.py --frozen-baseline --fraction 0.4 --step 0.001953125
    python tools/bench_drone_funnel.py --remainder-lookahead 8
    python tools/bench_drone_funnel.py --box-baseline --fraction 0.6
    python tools/bench_drone_funnel.py --fraction 0.4 --step 0.001953125   # the 1/512 s library
    python tools/bench_drone_funnel.py --whole-box
    python tools/bench_drone_funnel.py --numpy-remainder-baseline --lookahead-baseline 8
    python tools/bench_drone_funnel.py --numpy-duals-baseline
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
        "--primitive",
        default=None,
        help='a primitive\'s name, or "all" (default: "x+0.6", "x+0.24" with --whole-box)',
    )
    parser.add_argument(
        "--whole-box",
        action="store_true",
        help="drone.WHOLE_BOX_PRIMITIVES at the paper's whole box (--fraction defaults to 1)",
    )
    parser.add_argument(
        "--repeats", type=int, default=1, help="timed runs of each funnel (the best is kept)"
    )
    parser.add_argument(
        "--per-step-baseline",
        action="store_true",
        help="also time the funnel with its tubes grown one step per evaluation (lookahead=1)",
    )
    parser.add_argument(
        "--frozen-baseline",
        action="store_true",
        help="also time the funnel with the linearisation frozen over each step "
        "(time_varying=False) and compare the outlets",
    )
    parser.add_argument(
        "--box-baseline",
        action="store_true",
        help="also compute the funnel from the shaped inlet's bounding box (an axis-aligned "
        "inlet holding it) and compare the funnels' widest state boxes",
    )
    parser.add_argument(
        "--numpy-remainder-baseline",
        action="store_true",
        help="also time the funnel with the Taylor-model remainder in numpy (not compiled)",
    )
    parser.add_argument(
        "--numpy-duals-baseline",
        action="store_true",
        help="also time the funnel with the tube bounds' derivatives in numpy (not compiled)",
    )
    parser.add_argument(
        "--lookahead-baseline",
        type=int,
        default=None,
        help="also time the funnel with its tubes guessed this many steps at a time "
        "(default: not timed)",
    )
    parser.add_argument(
        "--remainder-lookahead",
        type=int,
        default=None,
        help="also time the funnel with the remainder bounded this many steps per vectorised "
        "call (IntervalFunnelConfig.remainder_lookahead) and compare the outlets "
        "(default: not timed)",
    )
    parser.add_argument(
        "--fraction",
        type=float,
        default=None,
        help="disturbance box as a fraction of the paper's (the inlet guess scales with it; "
        f"default: drone.FUNNEL_DISTURBANCE_FRACTION, {cli.DRONE_FUNNEL_DISTURBANCE_FRACTION:g}; "
        "1 with --whole-box)",
    )
    parser.add_argument(
        "--step",
        type=float,
        default=cli.DRONE_LIBRARY_STEP,
        help="funnel step [s] (drone.LIBRARY_STEP)",
    )
    parser.add_argument("--out", default="out/bench_drone_funnel.json", help="JSON report to write")
    return parser


def main(argv=None):
    """Runs the benchmark (module docstring) and writes its rows to ``--out``."""
    parser = build_parser()
    args = parser.parse_args(argv)
    # here, not at the top: --help imports no Drake
    from drake_funnels.funnels import interval
    from drake_funnels.funnels.interval import FunnelBlowUpError
    from drake_funnels.funnels.sets import Box
    from drake_funnels.robots import drone
    from drake_funnels.rollouts import disturbances
    from drake_funnels.rollouts.twin import simulate_batch
    from drake_funnels.systems.symbolic_dynamics import ClosedLoopDynamics

    if args.fraction is None:
        args.fraction = 1.0 if args.whole_box else drone.FUNNEL_DISTURBANCE_FRACTION
    if args.primitive is None:
        args.primitive = "x+0.24" if args.whole_box else "x+0.6"
    if args.repeats < 1:
        parser.error(f"--repeats must be at least 1, got {args.repeats}")
    if not 0 < args.fraction <= 1:
        parser.error(f"--fraction must lie in (0, 1], got {args.fraction}")
    if not args.step > 0:
        parser.error(f"--step must be positive, got {args.step}")
    if args.lookahead_baseline is not None and args.lookahead_baseline < 1:
        parser.error(f"--lookahead-baseline must be at least 1, got {args.lookahead_baseline}")
    if args.remainder_lookahead is not None and args.remainder_lookahead < 2:
        parser.error(f"--remainder-lookahead must be at least 2, got {args.remainder_lookahead}")
    params = drone.DroneParams(primitives=drone.WHOLE_BOX_PRIMITIVES) if args.whole_box else None
    library = drone.primitive_library(params)
    if args.primitive != "all" and args.primitive not in library.names:
        parser.error(f"--primitive must be one of {library.names} or 'all', got {args.primitive!r}")
    names = library.names if args.primitive == "all" else [args.primitive]

    problem = drone.funnel_problem(
        params=params, disturbance=drone.DISTURBANCE_BOX.scaled(args.fraction)
    )
    bound = problem.disturbance_bound
    shape = drone.inlet_shape()
    started = time.perf_counter()
    tape = interval.interval_error_dynamics(problem)  # built once for all seven primitives
    prepare_s = time.perf_counter() - started
    print(f"symbolic tape (once for all seven primitives): {prepare_s:.1f} s")

    def funnel_time(primitive, inlet, **config):
        best = np.inf
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            funnel = interval.compute_interval_funnel(
                problem.with_primitive(primitive).with_inlet(inlet),
                drone.interval_config(step=args.step, **config),
            )
            best = min(best, time.perf_counter() - t0)
        return best, funnel

    rows = []
    for name in names:
        primitive = library[name]
        inlet = drone.initial_inlet(disturbance_fraction=args.fraction, shape=shape)
        funnel_s, funnel = funnel_time(primitive, inlet)
        lo, hi = funnel.outlet.bounding_box()
        outlet_over_inlet = _over_inlet(funnel)
        widest = _widest_half_widths(funnel)

        dynamics = ClosedLoopDynamics.from_diagram(
            drone.closed_loop(primitive, reference_as_input=True)
        )
        rng = np.random.default_rng(0)
        signal = disturbances.bang_bang(1000, bound, primitive.duration, 0.02, rng, 0.5)
        x0 = np.tile(primitive.nominal_state(0.0), (1000, 1))
        t0 = time.perf_counter()
        simulate_batch(dynamics, primitive.reference, x0, signal, primitive.duration, 1 / 512)
        twin_s = time.perf_counter() - t0
        row = {
            "primitive": primitive.name,
            "disturbance_bound": bound.tolist(),
            "step": args.step,
            "prepare_s": prepare_s,
            "funnel_s": funnel_s,
            "tube_evaluations": funnel.metadata["tube_evaluations"],
            "twin_1000_rollouts_s": twin_s,
            "ratio_funnel_over_twin_1000": funnel_s / twin_s,
            "outlet_over_inlet": outlet_over_inlet.tolist(),
            "widest_half_widths": widest.tolist(),
        }
        line = (
            f"{primitive.name}: funnel {funnel_s:.1f} s, 1,000 twin rollouts {twin_s:.1f} s "
            f"(ratio {funnel_s / twin_s:.1f})"
        )
        baselines = []
        if args.per_step_baseline:
            baselines.append(("per_step", "tubes grown one step at a time", {"lookahead": 1}))
        if args.frozen_baseline:
            baselines.append(("frozen", "frozen linearisation", {"time_varying": False}))
        if args.remainder_lookahead is not None:
            label = f"remainder {args.remainder_lookahead} steps per call"
            config = {"remainder_lookahead": args.remainder_lookahead}
            baselines.append(("batched", label, config))
        if args.box_baseline:
            baselines.append(("box", "box inlet", {}))
        if args.numpy_remainder_baseline:
            baselines.append(("numpy", "numpy remainder", {}))
        if args.numpy_duals_baseline:
            baselines.append(("numpy_duals", "numpy tube derivatives", {}))
        if args.lookahead_baseline is not None:
            label = f"tubes {args.lookahead_baseline} steps at a time"
            baselines.append(("lookahead", label, {"lookahead": args.lookahead_baseline}))
        for key, label, config in baselines:
            other_inlet = Box(*inlet.bounding_box()) if key == "box" else inlet
            tape.compiled_remainder = key != "numpy"
            tape.compiled_duals = key != "numpy_duals"
            try:
                other_s, other = funnel_time(primitive, other_inlet, **config)
            except FunnelBlowUpError as error:
                row |= {f"{key}_error": str(error)}
                line += f"; {label}: blows up"
                continue
            finally:
                tape.compiled_remainder = tape.compiled_duals = True
            olo, ohi = other.outlet.bounding_box()
            wider = (ohi - olo) / (hi - lo)
            other_widest = _widest_half_widths(other)
            row |= {
                f"{key}_config": config,
                f"{key}_s": other_s,
                f"{key}_over_funnel_time": other_s / funnel_s,
                f"{key}_outlet_over_funnel": wider.tolist(),
                f"{key}_outlet_over_inlet": _over_inlet(other).tolist(),
                f"{key}_widest_half_widths": other_widest.tolist(),
            }
            line += (
                f"; {label} {other_s:.1f} s ({other_s / funnel_s:.2f}x the time, outlet "
                f"{wider.min():.3f}-{wider.max():.3f}x as wide, widest position boxes "
                f"{np.array2string(other_widest[:3] / widest[:3], precision=2)}x)"
            )
        print(line)
        print("  outlet / inlet half widths:", np.array2string(outlet_over_inlet, precision=2))
        print("  widest state half widths:", np.array2string(widest, precision=4))
        rows.append(row)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows if len(rows) > 1 else rows[0], indent=2))
    print(f"wrote {out}")


def _over_inlet(funnel) -> np.ndarray:
    """Outlet over inlet half widths, per row of the inlet's M (the outlet's shape)."""
    return (funnel.outlet.hi - funnel.outlet.lo) / (funnel.inlet.hi - funnel.inlet.lo)


def _widest_half_widths(funnel) -> np.ndarray:
    """Each state's widest box half width over the funnel (nominal motion within a step
    included)."""
    return 0.5 * (funnel.interval_hi - funnel.interval_lo).max(axis=0)


if __name__ == "__main__":
    main()
