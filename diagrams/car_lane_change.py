"""Builds, simulates and draws the car's lane-change closed loops.

For each primitive ("left", "keep", "right") the script builds the closed-loop Diagram
(kinematic bicycle + tracking controller + reference source, input port "w"), simulates it with
Drake's ``Simulator`` (fixed-step RK3, 1/256 s, the batched twin's settings) from the nominal
start under three disturbance families at ``car.DISTURBANCE_BOX`` -- zero, uniform random
piecewise constant and bang-bang -- and prints, per primitive and family:

- max |y - y_nom| [m] and max |theta - theta_nom| [rad];
- the footprint lane use ``|dy| + (L/2) sin|dth| + (W/2) cos(dth)`` [m] (L = 5 m, W = 2 m;
  dy, dth the deviations from the nominal): below the lane half-width 2 m, the footprint
  stays inside the nominal's lane corridor;
- max |zeta| [rad], the commanded (unclipped) steering, against the limit pi/3.

It writes the x-y paths (PNG), the closed loop's GraphViz picture (``.dot``, and ``.png``
where GraphViz's ``dot`` can render it) and, unless ``--no-html``, ``car_library.html``: the
three primitives with their funnels in 3-D (x, y [m] and the heading as height, 1 rad = 10 m;
the paper's Fig. 4a) and every simulated path, a self-contained Meshcat page; ``--meshcat``
also serves it live.

    .venv/bin/python diagrams/car_lane_change.py --out out/car_lane_change --num-random 5
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from drake_funnels import cli

if TYPE_CHECKING:
    from drake_funnels.robots import car

STEP = 1.0 / 256.0  # integrator step and sample period [s]
SWITCH_PERIOD = 1.0 / 16.0  # disturbance switch grid [s], on the step grid
LANE_LINES = (-6.0, -2.0, 2.0, 6.0)  # [m], lanes 4 m wide centred on y = -4, 0, 4
LANE_HALF_WIDTH = 2.0  # [m]
FAMILIES = ("zero", "random", "bang-bang")


def make_disturbances(num_random: int, duration: float, rng: np.random.Generator) -> dict:
    """The three families at ``car.DISTURBANCE_BOX`` over ``duration`` [s]: one zero signal
    and ``num_random`` uniform random and bang-bang ones."""
    # here, not at the top: --help imports no Drake
    from drake_funnels.robots import car
    from drake_funnels.rollouts import disturbances

    bound = car.DISTURBANCE_BOX.half_widths
    return {
        "zero": disturbances.zero(1, len(bound), duration),
        "random": disturbances.uniform_random(num_random, bound, duration, SWITCH_PERIOD, rng),
        "bang-bang": disturbances.bang_bang(num_random, bound, duration, SWITCH_PERIOD, rng),
    }


def steering(diagram, primitive, times: np.ndarray, states: np.ndarray) -> np.ndarray:
    """The controller's commanded steering zeta along a rollout (port "u", unclipped)."""
    controller = diagram.GetSubsystemByName("controller")
    context = controller.CreateDefaultContext()
    x_port = controller.GetInputPort("x")
    r_port = controller.GetInputPort("reference")
    u_port = controller.GetOutputPort("u")
    refs = primitive.reference(times)
    zeta = np.empty(len(times))
    for i, (x, r) in enumerate(zip(states, refs, strict=True)):
        x_port.FixValue(context, x)
        r_port.FixValue(context, r)
        zeta[i] = u_port.Eval(context)[1]
    return zeta


def footprint_lane_use(dy: np.ndarray, dth: np.ndarray, length: float, width: float):
    """Lateral reach of the footprint from the nominal centre line [m]."""
    return np.abs(dy) + 0.5 * length * np.sin(np.abs(dth)) + 0.5 * width * np.cos(dth)


def render_graphviz(dot_path: Path, png_path: Path) -> str:
    """Renders ``dot_path`` to ``png_path``; returns a note on what happened (never raises)."""
    dot = shutil.which("dot")
    try:
        if dot is not None:
            subprocess.run([dot, "-Tpng", str(dot_path), "-o", str(png_path)], check=True)
        else:
            import pydot  # needs GraphViz too; tried in case it finds a ``dot`` PATH lacks

            with warnings.catch_warnings():  # pyparsing deprecations inside pydot's parser
                warnings.simplefilter("ignore", DeprecationWarning)
                (graph,) = pydot.graph_from_dot_file(str(dot_path))
            graph.write_png(str(png_path))
        return f"rendered {png_path}"
    except Exception as e:  # noqa: BLE001 -- a missing GraphViz must not fail the demo
        return f"not rendered ({type(e).__name__}: {e}); the .dot is kept: {dot_path}"


def simulate(primitive, signals: dict, params: car.CarParams) -> tuple[dict, dict]:
    """Runs every signal of every family; returns (paths, summary rows keyed by family)."""
    # here, not at the top: --help imports no Drake
    from drake_funnels.robots import car
    from drake_funnels.rollouts.simulator import ClosedLoopSimulator, IntegratorSettings

    diagram = car.closed_loop(primitive, params)
    sim = ClosedLoopSimulator(diagram, IntegratorSettings("runge_kutta3", STEP))
    times = STEP * np.arange(int(round(primitive.duration / STEP)) + 1)
    nominal = primitive.nominal_state(times)
    b = params.bicycle
    paths, rows = {}, {}
    for family, signal in signals.items():
        runs, dy_max, dth_max, use_max, zeta_max = [], 0.0, 0.0, 0.0, 0.0
        for i in range(signal.num_rollouts):
            states = sim.rollout(nominal[0], signal, times, index=i)
            dy = states[:, 1] - nominal[:, 1]
            dth = states[:, 2] - nominal[:, 2]
            zeta = steering(diagram, primitive, times, states)
            dy_max = max(dy_max, float(np.abs(dy).max()))
            dth_max = max(dth_max, float(np.abs(dth).max()))
            use_max = max(use_max, float(footprint_lane_use(dy, dth, b.length, b.width).max()))
            zeta_max = max(zeta_max, float(np.abs(zeta).max()))
            runs.append(states)
        paths[family] = runs
        rows[family] = {
            "rollouts": signal.num_rollouts,
            "max_abs_dy": dy_max,
            "max_abs_dtheta": dth_max,
            "max_lane_use": use_max,
            "max_abs_steering": zeta_max,
        }
    return {"nominal": nominal, **paths}, rows


def plot_paths(all_paths: dict, path: Path) -> None:
    """The x-y paths of each primitive (one panel each) over the lane lines, as a PNG."""
    # plotting only, imported when drawing: --help imports no matplotlib
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    colors = {"zero": "k", "random": "tab:blue", "bang-bang": "tab:red"}
    fig = Figure(figsize=(8, 2.4 * len(all_paths)))
    FigureCanvasAgg(fig)  # the Agg backend, without pyplot's global state
    axes = fig.subplots(len(all_paths), 1, sharex=True, squeeze=False)[:, 0]
    for ax, (name, paths) in zip(axes, all_paths.items(), strict=True):
        for y in LANE_LINES:
            ax.axhline(y, color="0.6", lw=1.0, ls="-" if abs(y) > 4 else ":")
        for family in FAMILIES:
            for k, states in enumerate(paths[family]):
                ax.plot(
                    states[:, 0],
                    states[:, 1],
                    color=colors[family],
                    lw=0.6,
                    alpha=0.8,
                    label=family if k == 0 else None,
                )
        nominal = paths["nominal"]
        ax.plot(nominal[:, 0], nominal[:, 1], "k--", lw=1.5, label="nominal")
        ax.set_ylim(-7, 7)
        ax.set_ylabel("y [m]")
        ax.set_title(f'primitive "{name}"', fontsize=10)
    axes[0].legend(loc="upper left", fontsize=8, ncols=4)
    axes[-1].set_xlabel("x [m]")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def print_summary(rows: dict, limit: float) -> None:
    header = (
        f"{'primitive':<10}{'disturbance':<12}{'n':>4}{'max|dy| [m]':>13}"
        f"{'max|dth| [rad]':>16}{'lane use [m]':>14}{'max|zeta| [rad]':>17}{'limit':>8}"
    )
    print(header)
    print("-" * len(header))
    for (name, family), r in rows.items():
        print(
            f"{name:<10}{family:<12}{r['rollouts']:>4d}{r['max_abs_dy']:>13.4f}"
            f"{r['max_abs_dtheta']:>16.4f}{r['max_lane_use']:>14.4f}"
            f"{r['max_abs_steering']:>17.4f}{limit:>8.4f}"
        )
    print(f"lane use = |dy| + (L/2) sin|dth| + (W/2) cos(dth); lane half-width {LANE_HALF_WIDTH} m")


def build_parser() -> argparse.ArgumentParser:
    """The command line (standard library only: ``--help`` imports no Drake)."""
    parser = cli.argument_parser(__doc__)
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("out/car_lane_change"),
        help="folder of the paths' PNG and the closed loop's GraphViz picture",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the random disturbances")
    parser.add_argument(
        "--num-random", type=int, default=5, help="rollouts per random disturbance family"
    )
    parser.add_argument("--no-html", action="store_true", help="skip the Meshcat page")
    cli.add_meshcat_arguments(parser)
    return parser


def main(argv: list[str] | None = None) -> dict:
    """Returns ``{"rows": summary rows by (primitive, family), "paths_png", "dot", "html":
    paths written (html None with --no-html), "limit": the steering limit [rad]}``."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.num_random < 1:
        parser.error("--num-random must be >= 1")
    # here, not at the top: --help imports no Drake
    from drake_funnels.robots import car

    args.out.mkdir(parents=True, exist_ok=True)

    params = car.CarParams()
    library = car.primitive_library(params)
    rng = np.random.default_rng(args.seed)
    all_paths, rows = {}, {}
    for primitive in library:
        signals = make_disturbances(args.num_random, primitive.duration, rng)
        all_paths[primitive.name], per_family = simulate(primitive, signals, params)
        rows.update({(primitive.name, f): r for f, r in per_family.items()})

    limit = params.bicycle.max_steering
    print(f"disturbance box {car.DISTURBANCE_BOX.describe()}, Simulator RK3 fixed step {STEP} s")
    print_summary(rows, limit)

    paths_png = args.out / "car_lane_change_paths.png"
    plot_paths(all_paths, paths_png)
    diagram = car.closed_loop(library["left"], params)
    dot_path = args.out / "car_closed_loop.dot"
    dot_path.write_text(diagram.GetGraphvizString())
    note = render_graphviz(dot_path, args.out / "car_closed_loop.png")
    print(f"wrote {paths_png}")
    print(f"wrote {dot_path}")
    print(f"diagram picture: {note}")
    html = None
    if not args.no_html or args.meshcat:
        from drake_funnels.visualization import meshcat_scene
        from drake_funnels.visualization.library import write_library_html

        meshcat = meshcat_scene.start_meshcat()
        paths = {
            name: [s for family in FAMILIES for s in runs[family]]
            for name, runs in all_paths.items()
        }
        html = args.out / "car_library.html"
        size, _ = write_library_html(
            html, library, car.funnel_library(), paths=paths, z_scale=10.0, meshcat=meshcat
        )
        print(f"wrote {html} ({size / 1e6:.1f} MB)")
        if args.meshcat:
            meshcat_scene.serve(meshcat, args.meshcat_seconds)
    return {"rows": rows, "paths_png": paths_png, "dot": dot_path, "limit": limit, "html": html}


if __name__ == "__main__":
    main()
