"""Computes the car's funnel library, checks it composes, verifies every funnel, draws Fig. 4a.

    .venv/bin/python tools/car_funnels.py --method interval --out out/car_funnels
    .venv/bin/python tools/car_funnels.py --full          # the paper-size verification budget

For each primitive it prints the compute time, the outlet box half widths, the tightness per
dimension (funnel deviation bound / widest deviation reached by the verification, over the
whole horizon and at the worst time interval), escapes,
smallest margin and the lane fit ``dy + (L/2) sin(dth) + (W/2) cos(dth)`` [m] (the car's
footprint half extent across the road, from the funnel's lateral and heading deviation bounds;
it must stay below half a lane, 2 m). It saves the library and ``car_funnels.png`` (funnel boxes
around the nominals in the x-y plane) under ``--out``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from drake_funnels import cli
from drake_funnels.funnels.funnel import Funnel

if TYPE_CHECKING:
    from drake_funnels.funnels.verify import VerificationReport

#: Half of highway-env's lane width (4 m): the footprint's lateral half extent must fit in it.
HALF_LANE = 2.0


def lane_fit(funnel: Funnel, length: float | None = None, width: float | None = None):
    """Largest lateral half extent of the car's footprint about the nominal [m]:
    ``dy + (L/2) sin(dth) + (W/2) cos(dth)`` with dy, dth the funnel's largest lateral and
    heading deviation bounds (dth capped at pi/2, where the bound is largest); L, W default to
    highway-env's car (``systems.bicycle.HIGHWAY_ENV_LENGTH``, ``HIGHWAY_ENV_WIDTH``)."""
    # here, not at the top: --help imports no Drake
    from drake_funnels.systems.bicycle import HIGHWAY_ENV_LENGTH, HIGHWAY_ENV_WIDTH

    length = HIGHWAY_ENV_LENGTH if length is None else length
    width = HIGHWAY_ENV_WIDTH if width is None else width
    dev = funnel.deviation_bounds().max(axis=0)
    dy, dth = dev[1], min(dev[2], np.pi / 2)
    return float(dy + 0.5 * length * np.sin(dth) + 0.5 * width * np.cos(dth))


def compute_library(method: str, step: float | None):
    """The car's ``FunnelLibrary`` by ``method`` (``car.funnel_library``, cached)."""
    # here, not at the top: --help imports no Drake
    from drake_funnels.robots import car

    return car.funnel_library(method=method, step=step, progress=True)


def plot_library(funnels: dict[str, Funnel], primitives, path: Path) -> Path:
    """The paper's Fig. 4a: each funnel's interval boxes in the x-y plane as translucent
    rectangles, the nominal trajectories as blue lines (all primitives from the origin)."""
    # plotting only, imported when drawing: --help imports no matplotlib
    import matplotlib

    matplotlib.use("Agg")
    # plotting only, imported when drawing: --help imports no matplotlib
    import matplotlib.pyplot as plt
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Rectangle

    fig, ax = plt.subplots(figsize=(8, 4.5))
    colours = {"left": "tab:orange", "keep": "tab:green", "right": "tab:red"}
    for name, funnel in funnels.items():
        lo, hi = funnel.interval_lo, funnel.interval_hi
        rects = [
            Rectangle((a[0], a[1]), b[0] - a[0], b[1] - a[1]) for a, b in zip(lo, hi, strict=True)
        ]
        colour = colours.get(name, "tab:gray")
        ax.add_collection(PatchCollection(rects, facecolor=colour, edgecolor="none", alpha=0.08))
        t = np.linspace(0.0, funnel.duration, 201)
        nominal = primitives[name].nominal_state(t)
        ax.plot(nominal[:, 0], nominal[:, 1], color="tab:blue", lw=1.5)
        ax.plot([], [], color=colour, lw=6, alpha=0.4, label=f"funnel {name!r}")
    ax.set_xlabel("x [m] (along the road)")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title("Car funnel library (boxes over each time step; nominals in blue)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return path


def table(funnels: dict[str, Funnel], reports: dict[str, VerificationReport]) -> str:
    head = (
        f"{'primitive':<9} {'time[s]':>8} {'outlet half widths':>26} {'tightness x/y/th':>20} "
        f"{'at worst time':>20} {'rollouts':>9} {'escapes':>7} {'min margin':>10} "
        f"{'lane fit[m]':>11} {'Simulator':>9}"
    )
    lines = [head, "-" * len(head)]
    for name, funnel in funnels.items():
        rep = reports[name]
        hw = funnel.outlet.bounding_box()
        hw = 0.5 * (hw[1] - hw[0])
        t = funnel.metadata.get("compute_time_s", float("nan"))
        lines.append(
            f"{name:<9} {t:>8.1f} {np.array2string(hw, precision=3):>26} "
            f"{np.array2string(rep.tightness, precision=2):>20} "
            f"{np.array2string(rep.worst_time_tightness, precision=2):>20} {rep.total_rollouts:>9} "
            f"{rep.total_escapes:>7} {rep.smallest_margin.min():>+10.4f} "
            f"{lane_fit(funnel):>11.3f} {'agrees' if rep.confirmed else 'DIFFERS':>9}"
        )
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    """The command line (standard library only: ``--help`` imports no Drake)."""
    parser = cli.argument_parser(__doc__)
    parser.add_argument(
        "--method",
        choices=("interval", "sos"),
        default="interval",
        help="funnel method: rigorous interval boxes, or sums-of-squares ellipsoids",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("out/car_funnels"),
        help="folder of the library, the picture and the verification reports",
    )
    parser.add_argument(
        "--step", type=float, default=None, help="funnel time step [s] (default: the method's)"
    )
    parser.add_argument("--full", action="store_true", help="paper-size verification budget")
    parser.add_argument("--seed", type=int, default=0, help="seed of the verification")
    return parser


def main(argv=None) -> int:
    """Computes, verifies and saves the library (module docstring); returns the exit status
    (1 if a funnel failed)."""
    args = build_parser().parse_args(argv)
    # here, not at the top: --help imports no Drake
    from drake_funnels.funnels.verify import VerificationConfig, verify_funnel
    from drake_funnels.robots import car
    from drake_funnels.systems.symbolic_dynamics import ClosedLoopDynamics

    primitives = car.primitive_library()
    started = time.perf_counter()
    library = compute_library(args.method, args.step)
    print(f"computed the {args.method} library in {time.perf_counter() - started:.1f} s")
    library.check_composable()
    print(f"composable; disturbance box {library.disturbance.describe()}")
    funnels = {name: library[name] for name in primitives.names}

    config = VerificationConfig.full(args.seed) if args.full else VerificationConfig(seed=args.seed)
    reports = {}
    for name, funnel in funnels.items():
        primitive = primitives[name]
        dynamics = ClosedLoopDynamics.from_diagram(
            car.closed_loop(primitive, reference_as_input=True)
        )
        reports[name] = verify_funnel(
            funnel,
            primitive,
            dynamics,
            car.closed_loop(primitive),
            funnel.disturbance_bound,
            config,
        )
        print(reports[name].summary())
    print()
    print(table(funnels, reports))

    args.out.mkdir(parents=True, exist_ok=True)
    saved = library.save(args.out / "library")
    png = plot_library(funnels, primitives, args.out / "car_funnels.png")
    (args.out / "verification.txt").write_text(
        "\n\n".join(r.summary() for r in reports.values()) + "\n\n" + table(funnels, reports) + "\n"
    )
    print(f"saved {saved}, {png}")
    bad = [n for n in funnels if reports[n].total_escapes or lane_fit(funnels[n]) >= HALF_LANE]
    bad += [n for n in funnels if not reports[n].confirmed]
    if bad:
        print(
            f"FAILED: {sorted(set(bad))} (escapes, lane fit >= {HALF_LANE} m, or "
            "Simulator disagrees)"
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
