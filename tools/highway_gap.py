"""Why the highway's funnel-sequence cost C exceeds the rollout cost c: the decomposition
before tightening C (issue: the car's bound below the paper's).

On a *diagnostic* seed range (its own, checked disjoint from the run's prior, bound and test
seeds) each environment follows a policy drawn from a pipeline run's posterior. Per
environment it finds C (the funnel-sequence cost) and the best rollout cost found, c_best: the
largest c over the batched twin's rollouts without disturbance, under ``--signals`` uniform
random and bang-bang signals and at the box's constant corners (all in the funnels' box).
Where C > c_best it says why: the first failing primitive (lane change or keep), the first
interval that fails (time into the primitive) and what it meets (the road edge, or a vehicle
ahead, behind or beside in the ego's lane or another).

Then it measures which part of the funnel test makes the gap, by recomputing C on the same
plans with one over-approximation taken out at a time (each *unsound*; they measure, nothing
certifies with them):

- ``funnel width``: every funnel box collapsed to its nominal's interval hull (the boxes the
  nominal ablation plans over): the share of the funnels' own width (all state components);
- ``heading width``: only the heading range collapsed to the nominal's: the share of growing the
  footprint over the funnel's heading range (its x, y widths kept);
- ``footprint rotation``: the heading set to 0 (the footprint never rotates): the share of
  the axis-aligned hull of the rotated footprint at all (nominal turns included).

The interval length of the sweep (the ego's and a vehicle's motion within one 1/256 s funnel
interval, at most 10 and 9 m/s: 0.039 m and 0.035 m) is printed, not recomputed.

    .venv/bin/python tools/highway_gap.py --run out/demo --environments 500
    .venv/bin/python tools/highway_gap.py --run out/paper --environments 2000 --out gap.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from drake_funnels import cli

#: Where the diagnostic seeds start, past every seed a run of any scale uses (checked).
DIAGNOSTIC_START = 50_000_000


def build_parser() -> argparse.ArgumentParser:
    """The command line (standard library only: ``--help`` imports no Drake)."""
    parser = cli.argument_parser(__doc__)
    parser.add_argument(
        "--run", type=Path, default=Path("out/demo"), help="a highway pipeline's output folder"
    )
    parser.add_argument("--variant", default="funnels", help="the run's variant")
    parser.add_argument("--environments", type=int, default=500, help="diagnostic environments")
    parser.add_argument(
        "--signals", type=int, default=8, help="uniform and bang-bang signals per environment"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the policy draws and signals")
    parser.add_argument(
        "--out", type=Path, default=None, help="JSON file of the table (default: printed only)"
    )
    return parser


def collapse(funnels, names, heading_only: bool = False, heading_zero: bool = False) -> dict:
    """``{name: funnel}`` with the boxes collapsed to the nominal's interval hull (every
    component, or the heading only), or the heading set to 0 (module docstring)."""
    out = {}
    for name in names:
        f = funnels[name]
        nom = np.asarray(f.nominal, dtype=float)
        lo, hi = f.interval_lo.copy(), f.interval_hi.copy()
        nom_lo, nom_hi = np.minimum(nom[:-1], nom[1:]), np.maximum(nom[:-1], nom[1:])
        if heading_zero:
            lo[:, 2] = hi[:, 2] = 0.0
        elif heading_only:
            lo[:, 2], hi[:, 2] = nom_lo[:, 2], nom_hi[:, 2]
        else:
            lo, hi = nom_lo, nom_hi
        out[name] = dataclasses.replace(f, interval_lo=lo, interval_hi=hi)
    return out


def reasons(plan, batch, funnels, full, k_C, env_rows) -> list[dict]:
    """For each environment of ``env_rows``: its first failing primitive and what it meets."""
    from drake_funnels.scenarios.highway import costs

    config = batch.config
    geom = costs.FunnelFootprints.from_library(funnels, plan.names, config)
    rows = []
    for n in env_rows:
        m = int(k_C[n])
        j = int(plan.decisions[0, n, m])
        anchor = plan.anchors[0, n, m]
        road, vehicles = costs.funnel_contacts(geom, batch, n, j, anchor, m * plan.duration)
        hit = road | vehicles.any(axis=1)
        i = int(np.argmax(hit))
        t = m * plan.duration + geom.times[i]
        if road[i]:
            what = "road edge"
        else:
            v = int(np.argmax(vehicles[i]))
            ego_x = anchor[0] + 0.5 * (geom.x_lo[j, i] + geom.x_hi[j, i])
            ego_lane = int(np.round(anchor[1] / config.lane_width))
            lane = int(batch.lanes[n, v])
            where = "ahead" if batch.positions(t)[n, v] > ego_x else "behind"
            side = "own lane" if lane == ego_lane else "other lane"
            what = f"vehicle {where}, {side}"
        rows.append(
            {
                "environment": int(n),
                "primitive": plan.names[j],
                "kind": "keep" if plan.names[j] == "keep" else "lane change",
                "decision": m,
                "interval_time": float(geom.times[i]),
                "what": what,
            }
        )
    return rows


def main(argv=None) -> dict:
    args = build_parser().parse_args(argv)
    for name, value in (("--environments", args.environments), ("--signals", args.signals)):
        if value < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    # after parsing: --help imports no Drake
    from drake_funnels.learning.certificate import Certificate
    from drake_funnels.learning.policy_costs import PolicyCostFactory, load_rollout_model
    from drake_funnels.learning.seeds import SeedRange, check_disjoint
    from drake_funnels.pipeline.layout import OutputLayout
    from drake_funnels.rollouts import disturbances as dist
    from drake_funnels.scenarios.highway.scenario import HighwayScenario

    layout = OutputLayout(args.run)
    d = layout.dir(args.variant)
    cert = Certificate.load(d / "certificate.json")
    with np.load(d / "bound.npz") as data:
        theta = data["theta"]
    plan_seeds = cert.seed_plan
    diagnostic = SeedRange(DIAGNOSTIC_START, DIAGNOSTIC_START + args.environments, "diagnostic")
    check_disjoint(plan_seeds.prior, plan_seeds.bound, plan_seeds.test, diagnostic)

    scenario = HighwayScenario()
    factory = PolicyCostFactory(
        scenario, funnel_dir=str(layout.funnel_dir), funnels=args.variant == "funnels"
    )
    evaluator = factory()
    funnels, names = evaluator.funnels, evaluator.names
    batch = evaluator.batch(diagnostic.seeds())
    rng = np.random.default_rng(args.seed)
    assignment = rng.choice(len(theta), size=len(batch), p=np.asarray(cert.p) / np.sum(cert.p))
    plan = evaluator.plan(theta, batch, assignment)
    K = plan.num_decisions
    full = scenario.funnel_sequence_cost(plan, batch, funnels, prune=False)
    k_C = full.completed[0]

    model = load_rollout_model(scenario.robot)
    bound = evaluator.disturbance_box.half_widths
    horizon = K * plan.duration
    signals = {
        "none": dist.zero(1, len(bound), horizon),
        "uniform": dist.uniform_random(args.signals, bound, horizon, 0.5, rng),
        "bang_bang": dist.bang_bang(args.signals, bound, horizon, 0.5, rng),
        "corners": dist.constant_corners(bound, horizon),
    }
    k_c = np.full(len(batch), K)
    for kind, w in signals.items():
        c = scenario.rollout_cost(plan, batch, model, w).completed[0]  # (N, D)
        k_c = np.minimum(k_c, c.min(axis=1))
        print(f"rollouts {kind}: {w.num_rollouts} signal(s) per environment", flush=True)
    if np.any(k_c < k_C):
        raise AssertionError("a rollout cost above its funnel-sequence cost: c <= C is broken")
    gap = (k_c - k_C) / K
    C, c_best = 1 - k_C / K, 1 - k_c / K

    shares = {}
    for label, kwargs in (
        ("funnel width", {}),
        ("heading width", {"heading_only": True}),
        ("footprint rotation", {"heading_zero": True}),
    ):
        variant = collapse(funnels, names, **kwargs)
        C_variant = scenario.funnel_sequence_cost(plan, batch, variant).cost[0]
        shares[label] = {
            "C": float(C_variant.mean()),
            "points": float(100 * (C - C_variant).mean()),
            "environments_changed": int(np.sum(C_variant < C)),
        }
    why = reasons(plan, batch, funnels, full, k_C, np.flatnonzero(gap > 0))
    tally: dict = {}
    for row in why:
        key = f"{row['kind']}: {row['what']}"
        tally[key] = tally.get(key, 0) + 1
    result = {
        "run": str(args.run),
        "variant": args.variant,
        "diagnostic_seeds": [diagnostic.start, diagnostic.stop],
        "environments": len(batch),
        "C": float(C.mean()),
        "c_best": float(c_best.mean()),
        "gap_points": float(100 * gap.mean()),
        "environments_with_gap": int(np.sum(gap > 0)),
        "shares": shares,
        "reasons": dict(sorted(tally.items(), key=lambda kv: -kv[1])),
        "first_failure_time_into_primitive_s": np.quantile(
            [r["interval_time"] for r in why] or [np.nan], [0.1, 0.5, 0.9]
        ).tolist(),
        "sweep_per_interval_m": {"ego": 10.0 / 256, "vehicle": 9.0 / 256},
        "cases": why,
    }
    print(f"diagnostic seeds [{diagnostic.start}, {diagnostic.stop}), posterior of {args.run}")
    print(
        f"C {100 * result['C']:.2f}%, best c found {100 * result['c_best']:.2f}%: gap "
        f"{result['gap_points']:.2f} points in {result['environments_with_gap']} of {len(batch)}"
    )
    print(f"{'taken out (unsound, to measure)':<34} {'C':>7} {'points':>7} {'envs':>5}")
    for label, s in shares.items():
        print(f"{label:<34} {100 * s['C']:6.2f}% {s['points']:7.2f} {s['environments_changed']:5d}")
    print("where C fails first and no rollout did:")
    for key, count in result["reasons"].items():
        print(f"  {count:4d}  {key}")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1))
        print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
