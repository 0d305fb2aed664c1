"""Builds each drone closed loop, simulates it with zero and with random piecewise-constant
bounded disturbances, and draws the seven x-y paths with their interval funnels (the paper's
Fig. 4b), and with funnels the same primitives in 3-D as a self-contained Meshcat page beside
the PNG (``--no-html`` skips it, ``--meshcat`` serves it live).

    python diagrams/quadrotor_primitives.py --out quadrotor_primitives.png
    python diagrams/quadrotor_primitives.py --funnels none     # paths only
    python diagrams/quadrotor_primitives.py --fraction 1 \
        --lateral-offsets -0.24 -0.16 -0.08 0 0.08 0.16 0.24   # the paper's whole box

``--funnels cached`` (default) draws ``drone.funnel_library()`` when it is in the disk cache
(``tools/drone_funnels.py`` computes it, ~6 min on two cores), else it says so up front and
draws the paths only; ``--funnels compute`` computes it, ``--funnels PATH`` loads a saved
library. The disturbed rollouts then use the funnels' own disturbance box
(``drone.FUNNEL_DISTURBANCE_FRACTION`` of the paper's, or ``--fraction``), so
every red path must stay inside its funnel; without funnels they use the paper's full box.
``--lateral-offsets`` replaces the primitives' lateral end offsets (the paper's whole box holds
for turns of at most 0.24 m, ``drone.WHOLE_BOX_PRIMITIVES``: ``tools/drone_funnels.py
--fraction 1 --lateral-offsets ...`` computes and caches that library).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from drake_funnels import cli


def random_disturbance(rng: np.random.Generator, duration: float, segments: int, bound):
    """Piecewise-constant disturbance, uniform in the box ``bound`` (6,), on ``segments``
    equal pieces of ``duration`` [s]."""
    # here, not at the top: --help imports no Drake
    from drake_funnels.robots import drone

    bound = np.asarray(bound, dtype=float)
    breaks = np.linspace(0.0, duration, segments + 1)
    values = rng.uniform(-1.0, 1.0, size=(bound.size, segments)) * bound[:, None]
    return drone.piecewise_constant_disturbance(breaks, values, bound)


def load_funnels(which: str, params=None, fraction=cli.DRONE_FUNNEL_DISTURBANCE_FRACTION):
    """The funnel library to draw, or None: for ``which="none"``, and for ``"cached"`` when
    the library of these ``params`` and disturbance ``fraction`` is not in the disk cache
    (see the module docstring)."""
    # here, not at the top: --help imports no Drake
    from drake_funnels.funnels.library import FunnelLibrary
    from drake_funnels.robots import drone

    settings = {"params": params, "disturbance_fraction": fraction}
    if which == "none":
        return None
    if which == "compute":
        return drone.funnel_library(progress=True, **settings)
    if which == "cached":
        return drone.funnel_library(**settings) if is_cached(params, fraction) else None
    return FunnelLibrary.load(which)


def is_cached(params=None, fraction=cli.DRONE_FUNNEL_DISTURBANCE_FRACTION) -> bool:
    """Whether ``drone.funnel_library(params=params, disturbance_fraction=fraction)`` is in the
    disk cache (a hash of the settings and the sources: no funnel is computed)."""
    # here, not at the top: --help imports no Drake
    from drake_funnels.robots import drone

    path = drone.library_cache_path(params=params, disturbance_fraction=fraction)
    return path is not None and (path / "library.json").exists()


def not_cached_message(fraction: float, lateral_offsets=None) -> str:
    """What ``--funnels cached`` says when the library is not cached: that the picture shows
    the paths only, and the commands that compute the funnels."""
    options = ""
    if fraction != cli.DRONE_FUNNEL_DISTURBANCE_FRACTION:
        options += f" --fraction {fraction:g}"
    if lateral_offsets is not None:
        options += " --lateral-offsets " + " ".join(f"{m:g}" for m in lateral_offsets)
    return (
        "the drone's funnel library for these settings is not cached: the picture shows the\n"
        "nominal and disturbed paths only, without funnels. To draw them, compute and cache the\n"
        "library first (~6 min on two cores, then it verifies the funnels) with\n"
        f"    python tools/drone_funnels.py{options}\n"
        "or rerun this with --funnels compute"
    )


def draw_funnel(ax, funnel, colour="tab:orange"):
    """The funnel's x-y box over every time step, as translucent rectangles."""
    # plotting only, imported when drawing: --help imports no matplotlib
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Rectangle

    rects = [
        Rectangle((a[0], a[1]), b[0] - a[0], b[1] - a[1])
        for a, b in zip(funnel.interval_lo, funnel.interval_hi, strict=True)
    ]
    ax.add_collection(PatchCollection(rects, facecolor=colour, edgecolor="none", alpha=0.3))


def build_parser() -> argparse.ArgumentParser:
    """The command line (standard library only: ``--help`` imports no Drake)."""
    parser = cli.argument_parser(__doc__)
    parser.add_argument("--out", default="quadrotor_primitives.png", help="PNG to write")
    parser.add_argument("--rollouts", type=int, default=3, help="disturbed rollouts per primitive")
    parser.add_argument("--segments", type=int, default=10, help="constant pieces per rollout")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random disturbances")
    parser.add_argument(
        "--funnels",
        default="cached",
        help="'cached' (the library in the disk cache, if there), 'compute', 'none' or the "
        "PATH of a saved library",
    )
    parser.add_argument(
        "--accuracy", type=float, default=1e-6, help="RK3 target accuracy (drone.simulate)"
    )
    parser.add_argument(
        "--fraction",
        type=float,
        default=cli.DRONE_FUNNEL_DISTURBANCE_FRACTION,
        help="disturbance box of the cached or computed funnels, as a fraction of the paper's "
        "(drone.FUNNEL_DISTURBANCE_FRACTION)",
    )
    cli.add_lateral_offsets_argument(parser)
    parser.add_argument(
        "--no-html", action="store_true", help="skip the Meshcat page (written with funnels)"
    )
    cli.add_meshcat_arguments(parser)
    return parser


def main(argv=None) -> dict:
    """Returns ``{"png": path written, "worst_position_deviation": (x, y, z) [m], "funnels":
    whether funnels were drawn, "escapes": samples outside their funnel}``."""
    args = build_parser().parse_args(argv)
    # plotting only, imported when drawing: --help imports no matplotlib
    import matplotlib

    matplotlib.use("Agg")
    # plotting only, imported when drawing: --help imports no matplotlib
    import matplotlib.pyplot as plt

    from drake_funnels.robots import drone  # after parsing: --help imports no Drake

    rng = np.random.default_rng(args.seed)
    params = cli.drone_params(args.lateral_offsets)
    library = drone.primitive_library(params)
    funnels = load_funnels(args.funnels, params, args.fraction)
    if funnels is None and args.funnels == "cached":
        print(not_cached_message(args.fraction, args.lateral_offsets), flush=True)
    bound = drone.DISTURBANCE_BOX.half_widths
    if funnels is not None:
        if sorted(funnels.names) != sorted(library.names):
            raise ValueError(
                f"the funnels are for primitives {funnels.names}, the diagram draws "
                f"{library.names}; pass the library's --lateral-offsets"
            )
        bound = funnels.disturbance.half_widths
    fig, ax = plt.subplots(figsize=(5, 6))
    worst = np.zeros(3)
    escapes = 0
    print(
        f"simulating {len(library)} primitives: the nominal and {args.rollouts} disturbed "
        "rollouts each (a few seconds per rollout)",
        flush=True,
    )
    paths = {}
    for primitive in library:
        paths[primitive.name] = []
        if funnels is not None:
            draw_funnel(ax, funnels[primitive.name])
        times = np.linspace(0.0, primitive.duration, 101)
        _, nominal = drone.simulate(primitive, times=times, accuracy=args.accuracy, params=params)
        ax.plot(nominal[:, 0], nominal[:, 1], color="tab:blue", lw=1.5)
        for _ in range(args.rollouts):
            w = random_disturbance(rng, primitive.duration, args.segments, bound)
            _, states = drone.simulate(
                primitive, w, times=times, accuracy=args.accuracy, params=params
            )
            if funnels is not None:
                escapes += int((~funnels[primitive.name].contains(times, states)).sum())
            ax.plot(states[:, 0], states[:, 1], color="tab:red", lw=0.6, alpha=0.7)
            paths[primitive.name].append(states)
            deviation = np.abs(states[:, 0:3] - primitive.nominal_state(times)[:, 0:3])
            worst = np.maximum(worst, deviation.max(axis=0))
        end = primitive.nominal_state(primitive.duration)
        ax.annotate(
            primitive.name,
            end[0:2],
            textcoords="offset points",
            xytext=(0, 5),
            ha="center",
            fontsize=7,
        )
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m] (forward)")
    ax.set_aspect("equal")
    title = "Drone primitives: nominal (blue), disturbed (red)"
    if funnels is not None:
        title += f",\ninterval funnels (orange) for |w| <= {bound[0]:g} m/s^2, {bound[3]:g} N m"
    ax.set_title(title, fontsize=9)
    ax.autoscale_view()
    fig.tight_layout()
    fig.savefig(args.out, dpi=150)
    print(f"wrote {args.out}; worst position deviation [m] (x, y, z): {np.round(worst, 4)}")
    if funnels is not None:
        print(f"samples outside their funnel: {escapes}")
    html = None
    if funnels is not None and (not args.no_html or args.meshcat):
        from drake_funnels.visualization import meshcat_scene
        from drake_funnels.visualization.library import write_library_html

        meshcat = meshcat_scene.start_meshcat()
        html = Path(args.out).with_suffix(".html")
        size, _ = write_library_html(html, library, funnels, paths=paths, meshcat=meshcat)
        print(f"wrote {html} ({size / 1e6:.1f} MB): the funnels in 3-D (x, y, z)")
        if args.meshcat:
            meshcat_scene.serve(meshcat, args.meshcat_seconds)
    return {
        "png": Path(args.out),
        "html": html,
        "worst_position_deviation": worst,
        "funnels": funnels is not None,
        "escapes": escapes,
    }


if __name__ == "__main__":
    main()
