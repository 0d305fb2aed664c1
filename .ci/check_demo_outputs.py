"""Checks the files the README promises from ``make demo``: they exist and hold finite numbers.

    python .ci/check_demo_outputs.py out/demo

Every JSON file under the folder must parse with no NaN or infinity anywhere in it, every
``.npz`` array must be finite, every ``.png`` must be a PNG; the certificates, evaluations and
summary must have their fields, costs and bounds in [0, 1], bounds no lower than the empirical
cost, the funnel variant no rollout cost above its funnel-sequence cost, and every scene page
the report indexes must be written. Exits 1 with one line per problem.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

VARIANTS = ("funnels", "nominal")
PROMISED = [
    "summary.json",
    "seeds.json",
    "timings.json",
    "funnel_library.json",
    "funnel_library/library.json",
    *[
        f"{v}/{name}"
        for v in VARIANTS
        for name in (
            "certificate.json",
            "bound_log.jsonl",
            "prior.npz",
            "cost_curve.png",
            "bound.npz",
            "evaluation.json",
            "evaluation.npz",
            "scenes/scenes.json",
        )
    ],
]
KINDS = ("funnel", "funnel_expected", "none", "uniform", "bang_bang", "corners")


def _refuse_constant(name: str):
    raise ValueError(f"non-finite number {name}")


def _load_json(path: Path):
    text = path.read_text()
    if path.suffix == ".jsonl":
        return [json.loads(line, parse_constant=_refuse_constant) for line in text.splitlines()]
    return json.loads(text, parse_constant=_refuse_constant)


def _unit(value) -> bool:
    return (
        isinstance(value, int | float)
        and not isinstance(value, bool)
        and math.isfinite(value)
        and 0.0 <= value <= 1.0
    )


def check(out: Path) -> list[str]:
    """The problems found under ``out`` (empty if none)."""
    problems = [f"missing {out / p}" for p in PROMISED if not (out / p).is_file()]
    loaded = {}
    for path in sorted(out.rglob("*.json*")):
        try:
            loaded[path.relative_to(out).as_posix()] = _load_json(path)
        except ValueError as error:
            problems.append(f"{path}: {error}")
    for path in sorted(out.rglob("*.npz")):
        with np.load(path) as data:
            for key in data.files:
                array = data[key]
                if array.dtype.kind in "fc" and not np.all(np.isfinite(array)):
                    problems.append(f"{path}[{key!r}] holds non-finite values")
    for path in sorted(out.rglob("*.png")):
        if path.read_bytes()[:8] != b"\x89PNG\r\n\x1a\n":
            problems.append(f"{path} is not a PNG")
    for variant in VARIANTS:
        cert = loaded.get(f"{variant}/certificate.json")
        if cert is not None:
            for key in ("quadratic_bound", "kl_inverse_bound", "emp_cost"):
                if not _unit(cert.get(key)):
                    problems.append(f"{variant}/certificate.json: {key} = {cert.get(key)!r}")
            bounds = [cert.get(k) for k in ("quadratic_bound", "kl_inverse_bound")]
            if all(map(_unit, [*bounds, cert.get("emp_cost")])) and min(bounds) < cert["emp_cost"]:
                problems.append(f"{variant}/certificate.json: a bound below the empirical cost")
            box = cert.get("disturbance")
            if variant == "funnels" and not (
                isinstance(box, dict)
                and len(box.get("half_widths", [])) == len(box.get("units", [])) > 0
            ):
                problems.append(f"{variant}/certificate.json: no disturbance box, got {box!r}")
        evaluation = loaded.get(f"{variant}/evaluation.json")
        if evaluation is not None:
            summary = evaluation.get("summary", {})
            for kind in KINDS:
                s = summary.get(kind)
                if s is None or not all(_unit(s.get(x)) for x in ("mean", "ci_lo", "ci_hi")):
                    problems.append(f"{variant}/evaluation.json: summary[{kind!r}] = {s!r}")
            above = evaluation.get("rollout_cost_above_funnel_cost", {})
            if variant == "funnels" and any(above.values()):
                problems.append(f"funnels: rollout cost above the funnel cost in {above}")
        scenes = loaded.get(f"{variant}/scenes/scenes.json")
        if scenes is not None:
            if not scenes.get("scenes"):
                problems.append(f"{variant}/scenes/scenes.json: no page written")
            for kind, scene in scenes.get("scenes", {}).items():
                page = out / variant / "scenes" / str(scene.get("file", ""))
                if not page.is_file() or page.stat().st_size != scene.get("bytes"):
                    problems.append(f"{variant}/scenes: the {kind} page {page} is missing")
                elif b"<html" not in page.read_bytes()[:2000].lower():
                    problems.append(f"{page} is not an HTML page")
    summary = loaded.get("summary.json")
    if summary is not None and set(summary.get("rows", {})) != set(VARIANTS):
        problems.append(f"summary.json: rows {sorted(summary.get('rows', {}))}, not {VARIANTS}")
    return problems


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    out = Path(argv[0])
    problems = check(out)
    for line in problems:
        print(f"demo output: {line}", file=sys.stderr)
    if not problems:
        print(f"demo output: {len(PROMISED)} promised files under {out} present and finite")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
