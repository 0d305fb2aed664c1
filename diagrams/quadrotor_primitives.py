"""Builds each drone closed loop, simulates it with zero and with random piecewise-constant
bounded disturbances, and draws the seven x-y paths (the paper's Fig. 4b, without funnels).

    python diagrams/quadrotor_primitives.py --out quadrotor_primitives.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from drake_funnels import drone


def random_disturbance(rng: np.random.Generator, duration: float, segments: int):
    """Piecewise-constant disturbance, uniform in the paper's box, on ``segments`` equal pieces."""
    bound = drone.DISTURBANCE_BOUND
    breaks = np.linspace(0.0, duration, segments + 1)
    values = rng.uniform(-1.0, 1.0, size=(bound.size, segments)) * bound[:, None]
    return drone.piecewise_constant_disturbance(breaks, values)


def main(argv=None) -> dict:
    """Returns ``{"png": path written, "worst_position_deviation": (x, y, z) [m]}``."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="quadrotor_primitives.png", help="PNG to write")
    parser.add_argument("--rollouts", type=int, default=3, help="disturbed rollouts per primitive")
    parser.add_argument("--segments", type=int, default=10, help="constant pieces per rollout")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--accuracy", type=float, default=1e-6, help="RK3 target accuracy (drone.simulate)"
    )
    args = parser.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(args.seed)
    library = drone.primitive_library()
    fig, ax = plt.subplots(figsize=(5, 6))
    worst = np.zeros(3)
    for primitive in library:
        times = np.linspace(0.0, primitive.duration, 101)
        _, nominal = drone.simulate(primitive, times=times, accuracy=args.accuracy)
        ax.plot(nominal[:, 0], nominal[:, 1], color="tab:blue", lw=1.5)
        for _ in range(args.rollouts):
            w = random_disturbance(rng, primitive.duration, args.segments)
            _, states = drone.simulate(primitive, w, times=times, accuracy=args.accuracy)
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
    ax.set_title("Drone primitives: nominal (blue), disturbed (red)")
    fig.tight_layout()
    fig.savefig(args.out, dpi=150)
    print(f"wrote {args.out}; worst position deviation [m] (x, y, z): {np.round(worst, 4)}")
    return {"png": Path(args.out), "worst_position_deviation": worst}


if __name__ == "__main__":
    main()
