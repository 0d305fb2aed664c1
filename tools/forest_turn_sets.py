"""How well can the drone fly the forest at all, per turn set: the hindsight expert's cost.

The hindsight expert (dynamic programming over the decision lattice, ``learning.expert``)
knows each field and picks the sequence that completes the most primitives: no policy that
sees only depth images does better, so its cost bounds from below what any certificate on the
same funnels can reach. Run on the prior's seeds S_hat only (seeds ``0 .. --fields - 1`` are the
first of the pipeline's prior range at every scale), so choosing a turn set by it uses no
bound or test environment. For each turn set, with its funnels and with zero-width funnels
(the nominal):

- ``whole-box``: ``DroneRobot.whole_box()``, turns of at most 0.24 m, funnels for the paper's
  whole disturbance box (the forest's default);
- ``default``: ``DroneRobot()``, the seven turns of at most 0.6 m, funnels for 80% of it.

    .venv/bin/python tools/forest_turn_sets.py --fields 200
"""

from __future__ import annotations

import argparse
import json
import time

from drake_funnels import cli


def build_parser() -> argparse.ArgumentParser:
    """The command line (standard library only: ``--help`` imports neither Drake nor torch)."""
    parser = cli.argument_parser(__doc__)
    parser.add_argument("--fields", type=int, default=200, help="prior seeds 0 .. fields - 1")
    parser.add_argument(
        "--sets",
        nargs="+",
        default=["whole-box", "default"],
        choices=["whole-box", "default"],
        help="the turn sets to compare (module docstring)",
    )
    return parser


def main(argv=None) -> list[dict]:
    args = build_parser().parse_args(argv)
    import numpy as np  # after parsing: --help imports nothing heavy

    from drake_funnels.learning.expert import expert_dataset
    from drake_funnels.learning.policy_costs import PolicyCostFactory
    from drake_funnels.robots.drone_robot import DroneRobot
    from drake_funnels.scenarios.forest.scenario import ForestScenario

    robots = {"whole-box": DroneRobot.whole_box(), "default": DroneRobot()}
    seeds = np.arange(args.fields)
    rows = []
    for name in args.sets:
        scenario = ForestScenario(robot=robots[name])
        for funnels in (True, False):
            start = time.perf_counter()
            evaluator = PolicyCostFactory(scenario, funnels=funnels)()
            data = expert_dataset(evaluator, seeds, scenario.num_decisions, "reachable", 1)
            cost = data["oracle_cost"]
            rows.append(
                {
                    "turns": name,
                    "box": scenario.disturbance_box.describe(),
                    "funnels": funnels,
                    "fields": int(seeds.size),
                    "expert_cost": float(cost.mean()),
                    "fields_cleared": float(np.mean(cost == 0)),
                    "seconds": time.perf_counter() - start,
                }
            )
            print(json.dumps(rows[-1]), flush=True)
    return rows


if __name__ == "__main__":
    main()
