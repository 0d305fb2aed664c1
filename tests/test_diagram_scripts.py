"""The Drake-style scripts under diagrams/ run end to end at a tiny size.

Budget: ~15 s (one random and one bang-bang rollout per primitive, the car library's page; the
drone's cache check).
"""

from __future__ import annotations

import importlib.util
import math
import re
from pathlib import Path

from drake_funnels.visualization.browser import page_commands

DIAGRAMS = Path(__file__).resolve().parents[1] / "diagrams"
ROW = re.compile(r"^(left|keep|right)\s+(zero|random|bang-bang)\s+(\d+)((?:\s+\S+){5})\s*$")


def load_script(name: str):
    spec = importlib.util.spec_from_file_location(name, DIAGRAMS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_car_lane_change_writes_pictures_and_summary(tmp_path, capsys):
    script = load_script("car_lane_change")
    argv = ["--out", str(tmp_path), "--num-random", "1", "--seed", "3", "--meshcat"]
    result = script.main([*argv, "--meshcat-seconds", "0"])
    printed = capsys.readouterr().out
    assert re.search(r"Meshcat: open http://localhost:\d+ in a browser", printed)

    for path in (result["paths_png"], result["dot"]):
        assert path.parent == tmp_path
        assert path.is_file() and path.stat().st_size > 0, path
    assert result["paths_png"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert result["dot"].read_text().lstrip().startswith("digraph")
    assert str(result["paths_png"]) in printed and str(result["dot"]) in printed

    rows = [m for line in printed.splitlines() if (m := ROW.match(line))]
    assert {(m[1], m[2]) for m in rows} == {
        (p, f) for p in ("left", "keep", "right") for f in ("zero", "random", "bang-bang")
    }
    for m in rows:
        dy, dth, lane_use, steering, limit = (float(v) for v in m[4].split())
        assert all(math.isfinite(v) for v in (dy, dth, lane_use, steering, limit)), m[0]
        assert math.isclose(limit, math.pi / 3, abs_tol=1e-4)
        assert 0.0 <= steering < limit, m[0]
        # the footprint's half-width is the floor of the lane use; it stays in the corridor
        assert 1.0 - 1e-9 <= lane_use < 2.0, m[0]
        if m[2] == "zero":
            assert dy < 1e-3 and dth < 1e-3, m[0]

    # The library page: each primitive's funnel and nominal, and every simulated path (one
    # zero, one random, one bang-bang per primitive).
    objects = [
        c["path"] for c in page_commands(result["html"].read_text()) if c["type"] == "set_object"
    ]
    for name in ("left", "keep", "right"):
        mine = [p for p in objects if p.startswith(f"/drake/library/{name}/")]
        assert sorted(p.rsplit("/", 1)[-1] for p in mine) == ["00", "01", "02", "funnel", "nominal"]


def test_quadrotor_primitives_says_when_the_funnels_are_not_cached(tmp_path, monkeypatch):
    monkeypatch.setenv("DRAKE_FUNNELS_CACHE", str(tmp_path))
    script = load_script("quadrotor_primitives")
    assert not script.is_cached()
    assert script.load_funnels("cached") is None  # no funnel computed
    assert script.load_funnels("none") is None

    default = script.not_cached_message(0.8)
    assert "not cached" in default and "paths only" in default
    assert "python tools/drone_funnels.py\n" in default and "--funnels compute" in default
    offsets = (-0.24, 0.0, 0.24)
    whole_box = script.not_cached_message(1.0, offsets)
    assert (
        "python tools/drone_funnels.py --fraction 1 --lateral-offsets -0.24 0 0.24\n" in whole_box
    )
