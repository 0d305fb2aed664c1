"""Builds each drone closed loop, simulates it with zero and with random piecewise-constant
bounded disturbances, and draws the seven x-y paths with their interval funnels (the paper's
Fig. 4b).

    python diagrams/quadrotor_primitives.py --out quadrotor_primitives.png
    python diagrams/quadrotor_primitives.py --funnels none     # paths only
    python diagrams/quadrotor_primitives.py --fraction 1 \
        --lateral-offsets -0.24 -0.16 -0.08 0 0.08 0.16 0.24   # the paper's whole box

``--funnels cached`` (default) draws ``drone.funnel_library()`` when it is in the disk cache
(``tools/drone_funnels.py`` computes it, ~6 min on two cores), ``--funnels compute`` computes it,
``--funnels PATH`` loads a saved library. The disturbed rollouts then use the funnels' own
disturbance box (``drone.FUNNEL_DISTURBANCE_FRACTION`` of the paper's, or ``--fraction``), so
every red path must stay inside its funnel; without funnels they use the paper's full box.
``--lateral-offsets`` replaces the primitives' lateral end offsets (the paper's whole box holds
for turns of at most 0.24 m, ``drone.WHOLE_BOX_PRIMITIVES``: ``tools/drone_funnels.py
--fraction 1 --lateral-offsets ...`` computes and caches that library).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from drake_funnels import drone
from drake_funnels.cli import add_lateral_offsets_argument, drone_params


def random_disturbance(
    rng: np.random.Generator, duration: float, segments: int, bound=drone.DISTURBANCE_BOUND
):
    """Piecewise-constant disturbance, uniform in ``bound`` (default the paper's box), on
    ``segments`` equal pieces."""
    bound = np.asarray(bound, dtype=float)
    breaks = np.linspace(0.0, duration, segments + 1)
    values = rng.uniform(-1.0, 1.0, size=(bound.size, segments)) * bound[:, None]
    return drone.piecewise_constant_disturbance(breaks, values, bound)


def load_funnels(which: str, params=None, fraction=drone.FUNNEL_DISTURBANCE_FRACTION):
    """The funnel library to draw, or None (see the module docstring); ``params`` and
    ``fraction`` select the cached or computed one."""
    from drake_funnels.funnels.library import FunnelLibrary

    settings = {"params": params, "disturbance_fraction": fraction}
    if which == "none":
        return None
    if which == "compute":
        return drone.funnel_library(progress=True, **settings)
    if which == "cached":
        path = drone.library_cache_path(**settings)
        return drone.funnel_library(**settings) if (path / "library.json").exists() else None
    return FunnelLibrary.load(which)


def draw_funnel(ax, funnel, colour="tab:orange"):
    """The funnel's x-y box over every time step, as translucent rectangles."""
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Rectangle

    rects = [
        Rectangle((a[0], a[1]), b[0] - a[0], b[1] - a[1])
        for a, b in zip(funnel.interval_lo, funnel.interval_hi, strict=True)
    ]
    ax.add_collection(PatchCollection(rects, facecolor=colour, edgecolor="none", alpha=0.3))


def main(argv=None) -> dict:
    """Returns ``{"png": path written, "worst_position_deviation": (x, y, z) [m]}``."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="quadrotor_primitives.png", help="PNG to write")
    parser.add_argument("--rollouts", type=int, default=3, help="disturbed rollouts per primitive")
    parser.add_argument("--segments", type=int, default=10, help="constant pieces per rollout")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--funnels", default="cached", help="'cached' (default), 'compute', 'none' or a PATH"
    )
    parser.add_argument(
        "--accuracy", type=float, default=1e-6, help="RK3 target accuracy (drone.simulate)"
    )
    parser.add_argument(
        "--fraction",
        type=float,
        default=drone.FUNNEL_DISTURBANCE_FRACTION,
        help="disturbance box of the cached or computed funnels, as a fraction of the paper's",
    )
    add_lateral_offsets_argument(parser)
    args = parser.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(args.seed)
    params = drone_params(args.lateral_offsets)
    library = drone.primitive_library(params)
    funnels = load_funnels(args.funnels, params, args.fraction)
    bound = drone.DISTURBANCE_BOUND
    if funnels is not None:
        if sorted(funnels.names) != sorted(library.names):
            raise ValueError(
                f"the funnels are for primitives {funnels.names}, the diagram draws "
                f"{library.names}; pass the library's --lateral-offsets"
            )
        bound = funnels[library.names[0]].disturbance_bound
    fig, ax = plt.subplots(figsize=(5, 6))
    worst = np.zeros(3)
    escapes = 0
    for primitive in library:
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
    return {
        "png": Path(args.out),
        "worst_position_deviation": worst,
        "funnels": funnels is not None,
        "escapes": escapes,
    }


if __name__ == "__main__":
    main()
