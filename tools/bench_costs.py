"""Throughput of the funnel-sequence cost: the paper's 40 policies x 4000 environments x K = 10
cost matrix (Sec. VI-A), against the same rollouts done by stepping highway-env.

Vectorised: ``planner.plan`` (policy scores for all policies and environments at once) and the
highway's ``costs.funnel_sequence_cost`` (funnels tested against the exact swept traffic
footprints on
the funnels' 1/256 s intervals), timed separately; plus the same cost with ``prune=False``
(every primitive tested, as if no sequence ever failed: the upper end for any policies).

highway-env: for ``--highway-env-pairs`` (policy, environment) pairs drawn at random from the
matrix, the episode is rerun in a Python loop on highway-env's ``Road`` from
``scenarios.highway.highway_env_bridge`` (our traffic as highway-env vehicles): at each decision the
observation from the road's vehicles, the policy's scores, the best composable primitive,
then ``road.act(); road.step(dt)`` at the funnels' own interval dt = 1/256 s with the funnel
interval box tested against each vehicle's footprint swept over the step, stopping at the
first failure like the vectorised cost. Its time per pair, scaled to P x N pairs, over the
vectorised time is the reported speed-up; the loop's k is checked against the matrix.

Policies: ``--policies`` weight vectors from N(0, ``--weight-scale``^2) (an untrained prior).
Funnels: ``car.funnel_library()``, or with ``--stand-in``
nominal +- (0.15, 0.4, 0.15) boxes (``planner.NominalBoxFunnels``, not sound).

    .venv/bin/python tools/bench_costs.py --out out/bench_costs.json
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from drake_funnels import cli

STAND_IN_HALF_WIDTH = (0.15, 0.4, 0.15)


def load_funnels(stand_in: bool):
    """(funnel library, description)."""
    # Here, not at the top: --help imports no Drake.
    from drake_funnels.planning import planner
    from drake_funnels.robots import car

    library = car.primitive_library()
    if not stand_in:
        return car.funnel_library(), "car.funnel_library()"
    half = STAND_IN_HALF_WIDTH
    return planner.NominalBoxFunnels(library, half), f"stand-in: nominal +- {list(half)}"


def highway_env_episode(batch, index, theta, geom, comp, first, disp, K) -> int:
    """k of one (policy, environment) pair by stepping highway-env's road (module doc)."""
    # Here, not at the top: --help imports no Drake or torch.
    from drake_funnels.learning import policy
    from drake_funnels.scenarios.highway import highway_env_bridge
    from drake_funnels.scenarios.highway.observations import nearest_vehicle_observation

    config = batch.config
    a, b = 0.5 * config.vehicle_length, 0.5 * config.vehicle_width
    road_lo, road_hi = config.road_y_limits
    road = highway_env_bridge.make_road(batch, index)
    xy = np.array([v.position for v in road.vehicles])
    anchor = np.array([0.0, batch.ego_start_xy[index, 1]])
    dt = np.diff(geom.times)
    prev = -1
    for m in range(K):
        obs = nearest_vehicle_observation(anchor[None], xy[None], config)
        score = policy.scores(theta, obs)[0]
        mask = first if prev < 0 else comp[prev]
        if not mask.any():
            return m
        j = int(np.argmax(np.where(mask, score, -np.inf)))
        fail = geom.y_lo[j].min() + anchor[1] < road_lo or geom.y_hi[j].max() + anchor[1] > road_hi
        for i in range(len(dt)):
            road.act()
            road.step(float(dt[i]))
            new = np.array([v.position for v in road.vehicles])
            fail = fail or bool(
                np.any(
                    (geom.x_lo[j, i] + anchor[0] < new[:, 0] + a)
                    & (xy[:, 0] - a < geom.x_hi[j, i] + anchor[0])
                    & (geom.y_lo[j, i] + anchor[1] < new[:, 1] + b)
                    & (new[:, 1] - b < geom.y_hi[j, i] + anchor[1])
                )
            )
            xy = new
            if fail:
                return m
        anchor = anchor + disp[j, :2]
        prev = j
    return K


def build_parser() -> argparse.ArgumentParser:
    """The command line (standard library only: ``--help`` imports neither Drake nor torch)."""
    parser = cli.argument_parser(__doc__)
    parser.add_argument("--policies", type=int, default=40, help="policies P of the matrix")
    parser.add_argument(
        "--environments", type=int, default=4000, help="environments N of the matrix"
    )
    parser.add_argument("--K", type=int, default=10, help="decisions per episode")
    parser.add_argument(
        "--highway-env-pairs",
        type=int,
        default=100,
        help="(policy, environment) pairs rerun by stepping highway-env",
    )
    parser.add_argument(
        "--weight-scale",
        type=float,
        default=0.5,
        help="standard deviation of the random policy weights",
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of the weights and of the pairs drawn"
    )
    parser.add_argument("--stand-in", action="store_true", help="use the stand-in funnels")
    parser.add_argument(
        "--out", type=Path, default=Path("out/bench_costs.json"), help="JSON report to write"
    )
    return parser


def main(argv: list[str] | None = None) -> dict:
    """Runs the benchmark (module docstring); returns the report written to ``--out``."""
    args = build_parser().parse_args(argv)
    # Here, after parsing: --help imports no Drake or torch.
    from drake_funnels.learning import policy
    from drake_funnels.planning import planner
    from drake_funnels.scenarios.highway import costs, footprints
    from drake_funnels.scenarios.highway.scenario import HighwayScenario

    scenario = HighwayScenario()
    library = scenario.robot.primitive_library()
    funnels, funnel_source = load_funnels(args.stand_in)
    rng = np.random.default_rng(args.seed)
    theta = args.weight_scale * rng.standard_normal((args.policies, policy.num_parameters()))
    batch = scenario.environments(np.arange(args.environments))
    fn = functools.partial(policy.scores, theta)

    start = time.perf_counter()
    plan = planner.plan(fn, scenario, batch, library, funnels, K=args.K)
    t_plan = time.perf_counter() - start
    start = time.perf_counter()
    result = costs.funnel_sequence_cost(plan, batch, funnels)
    t_cost = time.perf_counter() - start
    start = time.perf_counter()
    full = costs.funnel_sequence_cost(plan, batch, funnels, prune=False)
    t_full = time.perf_counter() - start
    assert np.array_equal(full.completed, result.completed)

    geom = footprints.FunnelFootprints.from_library(funnels, plan.names, batch.config)
    comp = planner.composability_matrix(funnels, plan.names)
    first = planner.initial_composability(funnels, plan.names, np.zeros(3))
    disp = np.stack([np.asarray(p.end_displacement, dtype=float)[:3] for p in library])
    pairs = rng.choice(args.policies * args.environments, args.highway_env_pairs, replace=False)
    start = time.perf_counter()
    k_env = []
    for flat in pairs:
        p, n = divmod(int(flat), args.environments)
        k_env.append(highway_env_episode(batch, n, theta[p], geom, comp, first, disp, args.K))
    t_env = time.perf_counter() - start
    k_vec = result.completed.reshape(-1)[pairs]
    per_pair = t_env / len(pairs)
    scaled = per_pair * args.policies * args.environments
    t_vec = t_plan + t_cost

    report = {
        "command": " ".join(["tools/bench_costs.py", *(sys.argv[1:] if argv is None else argv)]),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
        "funnels": funnel_source,
        "policies": args.policies,
        "environments": args.environments,
        "K": args.K,
        "mean_cost": float(result.cost.mean()),
        "mean_completed": float(result.completed.mean()),
        "primitives_tested": int(np.minimum(result.completed + 1, args.K).sum()),
        "vectorised_s": {
            "plan": t_plan,
            "funnel_cost": t_cost,
            "plan_plus_cost": t_vec,
            "funnel_cost_every_primitive": t_full,
        },
        "highway_env": {
            "pairs": len(pairs),
            "dt": float(np.diff(geom.times)[0]),
            "seconds": t_env,
            "per_pair_s": per_pair,
            "scaled_to_matrix_s": scaled,
            "k_agrees": int(np.sum(np.asarray(k_env) == k_vec)),
        },
        "speedup_highway_env_over_vectorised": scaled / t_vec,
    }
    print(json.dumps(report, indent=2))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
