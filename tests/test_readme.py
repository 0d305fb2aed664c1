"""The README's Python quick start runs as written.

Every ```python block runs in one namespace, in order; the car's funnel verified in it finds no
escape. ``drone.funnel_library`` (minutes when not cached) is replaced by a stand-in that
checks its arguments bind to the real signature and returns the real library only where it is
cached (the forest's, which the test makes first), building nothing; ``DampedPendulum_`` (the
README's "your own system") is the one of ``examples/pendulum_funnel.py``.

Budget: ~40 s (the car's and the forest's libraries, cached after their first computation
(~3 min for the forest's), one verification and a few forest steps).
"""

from __future__ import annotations

import inspect
import re
import runpy
from pathlib import Path

import pytest

from drake_funnels.robots import drone
from drake_funnels.scenarios.forest.scenario import ForestScenario

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
EXAMPLE = ROOT / "examples" / "pendulum_funnel.py"


def python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), re.S)


def test_quick_start_runs(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)  # the blocks write their files (a Meshcat page) here
    blocks = python_blocks()
    assert len(blocks) >= 3, "the README's quick start has lost its Python blocks"
    signature = inspect.signature(drone.funnel_library)
    real = drone.funnel_library
    ForestScenario().robot.funnel_library()  # the gym example's funnels, cached
    calls = []

    def funnel_library(*args, **kwargs):
        calls.append(signature.bind(*args, **kwargs))
        keys = inspect.signature(drone.library_cache_path).parameters
        path = drone.library_cache_path(
            **{k: v for k, v in calls[-1].arguments.items() if k in keys}
        )
        if path is not None and (path / "library.json").exists():
            return real(*args, **kwargs)
        return None

    monkeypatch.setattr(drone, "funnel_library", funnel_library)
    example = runpy.run_path(str(EXAMPLE), run_name="example")
    namespace: dict = {"DampedPendulum_": example["DampedPendulum_"]}
    for block in blocks:
        exec(compile(block, str(README), "exec"), namespace)
    if any("drone.funnel_library" in b for b in blocks):
        assert calls, "drone.funnel_library was never called"
    report = namespace.get("report")
    if report is None:
        pytest.fail("the quick start no longer verifies a funnel (no 'report')")
    assert report.total_escapes == 0
    episode = namespace.get("episode")
    if episode is None:
        pytest.fail("the quick start no longer draws an episode (no 'episode')")
    assert episode.rollout_cost("uniform") <= episode.funnel_cost  # c <= C
    assert (tmp_path / "episode.html").stat().st_size == namespace["page"].bytes > 1e6
