"""Episodes as Meshcat scenes and self-contained pages, for any scenario with a drawing
(the highway's and the forest's), and the pipeline's pages of its posterior.

    meshcat = start_meshcat()
    scene = write_episode_html("out/ep.html", scenario, batch, episode)   # SceneFile
    pages = posterior_scenes(factory, theta, p, test_seeds, "out/funnels/scenes")
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drake_funnels.learning.policy_costs import PolicyCostFactory
from drake_funnels.rollouts import disturbances as dist
from drake_funnels.scenarios.base import EnvironmentBatch, Scenario
from drake_funnels.visualization import forest, highway
from drake_funnels.visualization.episode import Episode, make_episode
from drake_funnels.visualization.meshcat_scene import (
    finish_recording,
    start_meshcat,
    top_view,
    write_html,
)

#: The scenarios with a drawing, by ``Scenario.name``:
#: ``draw(meshcat, scenario, batch, episode, **kwargs) -> dict``.
DRAWINGS = {
    "highway": lambda meshcat, scenario, batch, episode, **kwargs: highway.draw_episode(
        meshcat, episode, batch, **kwargs
    ),
    "forest": lambda meshcat, scenario, batch, episode, **kwargs: forest.draw_episode(
        meshcat, episode, batch, scenario.camera, **kwargs
    ),
}
#: Switch period [s] and seed of the uniform random signal the pages roll out under.
SWITCH_PERIOD = 0.5
SIGNAL_SEED = 0


@dataclass(frozen=True)
class SceneFile:
    """A written page: its path, size [bytes], seconds to write, key frames of the body."""

    path: str
    bytes: int
    seconds: float
    frames: int


def draw(meshcat, scenario: Scenario, batch: EnvironmentBatch, episode: Episode, **kwargs):
    """``DRAWINGS[scenario.name](meshcat, scenario, batch, episode, **kwargs)``; a clear error
    for a scenario without a drawing."""
    if scenario.name not in DRAWINGS:
        raise ValueError(
            f"no Meshcat drawing for scenario {scenario.name!r}; drawings: {sorted(DRAWINGS)}"
        )
    return DRAWINGS[scenario.name](meshcat, scenario, batch, episode, **kwargs)


def episode_view(episode: Episode, margin: float = 5.0) -> tuple[tuple, tuple]:
    """(x range, y range) [m] of a top view holding the episode's funnels and paths."""
    lo = np.min([episode.funnel_lo[..., :2].min((0, 1)), episode.path()[:, :2].min(0)], 0)
    hi = np.max([episode.funnel_hi[..., :2].max((0, 1)), episode.path()[:, :2].max(0)], 0)
    return (lo[0] - margin, hi[0] + margin), (lo[1] - margin, hi[1] + margin)


def write_episode_html(
    path: str | Path,
    scenario: Scenario,
    batch: EnvironmentBatch,
    episode: Episode,
    *,
    rollout: str | None = None,
    view: tuple[tuple, tuple] | None = None,
    autoplay: bool = True,
    fps: float = 16.0,
    meshcat=None,
) -> SceneFile:
    """Draws ``episode`` (:func:`draw`; the body along ``rollout``, default the first) in
    ``meshcat`` (default: a new server), records it, and writes the page to ``path``.
    ``view``: a fixed top view (x range, y range) [m] instead of the viewer's free camera;
    ``autoplay=False`` opens the page at the last frame."""
    meshcat = meshcat if meshcat is not None else start_meshcat()
    info = draw(meshcat, scenario, batch, episode, rollout=rollout, fps=fps)
    finish_recording(meshcat, autoplay=autoplay)
    if view is not None:
        top_view(meshcat, *view)
    size, seconds = write_html(meshcat, path)
    return SceneFile(str(path), size, seconds, int(info["frames"]))


def posterior_scenes(
    factory: PolicyCostFactory,
    theta: np.ndarray,
    p: np.ndarray,
    test_seeds: Sequence[int],
    out: str | Path,
    *,
    look_at: int = 40,
) -> dict:
    """Pages of the posterior's most likely policy on test environments: one whose funnels all
    pass (``success.html``) and one where C counts a failure (``failure.html``), each with the
    nominal path and a rollout without and with a uniform random disturbance in the box;
    ``scenes.json`` indexes them (file name, seed, C, c per rollout, size, seconds). Looks at
    the first ``look_at`` test seeds; a kind not found among them is left out (and said so)."""
    theta = np.asarray(theta, dtype=float)
    p = np.asarray(p, dtype=float)
    if theta.ndim != 2 or p.shape != (theta.shape[0],):
        raise ValueError(f"theta (m, q) and p (m,) must agree, got {theta.shape}, {p.shape}")
    out = Path(out)
    evaluator = factory()
    scenario = evaluator.scenario
    policy = int(np.argmax(p))
    seeds = np.asarray(test_seeds, dtype=np.int64)[:look_at]
    batch = evaluator.batch(seeds)
    plan = evaluator.plan(theta[policy : policy + 1], batch)
    C = scenario.funnel_sequence_cost(plan, batch, evaluator.funnels).cost[0]
    horizon = plan.num_decisions * plan.duration
    bound = evaluator.disturbance_box.half_widths
    signals = {
        "none": dist.zero(1, len(bound), horizon),
        "uniform": dist.uniform_random(
            1, bound, horizon, SWITCH_PERIOD, np.random.default_rng(SIGNAL_SEED)
        ),
    }
    index = {"policy": policy, "policy_weight": float(p[policy]), "scenes": {}, "missing": []}
    for kind, found in (("success", np.flatnonzero(C == 0)), ("failure", np.flatnonzero(C > 0))):
        if not found.size:
            index["missing"].append(kind)
            continue
        env = int(found[0])
        ep = make_episode(scenario, batch, plan, evaluator.funnels, signals, environment=env)
        page = write_episode_html(out / f"{kind}.html", scenario, batch, ep)
        index["scenes"][kind] = {
            "file": Path(page.path).name,
            "bytes": page.bytes,
            "seconds": page.seconds,
            "frames": page.frames,
            "seed": ep.seed,
            "funnel_cost": ep.funnel_cost,
            "rollout_cost": {label: ep.rollout_cost(label) for label in ep.rollouts},
        }
    out.mkdir(parents=True, exist_ok=True)
    (out / "scenes.json").write_text(json.dumps(index, indent=1))
    return index
