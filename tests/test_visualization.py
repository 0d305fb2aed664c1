"""Meshcat scenes, pages, GIFs and the gym env's funnel overlay: the episode drawn is the one
the costs score (its rollouts inside its funnels, C's colours), the recorded animation ends at
the rollout's final pose, bad input is refused by name (budget: ~60 s, most of it the forest's
twin and Simulator rollouts; the browser's view is tests/test_visualization_browser.py)."""

from __future__ import annotations

import functools
import json

import gymnasium as gym
import numpy as np
import pytest
from PIL import Image

import drake_funnels  # noqa: F401  (registers the gym envs)
from drake_funnels.learning.policy_costs import PolicyCostFactory
from drake_funnels.planning import planner
from drake_funnels.planning.plans import Plan
from drake_funnels.rollouts import disturbances as dist
from drake_funnels.scenarios.forest.scenario import ForestScenario
from drake_funnels.scenarios.highway.scenario import HighwayScenario
from drake_funnels.visualization import forest, highway, meshcat_scene, scenes
from drake_funnels.visualization.animation import write_highway_gif
from drake_funnels.visualization.browser import page_commands
from drake_funnels.visualization.episode import make_episode

HIGHWAY = HighwayScenario()


def keep_scores(obs: np.ndarray, choice: int = 1, num: int = 3) -> np.ndarray:
    """Scores (1, N, J) that prefer primitive ``choice`` everywhere."""
    s = np.zeros(obs.shape[:-1][-1:] + (num,))
    s[..., choice] = 1.0
    return s[None]


@functools.cache
def highway_episode():
    """The always-keep plan in the first of seeds 0.. whose funnels C fails, with a rollout
    without and with a uniform random disturbance."""
    evaluator = PolicyCostFactory(HIGHWAY)()
    batch = evaluator.batch(np.arange(30))
    plan = planner.plan(keep_scores, HIGHWAY, batch, evaluator.library, evaluator.funnels)
    C = HIGHWAY.funnel_sequence_cost(plan, batch, evaluator.funnels).cost[0]
    env = int(np.flatnonzero(C > 0)[0])
    horizon = plan.num_decisions * plan.duration
    bound = evaluator.disturbance_box.half_widths
    signals = {
        "none": dist.zero(1, len(bound), horizon),
        "uniform": dist.uniform_random(1, bound, horizon, 0.5, np.random.default_rng(1)),
    }
    ep = make_episode(HIGHWAY, batch, plan, evaluator.funnels, signals, environment=env)
    return ep, batch, plan, C[env]


def inside_funnels(ep, label: str) -> bool:
    """Whether every sample of rollout ``label`` lies in its interval's box (the samples on a
    grid time in both neighbours' boxes is not needed: the one it closes is checked)."""
    states = ep.rollouts[label].states
    n_f = ep.funnel_lo.shape[-1]
    ratio = round((len(ep.times) - 1) / (len(ep.funnel_times) - 1))
    for m in range(ep.num_primitives):
        k = np.maximum(np.arange(len(ep.times)) - 1, 0) // ratio  # sample s in interval k
        x = states[m, :, :n_f]
        if np.any(x < ep.funnel_lo[m, k] - 1e-9) or np.any(x > ep.funnel_hi[m, k] + 1e-9):
            return False
    return True


def test_box_mesh_has_every_corner_and_refuses_bad_boxes():
    lo = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]])
    hi = np.array([[1.0, 1.0, 1.0], [2.0, 4.0, 6.0]])
    vertices, faces = meshcat_scene.box_mesh(lo, hi)
    assert vertices.shape == (3, 16) and faces.shape == (3, 24)
    for b in range(2):
        corners = {tuple(v) for v in vertices[:, 8 * b : 8 * b + 8].T}
        expected = {(x, y, z) for x in (lo[b, 0], hi[b, 0]) for y in (lo[b, 1], hi[b, 1])
                    for z in (lo[b, 2], hi[b, 2])}  # fmt: skip
        assert corners == expected
        assert faces[:, 12 * b : 12 * b + 12].min() == 8 * b
        assert faces[:, 12 * b : 12 * b + 12].max() == 8 * b + 7
    # Every box's 12 triangles cover its 6 faces: each edge-adjacent pair of corners is shared.
    area = 0.0
    for tri in faces[:, :12].T:
        a, b, c = vertices[:, tri].T
        area += 0.5 * np.linalg.norm(np.cross(b - a, c - a))
    assert area == pytest.approx(6.0)
    with pytest.raises(ValueError, match="box 1 has hi < lo"):
        meshcat_scene.box_mesh(lo, hi - [[0, 0, 0], [0, 3, 0]])
    with pytest.raises(ValueError, match="finite"):
        meshcat_scene.box_mesh(lo * np.nan, hi)


def test_recording_frames_span_the_samples():
    times = np.linspace(0.0, 2.0, 513)
    frames = meshcat_scene.recording_frames(times, 16.0)
    assert frames[0] == 0 and frames[-1] == 512 and len(frames) == 33
    np.testing.assert_allclose(np.diff(times[frames]), 1 / 16, atol=1 / 512)
    with pytest.raises(ValueError, match="fps"):
        meshcat_scene.recording_frames(times, 0.0)
    with pytest.raises(ValueError, match="increasing"):
        meshcat_scene.recording_frames(times[::-1], 16.0)


def test_highway_episode_is_what_the_costs_score():
    ep, batch, plan, C = highway_episode()
    assert ep.funnel_cost == pytest.approx(C) and C > 0
    # C's per-primitive test: the first failed funnel is where the cost stops counting.
    assert ep.funnel_completed == int(np.argmax(ep.funnel_failed))
    assert ep.num_primitives == plan.num_decisions
    # The Simulator's rollouts start at the plan's initial state and stay in their funnels.
    for label in ("none", "uniform"):
        np.testing.assert_allclose(ep.rollouts[label].states[0, 0, :3], ep.anchors[0], atol=1e-12)
        assert inside_funnels(ep, label), label
        assert ep.rollout_cost(label) <= ep.funnel_cost
    np.testing.assert_allclose(ep.path()[0], ep.nominal[0, 0])
    assert len(ep.path()) == len(ep.global_times()) == ep.num_primitives * (len(ep.times) - 1) + 1


def test_inside_funnels_catches_a_rollout_outside():
    ep, *_ = highway_episode()
    states = ep.rollouts["uniform"].states
    saved = states[3, 100, 1]
    states[3, 100, 1] = ep.funnel_hi[3, :, 1].max() + 0.01
    try:
        assert not inside_funnels(ep, "uniform")
    finally:
        states[3, 100, 1] = saved


def test_highway_page_records_the_rollout_and_colours_funnels_by_C(tmp_path):
    ep, batch, *_ = highway_episode()
    page = scenes.write_episode_html(tmp_path / "ep.html", HIGHWAY, batch, ep, fps=8.0)
    html = (tmp_path / "ep.html").read_text()
    assert page.bytes == len(html.encode()) and 1e6 < page.bytes < 2e7
    commands = page_commands(html)
    objects = {c["path"]: c for c in commands if c["type"] == "set_object"}
    funnel_paths = sorted(p for p in objects if "/funnels/" in p)
    assert len(funnel_paths) == ep.num_primitives
    for path, failed in zip(funnel_paths, ep.funnel_failed, strict=True):
        colour = objects[path]["object"]["materials"][0]["color"]
        want = meshcat_scene.FUNNEL_FAILED if failed else meshcat_scene.FUNNEL_OK
        rgb = [int(255 * v) for v in (want.r(), want.g(), want.b())]  # Drake truncates
        assert colour == (rgb[0] << 16) + (rgb[1] << 8) + rgb[2], path
    assert sum("/traffic/" in p for p in objects) == batch.vehicle_y.shape[1]

    (animation,) = [c for c in commands if c["type"] == "set_animation"]
    tracks = {a["path"]: a["clip"] for a in animation["animations"]}
    ego = {t["name"]: t["keys"] for t in tracks["/drake/ego"]["tracks"]}
    positions = ego[".position"]
    fps = tracks["/drake/ego"]["fps"]
    assert (
        len(positions) == page.frames == len(meshcat_scene.recording_frames(ep.global_times(), 8.0))
    )
    final = ep.path("none")[-1]
    assert positions[-1]["time"] == pytest.approx(ep.global_times()[-1] * fps)
    np.testing.assert_allclose(positions[-1]["value"], [final[0], final[1], 0.75], atol=1e-9)
    w, x, y, z = ego[".quaternion"][-1]["value"][3], *ego[".quaternion"][-1]["value"][:3]
    assert (x, y) == pytest.approx((0.0, 0.0), abs=1e-12)
    assert 2 * np.arctan2(z, w) == pytest.approx(final[2], abs=1e-9)
    # The traffic ends where the batch puts it at the episode's last time.
    last = {t["name"]: t["keys"] for t in tracks["/drake/traffic/00"]["tracks"]}[".position"][-1]
    xy = batch.vehicle_xy(ep.global_times()[-1])[ep.environment, 0]
    np.testing.assert_allclose(last["value"][:2], xy, atol=1e-9)


def test_highway_gif_has_one_frame_per_step(tmp_path):
    ep, batch, *_ = highway_episode()
    info = write_highway_gif(tmp_path / "ep.gif", ep, batch, fps=2.0)
    with Image.open(tmp_path / "ep.gif") as gif:
        assert gif.n_frames == info["frames"] == int(ep.global_times()[-1] * 2) + 1


def test_bad_input_is_refused_by_name(tmp_path):
    ep, batch, plan, _ = highway_episode()
    evaluator = PolicyCostFactory(HIGHWAY)()
    with pytest.raises(ValueError, match="environment must be an index"):
        make_episode(HIGHWAY, batch, plan, evaluator.funnels, environment=len(batch))
    blocked = Plan(np.full_like(plan.decisions, -1), plan.anchors, plan.names, plan.duration)
    with pytest.raises(ValueError, match="no primitive was composable"):
        make_episode(HIGHWAY, batch, blocked, evaluator.funnels)
    two = dist.zero(2, 3, 20.0)
    with pytest.raises(ValueError, match="'w' must be one signal"):
        make_episode(HIGHWAY, batch, plan, evaluator.funnels, {"w": two})
    with pytest.raises(ValueError, match="theta .* and p .* must agree"):
        scenes.posterior_scenes(PolicyCostFactory(HIGHWAY), np.zeros((3, 5)), [1.0], [0], tmp_path)
    with pytest.raises(ValueError, match="no rollout 'gusty'; the episode has"):
        highway.draw_episode(meshcat_scene.start_meshcat(), ep, batch, rollout="gusty")
    with pytest.raises(ValueError, match="forest drawing needs a forest episode"):
        forest.draw_episode(meshcat_scene.start_meshcat(), ep, batch)
    other = HIGHWAY.environments([ep.seed + 1])
    with pytest.raises(ValueError, match="the batch has seed none there"):
        highway.draw_episode(meshcat_scene.start_meshcat(), ep, other)


def test_gym_env_draws_the_last_primitives_funnel():
    env = gym.make("drake_funnels/HighwayFunnels-v0", render_mode="rgb_array")
    env.reset(seed=3)
    env.step(1)  # keep
    with_funnel = env.render().astype(int)
    env.unwrapped.show_funnel = False
    without = env.render().astype(int)
    changed = np.any(with_funnel != without, axis=-1)
    assert changed.sum() > 500
    # The overlay tints the road green (the funnel test passes "keep" here) on the ego's lane
    # rows, behind the ego (the last primitive ends where the ego is).
    rows, cols = np.nonzero(changed)
    tint = (with_funnel - without)[changed]
    assert np.mean(tint[:, 1]) > np.mean(tint[:, 0]) + 5
    height, width = changed.shape
    assert cols.max() <= 0.3 * width + 20 and abs(rows.mean() - height / 2) < height / 2


def test_forest_episode_page_has_the_field_and_the_flight(tmp_path):
    scenario = ForestScenario()
    evaluator = PolicyCostFactory(scenario)()
    batch = evaluator.batch([3])
    names = evaluator.names
    straight = names.index("x+0.0")
    scores = functools.partial(keep_scores, choice=straight, num=len(names))
    plan = planner.plan(scores, scenario, batch, evaluator.library, evaluator.funnels, K=3)
    bound = evaluator.disturbance_box.half_widths
    w = {"bang_bang": dist.bang_bang(1, bound, 3.0, 0.5, np.random.default_rng(0))}
    ep = make_episode(scenario, batch, plan, evaluator.funnels, w)
    assert inside_funnels(ep, "bang_bang")
    page = scenes.write_episode_html(tmp_path / "forest.html", scenario, batch, ep)
    commands = page_commands((tmp_path / "forest.html").read_text())
    objects = [c["path"] for c in commands if c["type"] == "set_object"]
    assert sum("/trees/" in p for p in objects) == batch.num_obstacles
    assert sum("/funnels/" in p for p in objects) == 3
    (animation,) = [c for c in commands if c["type"] == "set_animation"]
    (drone,) = [a["clip"] for a in animation["animations"] if a["path"] == "/drake/drone"]
    keys = {t["name"]: t["keys"] for t in drone["tracks"]}[".position"]
    assert len(keys) == page.frames
    np.testing.assert_allclose(keys[-1]["value"], ep.path("bang_bang")[-1, :3], atol=1e-9)
    json.dumps(page.__dict__)  # the index the report stage writes is JSON
