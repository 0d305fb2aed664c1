"""The forest's user-facing views: ``drake_funnels/ForestFunnels-v0`` and the Fig. 1 script.

Budget: ~60 s with the drone's funnel library in the disk cache (the batched twin, ~20 s, and
the Fig. 1 script's two Simulator rollouts take most of it). Without the cache the first
``funnel_library()`` computes it (~5 min on two cores).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env

import drake_funnels
from drake_funnels.scenarios.forest import costs
from drake_funnels.scenarios.forest.field import ForestBatch, ForestConfig
from drake_funnels.scenarios.forest.gym_env import CYLINDER_RGB, ForestFunnelsEnv
from drake_funnels.scenarios.forest.scenario import ForestScenario
from drake_funnels.visualization.browser import page_commands

DIAGRAMS = Path(__file__).resolve().parents[1] / "diagrams"
STRAIGHT = "x+0.0"


@pytest.fixture(scope="module")
def scenario():
    return ForestScenario()


@pytest.fixture(scope="module")
def funnels(scenario):
    return scenario.robot.funnel_library()


def one_cylinder(x: float, y: float, r: float) -> ForestBatch:
    """A hand-built field: one cylinder at (x, y) [m] of radius r [m]."""
    return ForestBatch.from_obstacles([[x, y]], [r])


def run(env: ForestFunnelsEnv, actions) -> list[tuple]:
    """(reward, terminated, truncated, info) of each step, stopping at the episode's end."""
    out = []
    for a in actions:
        _, reward, terminated, truncated, info = env.step(a)
        out.append((reward, terminated, truncated, info))
        if terminated or truncated:
            break
    return out


def test_registered_env_has_the_scenarios_spaces(scenario):
    env = gymnasium.make(drake_funnels.FOREST_ENV_ID)
    forest = env.unwrapped
    assert isinstance(forest, ForestFunnelsEnv)
    names = tuple(p.name for p in scenario.robot.primitive_library())
    assert forest.names == names and len(names) == 7
    assert env.action_space == spaces.Discrete(7)
    assert env.observation_space == spaces.Box(0.0, 1.0, (50, 50), np.float32)
    obs, info = env.reset(seed=2)
    assert env.observation_space.contains(obs)
    assert np.array_equal(info["anchor"], scenario.config.start) and info["k"] == 0
    # the observation is the scenario's depth image at the start
    batch = scenario.environments([2])
    expected = scenario.observe(batch, scenario.start_poses(batch)[None], 0.0)[0, 0]
    assert np.array_equal(obs, expected.reshape(50, 50).astype(np.float32))
    check_env(forest, skip_render_check=True)


def test_reset_and_step_are_deterministic_for_a_seed(scenario, funnels):
    actions = [3, 4, 2, 3, 5, 1, 3, 3, 0, 6, 3, 3, 3, 3]
    runs = []
    for _ in range(2):
        env = ForestFunnelsEnv(scenario, funnels)
        obs, _ = env.reset(seed=11)
        steps = run(env, actions)
        runs.append((obs, steps, env.plan()))
    (obs_a, steps_a, plan), (obs_b, steps_b, _) = runs
    assert np.array_equal(obs_a, obs_b)
    assert len(steps_a) == len(steps_b)
    for a, b in zip(steps_a, steps_b, strict=True):
        assert a[:3] == b[:3]  # reward, terminated, truncated
        ia, ib = a[3], b[3]
        assert (ia["k"], ia["funnel_failed"]) == (ib["k"], ib["funnel_failed"])
        assert np.array_equal(ia["anchor"], ib["anchor"])
    # the return is k / K of the scenario's funnel-sequence cost of the executed primitives
    k = steps_a[-1][3]["k"]
    batch = scenario.environments([11])
    cost = scenario.funnel_sequence_cost(plan, batch, funnels)
    assert int(cost.completed[0, 0]) == k
    assert sum(s[0] for s in steps_a) == pytest.approx(k / scenario.num_decisions)
    other = ForestFunnelsEnv(scenario, funnels).reset(seed=12)[0]
    assert not np.array_equal(obs_a, other)


def test_straight_flight_into_a_cylinder_ends_at_its_decision(scenario, funnels):
    config = ForestConfig()
    y, r = 5.6, 0.2
    # The straight primitive's funnel stays within 0.05 m of its 1 m segment along y and its
    # disc reaches at most 0.01 m beyond the disc's radius, so its funnel at decision m meets
    # the cylinder exactly when m + 1 + 0.06 > y - r - R, i.e. first at m = floor(y - r - R).
    f = funnels[STRAIGHT]
    assert f.interval_lo[:, 1].min() > -0.05 and f.interval_hi[:, 1].max() < 1.05
    bodies = costs.FunnelBodies.from_library(funnels, [STRAIGHT], config)
    assert bodies.reach_h.max() < config.body_radius + 0.01
    k_hit = int(np.floor(y - r - config.body_radius))
    assert k_hit == 5

    env = ForestFunnelsEnv(scenario, funnels, field=one_cylinder(0.0, y, r))
    a = env.names.index(STRAIGHT)
    env.reset(seed=0)
    steps = run(env, [a] * scenario.num_decisions)
    assert len(steps) == k_hit + 1
    for m, (reward, terminated, truncated, info) in enumerate(steps[:-1]):
        assert reward == pytest.approx(1 / scenario.num_decisions)
        assert not (terminated or truncated or info["funnel_failed"])
        assert info["k"] == m + 1
    reward, terminated, truncated, info = steps[-1]
    assert terminated and not truncated and reward == 0.0
    assert info["funnel_failed"] and info["composable"] and info["k"] == k_hit
    assert info["primitive"] == STRAIGHT and info["seed"] == -1
    assert np.allclose(info["anchor"], [0.0, k_hit + 1.0, config.start[2]])
    with pytest.raises(RuntimeError, match="reset"):
        env.step(a)

    # The same cylinder 1.5 m aside: nothing fails, the episode is truncated after K.
    env = ForestFunnelsEnv(scenario, funnels, field=one_cylinder(1.5, y, r))
    env.reset(seed=0)
    steps = run(env, [a] * scenario.num_decisions)
    assert len(steps) == scenario.num_decisions
    assert steps[-1][2] and not steps[-1][1] and steps[-1][3]["k"] == scenario.num_decisions
    assert sum(s[0] for s in steps) == pytest.approx(1.0)


def test_rgb_array_frame_shows_the_field(scenario, funnels):
    env = ForestFunnelsEnv(
        scenario, funnels, field=one_cylinder(0.0, 5.6, 0.3), render_mode="rgb_array"
    )
    env.reset(seed=0)
    width, height = env.render_size
    first = env.render()
    run(env, [3, 4, 2])
    frame = env.render()
    for image in (first, frame):
        assert image.shape == (height, width, 3) and image.dtype == np.uint8
        cylinder = np.all(image == np.array(CYLINDER_RGB, dtype=np.uint8), axis=-1)
        # the disc of radius 0.3 m is ~20 px across at this size
        assert cylinder.sum() > 100
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 50
    assert not np.array_equal(first, frame)  # the funnels and the path were drawn


def test_bad_input_raises_clear_errors(scenario, funnels):
    env = ForestFunnelsEnv(scenario, funnels)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)
    env.reset(seed=0)
    for bad in (7, -1):
        with pytest.raises(ValueError, match=r"0\.\.6"):
            env.step(bad)
    for bad in (2.5, "x+0.0", True, None):
        with pytest.raises(TypeError, match="integer"):
            env.step(bad)
    assert env.step(np.int64(3))[4]["k"] == 1  # a numpy integer is an action
    with pytest.raises(ValueError, match="render_mode"):
        ForestFunnelsEnv(scenario, funnels, render_mode="human")
    with pytest.raises(ValueError, match="disturbance"):
        ForestFunnelsEnv(scenario, funnels, disturbance="gusts")
    two = ForestBatch.from_obstacles(np.zeros((2, 1, 2)) + [0.0, 5.0], np.full((2, 1), 0.1))
    with pytest.raises(ValueError, match="exactly one field"):
        ForestFunnelsEnv(scenario, funnels, field=two)
    other = ForestBatch.from_obstacles([[0.0, 5.0]], [0.1], ForestConfig(ceiling_z=5.0))
    with pytest.raises(ValueError, match="ForestConfig"):
        ForestFunnelsEnv(scenario, funnels, field=other)
    with pytest.raises(TypeError, match="ForestBatch"):
        ForestFunnelsEnv(scenario, funnels, field=[[0.0, 5.0]])


def test_rollout_completes_at_least_what_the_funnels_do(scenario, funnels):
    env = ForestFunnelsEnv(scenario, funnels, field=one_cylinder(0.1, 5.6, 0.2), rollout=True)
    _, info = env.reset(seed=4)
    assert info["rollout_k"] == 0 and not info["rollout_failed"]
    steps = run(env, [3, 4, 3, 2, 3, 3, 3, 3])
    names = env.names
    for m, (_, _, _, info) in enumerate(steps):
        # the simulated state ends in the funnel's last box, placed at the primitive's anchor
        f = funnels[names[env.decisions[m]]]
        assert info["rollout_k"] >= info["k"]  # c <= C
        if m == len(steps) - 1:
            local = info["state"] - np.concatenate([env.anchors[m], np.zeros(9)])
            assert f.contains(f.times[-1], local)
    # the undisturbed twin's path is not the disturbed one's
    plain = ForestFunnelsEnv(
        scenario, funnels, field=one_cylinder(0.1, 5.6, 0.2), rollout=True, disturbance="none"
    )
    plain.reset(seed=4)
    plain_steps = run(plain, [3, 4, 3])
    assert not np.allclose(plain_steps[-1][3]["state"], steps[2][3]["state"], atol=1e-6)


def test_quadrotor_forest_script_writes_the_figure(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location(
        "quadrotor_forest", DIAGRAMS / "quadrotor_forest.py"
    )
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    result = script.main(["--out", str(tmp_path), "--seed", "3", "--depth-images", "3"])
    printed = capsys.readouterr().out
    png = result["png"]
    assert png == tmp_path / "quadrotor_forest.png" and str(png) in printed
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 50_000
    completed = result["completed"]
    assert set(completed) == {"funnel", "undisturbed", "disturbed"}
    assert 0 <= completed["funnel"] <= 14
    assert completed["undisturbed"] >= completed["funnel"]  # c <= C
    assert completed["disturbed"] >= completed["funnel"]
    assert result["escapes"] == 0
    assert len(result["decisions"]) == 14
    # The Meshcat page of the same flight: one funnel per decision, the drone recorded.
    html = result["html"]
    assert html == tmp_path / "quadrotor_forest.html" and str(html) in printed
    commands = page_commands(html.read_text())
    objects = [c["path"] for c in commands if c["type"] == "set_object"]
    assert sum("/funnels/" in p for p in objects) == len(result["decisions"])
    (animation,) = [c for c in commands if c["type"] == "set_animation"]
    assert [a["path"] for a in animation["animations"]] == ["/drake/drone"]
