"""The drone through one forest field (the paper's Fig. 1): the plan of a simple policy, its
funnels, the undisturbed and a disturbed rollout, and the depth images it decided on.

The policy is the *greedy depth-score policy*: the forest's vision network with all weights
zero, so each primitive's score is its fixed depth score alone (``learning.vision_policy``:
the mean depth of the primitive's column band) and the drone turns toward the deepest band.
It is planned with ``planner.plan(observe="nominal")`` over the scenario's funnel library;
the funnel-sequence cost counts the primitives before the first whose funnel may meet an
obstacle. Both rollouts follow that plan in Drake's ``Simulator``
(``planning.costs.cost_from_simulator``, RK3 at the twin's step, chained from primitive to
primitive) and stop at their first collision (``scenarios.forest.costs.step_hits``); the
disturbed one under a bang-bang signal at the corners of the scenario's box
(``scenario.disturbance_box``), switching every ``--switch-period``. It prints the decisions,
the primitives each cost completes and the rollout samples outside their funnels (none: the
funnels hold for every disturbance in the box).

    .venv/bin/python diagrams/quadrotor_forest.py --out out --seed 3

Writes ``OUT/quadrotor_forest.png`` and ``OUT/quadrotor_forest.html`` (the same flight as a
Meshcat page: the field, the funnels coloured by C, both rollouts, the camera's frustum at each
decision; self-contained, opens offline); ``--meshcat`` also serves it live.
``--funnels PATH`` draws a saved ``FunnelLibrary`` (e.g. a pipeline's ``OUT/funnel_library``)
instead of ``scenario.robot.funnel_library()`` (cached on disk; ~5 min on two cores the first
time).
"""

from __future__ import annotations

import argparse
import functools
from pathlib import Path

import numpy as np

from drake_funnels import cli


def build_parser() -> argparse.ArgumentParser:
    """The command line (standard library only: ``--help`` imports no Drake)."""
    parser = cli.argument_parser(__doc__)
    parser.add_argument("--out", type=Path, default=Path("out"), help="folder of the PNG")
    parser.add_argument("--seed", type=int, default=3, help="the field's seed")
    parser.add_argument(
        "--disturbance-seed", type=int, default=0, help="seed of the bang-bang signal"
    )
    parser.add_argument(
        "--switch-period", type=float, default=0.5, help="bang-bang switch period [s]"
    )
    parser.add_argument(
        "--depth-images", type=int, default=4, help="depth images of the first decisions"
    )
    parser.add_argument(
        "--funnels",
        type=Path,
        default=None,
        help="a saved FunnelLibrary folder (default: the scenario robot's, from the disk cache)",
    )
    parser.add_argument("--no-html", action="store_true", help="skip the Meshcat page")
    cli.add_meshcat_arguments(parser)
    return parser


def escapes(plan, funnels, times: np.ndarray, states: np.ndarray) -> int:
    """Samples of the world-frame rollout ``states`` (K', S+1, n) of the plan's first sequence
    that lie outside their primitive's funnel (local frame: minus the anchor)."""
    from drake_funnels.planning.rollout_model import pad_pose

    decisions, anchors = plan.decisions_4d()[0, 0, 0], plan.anchors_4d()[0, 0, 0]
    count = 0
    for m, world in enumerate(states):
        local = world - pad_pose(anchors[m], world.shape[-1])
        count += int((~funnels[plan.names[decisions[m]]].contains(times, local)).sum())
    return count


def main(argv=None) -> dict:
    """Returns ``{"png", "html": paths written (html None with --no-html), "decisions": the
    plan's primitive names, "completed": {"funnel": k of C, "undisturbed": k, "disturbed": k},
    "escapes": rollout samples outside their funnels}``."""
    args = build_parser().parse_args(argv)
    if args.depth_images < 1:
        raise ValueError(f"--depth-images must be >= 1, got {args.depth_images}")
    # after parsing: --help imports neither Drake nor matplotlib
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from drake_funnels.funnels.library import FunnelLibrary
    from drake_funnels.planning import planner
    from drake_funnels.planning.costs import cost_from_simulator
    from drake_funnels.rollouts import disturbances
    from drake_funnels.scenarios.forest import costs
    from drake_funnels.scenarios.forest.gym_env import plot_field
    from drake_funnels.scenarios.forest.scenario import ForestScenario

    scenario = ForestScenario()
    robot = scenario.robot
    library = robot.primitive_library()
    funnels = robot.funnel_library() if args.funnels is None else FunnelLibrary.load(args.funnels)
    batch = scenario.environments([args.seed])
    arch = scenario.policy_architecture
    theta = np.zeros((1, arch.num_parameters()))  # depth score only
    plan = planner.plan(functools.partial(arch.scores, theta), scenario, batch, library, funnels)
    K, T = plan.num_decisions, plan.duration
    funnel_k = int(scenario.funnel_sequence_cost(plan, batch, funnels).completed[0, 0])

    bound = scenario.disturbance_box.half_widths
    rng = np.random.default_rng(args.disturbance_seed)
    signals = {
        "undisturbed": disturbances.zero(1, bound.size, K * T),
        "disturbed": disturbances.bang_bang(1, bound, K * T, args.switch_period, rng),
    }
    fails = functools.partial(costs.step_hits, batch=batch)
    step = robot.TWIN_STEP
    times = step * np.arange(int(round(T / step)) + 1)
    completed = {"funnel": funnel_k}
    paths, outside = {}, 0
    print(f"simulating the plan in Drake's Simulator ({len(signals)} rollouts)", flush=True)
    for name, signal in signals.items():
        k, states = cost_from_simulator(
            plan, library, robot.closed_loop, signal, fails, 0, 0, step=step
        )
        completed[name] = k
        paths[name] = states.reshape(-1, states.shape[-1])
        outside += escapes(plan, funnels, times, states)

    decisions = [plan.names[j] for j in plan.decisions[0, 0] if j >= 0]
    shown = min(args.depth_images, K)
    poses = plan.anchors[0, 0, :shown]
    images = scenario.observe(batch, poses[:, None], 0.0)[:, 0]  # a static field: any t
    camera = scenario.camera
    images = images.reshape(shown, camera.height, camera.width)

    fig = Figure(figsize=(7.0, 10.0), layout="constrained")
    FigureCanvasAgg(fig)  # the Agg backend, without pyplot's global state
    grid = fig.add_gridspec(2, shown, height_ratios=[4.2, 1.0])
    ax = fig.add_subplot(grid[0, :])
    plot_field(ax, batch, 0, plan=plan, funnels=funnels, completed=funnel_k)
    styles = {"undisturbed": ("tab:blue", "-"), "disturbed": ("tab:purple", "--")}
    for name, path in paths.items():
        colour, ls = styles[name]
        label = f"{name} rollout ({completed[name]} primitives)"
        ax.plot(path[:, 0], path[:, 1], color=colour, ls=ls, lw=0.9, label=label, zorder=5)
    for m, pose in enumerate(poses):
        ax.annotate(
            str(m), pose[:2], textcoords="offset points", xytext=(-9, -3), fontsize=7, zorder=7
        )
    ax.legend(loc="upper left", fontsize=7, framealpha=0.9)
    ax.set_title(
        f"field {args.seed}: greedy depth-score policy (network weights 0), funnels clear for "
        f"{funnel_k} of {K} primitives\nfunnels grown by the disc's reach (orange; first "
        f"failing red), bang-bang |w| <= {bound[0]:g} m/s^2, {bound[3]:g} N m",
        fontsize=8,
    )
    for m in range(shown):
        sub = fig.add_subplot(grid[1, m])
        sub.imshow(images[m], cmap="gray", vmin=0.0, vmax=1.0)
        sub.set_title(f"decision {m}: {decisions[m]}", fontsize=7)
        sub.set_xticks([])
        sub.set_yticks([])
    args.out.mkdir(parents=True, exist_ok=True)
    png = args.out / "quadrotor_forest.png"
    fig.savefig(png, dpi=130)
    print(f"decisions (none after the first failing funnel counts): {' '.join(decisions)}")
    print(
        f"primitives completed: funnels {funnel_k}, undisturbed rollout "
        f"{completed['undisturbed']}, disturbed rollout {completed['disturbed']} (of {K})"
    )
    print(f"rollout samples outside their funnel: {outside}")
    print(f"wrote {png}")
    html = None
    if not args.no_html or args.meshcat:
        from drake_funnels.visualization import meshcat_scene, scenes
        from drake_funnels.visualization.episode import make_episode

        episode = make_episode(scenario, batch, plan, funnels, signals)
        meshcat = meshcat_scene.start_meshcat()
        html = args.out / "quadrotor_forest.html"
        page = scenes.write_episode_html(
            html, scenario, batch, episode, rollout="disturbed", meshcat=meshcat
        )
        print(f"wrote {html} ({page.bytes / 1e6:.1f} MB)")
        if args.meshcat:
            meshcat_scene.serve(meshcat, args.meshcat_seconds)
    return {
        "png": png,
        "html": html,
        "decisions": decisions,
        "completed": completed,
        "escapes": outside,
    }


if __name__ == "__main__":
    main()
