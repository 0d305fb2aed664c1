"""Computes the drone's funnel library, checks it composes, verifies every funnel, draws Fig. 4b.

    .venv/bin/python tools/drone_funnels.py --out out/drone_funnels
    .venv/bin/python tools/drone_funnels.py --fraction 0.1 --full   # paper-size verification
    .venv/bin/python tools/drone_funnels.py --fraction 1 \
        --lateral-offsets -0.24 -0.16 -0.08 0 0.08 0.16 0.24 --out out/drone_funnels_full_box

For each primitive it prints the compute time, the outlet box half widths (x, y, z), the
tightness per position dimension (funnel deviation bound / widest deviation the adversarial
verification reached; target <= 1.5) over the whole funnel and at the worst time (the same
ratio per funnel interval, maximised over time: the whole-funnel ratio is set by the inlet at
t = 0 when the funnel is widest there), rollouts, escapes and the smallest margin. It saves
the library, ``drone_funnels.png`` (the seven funnels' x-y boxes around the nominals),
``verification.txt`` (the reports) and ``verification.npz`` (per primitive and funnel
interval: the funnel's deviation bound, the widest deviation reached, their ratio; see
:func:`save_reach`) under ``--out``.

The funnels hold for the disturbance box ``drone.DISTURBANCE_BOX.scaled(fraction)``; the default
fraction is ``drone.FUNNEL_DISTURBANCE_FRACTION``, the largest at which the interval method
validates a composable library of the seven default primitives (docs/results.md, 'The drone's
disturbance fraction'). ``--lateral-offsets`` replaces the primitives' lateral end offsets
(``DronePrimitiveConfig.lateral_offsets``): gentler turns certify a larger box; the paper's
whole box (``--fraction 1``) holds for seven turns of at most 0.24 m per primitive
(``drone.WHOLE_BOX_PRIMITIVES``).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from drake_funnels import cli
from drake_funnels.funnels.funnel import Funnel

if TYPE_CHECKING:
    from drake_funnels.funnels.verify import VerificationReport

#: Target of the issue: funnel width over the widest adversarial deviation, per position axis.
TIGHTNESS_TARGET = 1.5


def plot_library(funnels: dict[str, Funnel], primitives, path: Path) -> Path:
    """The paper's Fig. 4b: each funnel's interval boxes in the x-y plane as translucent
    rectangles, the nominal trajectories as blue lines (all primitives from the origin)."""
    # plotting only, imported when drawing: --help imports no matplotlib
    import matplotlib

    matplotlib.use("Agg")
    # plotting only, imported when drawing: --help imports no matplotlib
    import matplotlib.pyplot as plt
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Rectangle

    fig, ax = plt.subplots(figsize=(5, 6))
    colours = plt.get_cmap("viridis")(np.linspace(0.1, 0.9, max(len(funnels), 1)))
    for colour, (name, funnel) in zip(colours, funnels.items(), strict=True):
        lo, hi = funnel.interval_lo, funnel.interval_hi
        rects = [
            Rectangle((a[0], a[1]), b[0] - a[0], b[1] - a[1]) for a, b in zip(lo, hi, strict=True)
        ]
        ax.add_collection(PatchCollection(rects, facecolor=colour, edgecolor="none", alpha=0.25))
        t = np.linspace(0.0, funnel.duration, 201)
        nominal = primitives[name].nominal_state(t)
        ax.plot(nominal[:, 0], nominal[:, 1], color="tab:blue", lw=0.8)
        ax.annotate(
            name,
            nominal[-1, 0:2],
            textcoords="offset points",
            xytext=(0, 4),
            ha="center",
            fontsize=7,
        )
    ax.set_xlabel("x [m] (lateral)")
    ax.set_ylabel("y [m] (forward)")
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_title("Drone funnel library (x-y boxes per time step)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return path


def table(funnels: dict[str, Funnel], reports: dict[str, VerificationReport]) -> str:
    head = (
        f"{'primitive':<9} {'time[s]':>8} {'outlet half widths x/y/z [m]':>30} "
        f"{'tightness x/y/z':>18} {'at worst time':>18} {'rollouts':>9} {'escapes':>7} "
        f"{'min margin':>10} {'Simulator':>9}"
    )
    lines = [head, "-" * len(head)]
    for name, funnel in funnels.items():
        rep = reports[name]
        lo, hi = funnel.outlet.bounding_box()
        hw = 0.5 * (hi - lo)[:3]
        t = funnel.metadata.get("compute_time_s", float("nan"))
        lines.append(
            f"{name:<9} {t:>8.1f} {np.array2string(hw, precision=4):>30} "
            f"{np.array2string(rep.tightness[:3], precision=2):>18} "
            f"{np.array2string(rep.worst_time_tightness[:3], precision=2):>18} "
            f"{rep.total_rollouts:>9} "
            f"{rep.total_escapes:>7} {rep.smallest_margin.min():>+10.5f} "
            f"{'agrees' if rep.confirmed else 'DIFFERS':>9}"
        )
    return "\n".join(lines)


def save_reach(reports: dict[str, VerificationReport], funnels: dict[str, Funnel], path: Path):
    """Writes, per primitive, the funnel's deviation bound and the widest deviation reached in
    each funnel interval, and their ratio (``<name>__bound``, ``<name>__reached``,
    ``<name>__tightness``, each (K, 12); ``<name>__times`` the intervals' start times [s]);
    reload with ``np.load``."""
    arrays = {}
    for name, rep in reports.items():
        arrays[f"{name}__bound"] = rep.interval_deviation_bound
        arrays[f"{name}__reached"] = rep.interval_deviation
        arrays[f"{name}__tightness"] = rep.tightness_over_time
        arrays[f"{name}__times"] = funnels[name].times[:-1]
    np.savez(path, **arrays)
    return path


def build_parser() -> argparse.ArgumentParser:
    """The command line (standard library only: ``--help`` imports no Drake)."""
    parser = cli.argument_parser(__doc__)
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("out/drone_funnels"),
        help="folder of the library, the picture and the verification reports",
    )
    parser.add_argument(
        "--fraction",
        type=float,
        default=cli.DRONE_FUNNEL_DISTURBANCE_FRACTION,
        help="disturbance box as a fraction of the paper's drone.DISTURBANCE_BOX (the default "
        "is drone.FUNNEL_DISTURBANCE_FRACTION)",
    )
    parser.add_argument(
        "--step",
        type=float,
        default=None,
        help="funnel time step [s] (default: drone.LIBRARY_STEP, 1/1024)",
    )
    parser.add_argument("--full", action="store_true", help="paper-size verification budget")
    parser.add_argument("--seed", type=int, default=0, help="seed of the verification")
    parser.add_argument(
        "--no-cache", action="store_true", help="recompute the library (and do not cache it)"
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=min(7, os.cpu_count() or 1),
        help="processes computing the seven funnels of an iteration (min(7, cores))",
    )
    parser.add_argument(
        "--twin-step",
        type=float,
        default=cli.DRONE_VERIFICATION_STEP,
        help="verifier's twin step [s] (drone.VERIFICATION_STEP, 1/1024: the attitude "
        "loop is stiff for RK3 at 1/256). The funnel's boxes cover every time in a step "
        "(drone.LIBRARY_STEP, 1/1024), nominal motion included; a twin step finer than that "
        "also samples inside each step",
    )
    cli.add_lateral_offsets_argument(parser)
    return parser


def main(argv=None) -> int:
    """Computes, verifies and saves the library (module docstring); returns the exit status
    (1 if a funnel failed)."""
    args = build_parser().parse_args(argv)
    # here, not at the top: --help imports no Drake
    from drake_funnels.funnels.verify import VerificationConfig, verify_funnel
    from drake_funnels.robots import drone
    from drake_funnels.systems.symbolic_dynamics import ClosedLoopDynamics

    params = cli.drone_params(args.lateral_offsets)
    primitives = drone.primitive_library(params)
    started = time.perf_counter()
    library = drone.funnel_library(
        params=params,
        step=args.step,
        disturbance_fraction=args.fraction,
        progress=True,
        cache_dir=False if args.no_cache else None,
        workers=args.workers,
    )
    print(
        f"computed the interval library in {time.perf_counter() - started:.1f} s "
        f"({library.metadata.get('iterations')} inlet iterations; disturbance box "
        f"{library.disturbance.describe()})"
    )
    library.check_composable()
    print(f"composability: all {len(library) ** 2} ordered pairs compose")

    # A 12-state inlet has 4096 corners: a random subset of them starts the rollouts.
    if args.full:
        config = dataclasses.replace(VerificationConfig.full(args.seed), max_corners=512)
    else:
        config = VerificationConfig(seed=args.seed, max_corners=64)
    config = dataclasses.replace(config, step=args.twin_step)
    reports = {}
    for primitive in primitives:
        funnel = library[primitive.name]
        dynamics = ClosedLoopDynamics.from_diagram(
            drone.closed_loop(primitive, params, reference_as_input=True)
        )
        reports[primitive.name] = verify_funnel(
            funnel,
            primitive,
            dynamics,
            drone.closed_loop(primitive, params),
            funnel.disturbance_bound,
            config,
        )
        print(reports[primitive.name].summary(), flush=True)
    funnels = {name: library[name] for name in primitives.names}
    print()
    print(table(funnels, reports))

    args.out.mkdir(parents=True, exist_ok=True)
    saved = library.save(args.out / "library")
    png = plot_library(funnels, primitives, args.out / "drone_funnels.png")
    (args.out / "verification.txt").write_text(
        "\n\n".join(r.summary() for r in reports.values()) + "\n\n" + table(funnels, reports) + "\n"
    )
    arrays = save_reach(reports, funnels, args.out / "verification.npz")
    print(f"saved {saved}, {png}, {arrays}")
    bad = [n for n in funnels if reports[n].total_escapes or not reports[n].confirmed]
    loose = [n for n in funnels if np.any(reports[n].tightness[:3] > TIGHTNESS_TARGET)]
    if loose:
        print(f"tightness above {TIGHTNESS_TARGET} (x/y/z) for {loose}")
    loose = [n for n in funnels if np.any(reports[n].worst_time_tightness[:3] > TIGHTNESS_TARGET)]
    if loose:
        print(f"tightness at the worst time above {TIGHTNESS_TARGET} (x/y/z) for {loose}")
    if bad:
        print(f"FAILED: {sorted(bad)} (escapes, or Simulator disagrees with the twin)")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
