"""One highway episode to watch: the posterior of a pipeline run (its most likely policy) in a
test environment, its funnels coloured by the funnel-sequence cost C (green: the primitive
counts as safe, red: C counts it failed), the nominal path and rollouts in Drake's
``Simulator`` without disturbance and under a uniform random one in the funnels' box.

    .venv/bin/python diagrams/highway_episode.py --run out/demo --out out/highway_episode
    .venv/bin/python diagrams/highway_episode.py --run out/demo --failure --screenshot
    .venv/bin/python diagrams/highway_episode.py --run out/demo --meshcat

Writes ``OUT/highway_episode.html`` (Meshcat's self-contained page: open it in any browser,
offline; the slider plays the recording), ``OUT/highway_episode.gif`` (the same episode in
matplotlib), and with ``--screenshot`` ``OUT/highway_episode.png`` (a top view of the page's
last frame in headless Chromium). ``--run`` is a pipeline folder (``make demo`` writes
``out/demo``); its environments are the run's test seeds, never those of its bound.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from drake_funnels import cli


def build_parser() -> argparse.ArgumentParser:
    """The command line (standard library only: ``--help`` imports no Drake)."""
    parser = cli.argument_parser(__doc__)
    parser.add_argument(
        "--run", type=Path, default=Path("out/demo"), help="a highway pipeline's output folder"
    )
    parser.add_argument(
        "--variant", default="funnels", help="the run's variant: 'funnels' or 'nominal'"
    )
    parser.add_argument(
        "--out", type=Path, default=Path("out/highway_episode"), help="folder of the files"
    )
    parser.add_argument(
        "--failure",
        action="store_true",
        help="show the first test environment where C counts a failure, not the first test "
        "environment",
    )
    parser.add_argument(
        "--screenshot", action="store_true", help="also write a top-view PNG (needs chromium)"
    )
    parser.add_argument("--no-gif", action="store_true", help="skip the GIF")
    cli.add_meshcat_arguments(parser)
    return parser


def main(argv=None) -> dict:
    """Returns ``{"html", "gif", "png": paths written (None where not), "seed", "funnel_cost",
    "rollout_cost": {label: c}, "html_bytes", "html_seconds"}``."""
    args = build_parser().parse_args(argv)
    for name in ("certificate.json", "bound.npz"):
        if not (args.run / args.variant / name).is_file():
            raise FileNotFoundError(
                f"{args.run / args.variant / name} is missing: run the pipeline first (make demo "
                "writes out/demo) or pass --run"
            )
    # after parsing: --help imports no Drake
    from drake_funnels.learning.certificate import Certificate
    from drake_funnels.learning.policy_costs import PolicyCostFactory
    from drake_funnels.pipeline.layout import OutputLayout
    from drake_funnels.rollouts import disturbances as dist
    from drake_funnels.scenarios.highway.scenario import HighwayScenario
    from drake_funnels.visualization import browser, meshcat_scene, scenes
    from drake_funnels.visualization.animation import write_highway_gif
    from drake_funnels.visualization.episode import make_episode

    layout = OutputLayout(args.run)
    cert = Certificate.load(layout.dir(args.variant) / "certificate.json")
    with np.load(layout.dir(args.variant) / "bound.npz") as data:
        theta = data["theta"]
    policy = int(np.argmax(cert.p))
    scenario = HighwayScenario()
    factory = PolicyCostFactory(
        scenario, funnel_dir=str(layout.funnel_dir), funnels=args.variant == "funnels"
    )
    evaluator = factory()
    seeds = cert.seed_plan.test.seeds()[:40]
    batch = evaluator.batch(seeds)
    plan = evaluator.plan(theta[policy : policy + 1], batch)
    C = scenario.funnel_sequence_cost(plan, batch, evaluator.funnels).cost[0]
    env = int(np.flatnonzero(C > 0)[0]) if args.failure and np.any(C > 0) else 0
    horizon = plan.num_decisions * plan.duration
    bound = evaluator.disturbance_box.half_widths
    signals = {
        "none": dist.zero(1, len(bound), horizon),
        "uniform": dist.uniform_random(1, bound, horizon, 0.5, np.random.default_rng(0)),
    }
    print(f"policy {policy} of the posterior (weight {cert.p[policy]:.3f}), seed {seeds[env]}")
    ep = make_episode(scenario, batch, plan, evaluator.funnels, signals, environment=env)

    args.out.mkdir(parents=True, exist_ok=True)
    html = args.out / "highway_episode.html"
    page = scenes.write_episode_html(html, scenario, batch, ep, rollout="uniform")
    print(f"wrote {html} ({page.bytes / 1e6:.1f} MB in {page.seconds:.2f} s)")
    gif = None
    if not args.no_gif:
        gif = args.out / "highway_episode.gif"
        write_highway_gif(gif, ep, batch, rollout="uniform")
        print(f"wrote {gif}")
    png = None
    if args.screenshot:
        top = args.out / "highway_episode_top.html"
        view = scenes.episode_view(ep)
        scenes.write_episode_html(top, scenario, batch, ep, view=view, autoplay=False)
        (x0, x1), (y0, y1) = view
        width = 1600
        png = browser.screenshot(
            top, args.out / "highway_episode.png", size=(width, int(width * (y1 - y0) / (x1 - x0)))
        )
        print(f"wrote {png}")
    rollout_cost = {label: ep.rollout_cost(label) for label in ep.rollouts}
    print(f"C = {ep.funnel_cost:.2f}; c = {rollout_cost}")
    if args.meshcat:
        meshcat = meshcat_scene.start_meshcat()
        scenes.write_episode_html(args.out / "live.html", scenario, batch, ep, meshcat=meshcat)
        meshcat_scene.serve(meshcat, args.meshcat_seconds)
    return {
        "html": html,
        "gif": gif,
        "png": png,
        "seed": ep.seed,
        "funnel_cost": ep.funnel_cost,
        "rollout_cost": rollout_cost,
        "html_bytes": page.bytes,
        "html_seconds": page.seconds,
    }


if __name__ == "__main__":
    main()
