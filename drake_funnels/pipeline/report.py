"""The pipeline's report: ``summary.json`` (bounds next to test costs, per variant), the
Table I style text table, and the JSON writer every stage uses."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from drake_funnels.learning.seeds import SeedPlan
from drake_funnels.pipeline.layout import OutputLayout
from drake_funnels.pipeline.scales import PipelineScale


def write_json(path: Path, data) -> None:
    """``data`` as indented JSON (numpy scalars and arrays, dataclasses as dicts)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1, default=_jsonable))


def _jsonable(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if dataclasses.is_dataclass(x):
        return dataclasses.asdict(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def summary(
    layout: OutputLayout,
    variants,
    scale_name: str,
    scale: PipelineScale,
    seeds: SeedPlan,
    timings: dict,
) -> dict:
    """Bounds and test costs of every variant evaluated in ``layout``'s folder, with the
    sizes, the seed plan and the stage timings."""
    rows = {}
    for variant in variants:
        d = layout.dir(variant)
        if not (d / "evaluation.json").exists():
            continue
        ev = json.loads((d / "evaluation.json").read_text())
        cert = json.loads((d / "certificate.json").read_text())
        rows[variant] = {
            "bound_quadratic": cert["quadratic_bound"],
            "bound_kl_inverse": cert["kl_inverse_bound"],
            "emp_cost_S": cert["emp_cost"],
            "kl": cert["kl"],
            "test": {
                k: {x: v[x] for x in ("mean", "ci_lo", "ci_hi")} for k, v in ev["summary"].items()
            },
            "rollout_cost_above_funnel_cost": ev["rollout_cost_above_funnel_cost"],
        }
    return {
        "scale": scale_name,
        "sizes": {
            "n_prior": scale.n_prior,
            "N": scale.n_bound,
            "n_test": scale.n_test,
            "m": scale.m,
            "delta": scale.delta,
            "K": scale.K,
        },
        "seed_plan": seeds.to_dict(),
        "rows": rows,
        "timings_s": timings,
    }


def format_table(summary: dict) -> str:
    """The Table I / II style rows: bound, test costs without/with disturbances (percent); an
    ``adversarial`` column where a row has one (the forest)."""
    rows = summary["rows"]
    extra = any("adversarial" in r["test"] for r in rows.values())
    head = (
        f"{'variant':<9} {'bound':>7} {'kl-inv':>7} {'C_S':>7} {'C test':>7} "
        f"{'c none':>7} {'uniform':>7} {'bang':>7} {'corners':>7}"
    ) + (f" {'advers.':>7}" if extra else "")
    lines = [head]
    for variant, r in rows.items():
        t = r["test"]

        def pct(k, t=t):
            return f"{100 * t[k]['mean']:6.2f}%" if k in t else "      -"

        lines.append(
            f"{variant:<9} {100 * r['bound_quadratic']:6.2f}% {100 * r['bound_kl_inverse']:6.2f}% "
            f"{100 * r['emp_cost_S']:6.2f}% {pct('funnel')} {pct('none')} {pct('uniform')} "
            f"{pct('bang_bang')} {pct('corners')}" + (f" {pct('adversarial')}" if extra else "")
        )
    return "\n".join(lines)
