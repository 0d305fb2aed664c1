"""drake_funnels/HighwayFunnels-v0: the gymnasium view over HighwayBatch."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import unittest
from dataclasses import replace
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env

import drake_funnels
from drake_funnels import HIGHWAY_ENV_ID
from drake_funnels.scenarios.highway.gym_env import ACTIONS, HighwayFunnelsEnv
from drake_funnels.scenarios.highway.observations import nearest_vehicle_observation
from drake_funnels.scenarios.highway.traffic import HighwayBatch, HighwayScenarioConfig

CONFIG = HighwayScenarioConfig()


def _seed_with_ego_lane(lane: int) -> int:
    batch = HighwayBatch.from_seeds(np.arange(50))
    return int(batch.seeds[np.flatnonzero(batch.ego_lane == lane)[0]])


def _run_python(code: str) -> subprocess.CompletedProcess:
    """Runs ``code`` in a fresh interpreter."""
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)


def _keep_until_done(env) -> tuple[int, float]:
    """Steps "keep" until the episode ends: (steps, return)."""
    steps, total, terminated = 0, 0.0, False
    while not terminated:
        _, reward, terminated, _, _ = env.step(1)
        steps, total = steps + 1, total + reward
    return steps, total


class TestRegistration(unittest.TestCase):
    def test_import_drake_funnels_registers_lightly(self):
        code = """
import sys
import drake_funnels
import gymnasium
assert "drake_funnels/HighwayFunnels-v0" in gymnasium.registry, "not registered"
import drake_funnels.scenarios
import drake_funnels.scenarios.base
heavy = {m.split(".")[0] for m in sys.modules} & {"pydrake", "torch", "highway_env", "pygame"}
assert not heavy, f"imported {sorted(heavy)}"
gymnasium.register_envs(drake_funnels)
env = gymnasium.make("drake_funnels:drake_funnels/HighwayFunnels-v0")
obs, info = env.reset(seed=3)
assert obs.shape == (10,) and info["seed"] == 3
"""
        result = _run_python(code)
        self.assertEqual(result.returncode, 0, result.stderr)

    def test_module_prefix_imports_drake_funnels(self):
        code = """
import gymnasium
assert "drake_funnels/HighwayFunnels-v0" not in gymnasium.registry
env = gymnasium.make("drake_funnels:drake_funnels/HighwayFunnels-v0", config={"num_observed": 3})
assert env.observation_space.shape == (6,), env.observation_space
"""
        result = _run_python(code)
        self.assertEqual(result.returncode, 0, result.stderr)

    def test_register_envs(self):
        gym.register_envs(drake_funnels)
        self.assertIn(HIGHWAY_ENV_ID, gym.registry)
        self.assertEqual(
            gym.registry[HIGHWAY_ENV_ID].entry_point,
            "drake_funnels.scenarios.highway.gym_env:HighwayFunnelsEnv",
        )
        env = gym.make("drake_funnels:" + HIGHWAY_ENV_ID)
        self.assertEqual(env.spec.id, HIGHWAY_ENV_ID)
        self.assertIsInstance(env.unwrapped, HighwayFunnelsEnv)
        spec = gym.registry[HIGHWAY_ENV_ID]
        drake_funnels.register_envs()  # a second registration leaves the first
        self.assertIs(gym.registry[HIGHWAY_ENV_ID], spec)
        env.close()

    def test_make(self):
        env = gym.make(HIGHWAY_ENV_ID)
        self.assertIsInstance(env.unwrapped, HighwayFunnelsEnv)
        self.assertEqual(env.observation_space.shape, (10,))
        self.assertEqual(env.action_space, gym.spaces.Discrete(3))
        self.assertEqual(ACTIONS, ("left", "keep", "right"))
        env.close()


class TestEpisode(unittest.TestCase):
    def setUp(self):
        self.env = gym.make(HIGHWAY_ENV_ID)

    def tearDown(self):
        self.env.close()

    def test_reset_is_deterministic_and_seeded(self):
        obs_a, info_a = self.env.reset(seed=17)
        obs_b, info_b = gym.make(HIGHWAY_ENV_ID).reset(seed=17)
        np.testing.assert_array_equal(obs_a, obs_b)
        self.assertEqual(info_a["seed"], 17)
        obs_c, _ = self.env.reset(seed=18)
        self.assertFalse(np.array_equal(obs_a, obs_c))
        # The observation is the batched one for that seed's environment.
        batch = HighwayBatch.from_seeds([17])
        expected = nearest_vehicle_observation(batch.ego_start_xy, batch.vehicle_xy(0.0), CONFIG)
        np.testing.assert_array_equal(obs_a, expected[0])
        self.assertTrue(self.env.observation_space.contains(obs_a))

    def test_step_types(self):
        self.env.reset(seed=2)
        obs, reward, terminated, truncated, info = self.env.step(1)
        self.assertIsInstance(obs, np.ndarray)
        self.assertEqual(obs.shape, (10,))
        self.assertEqual(obs.dtype, np.float64)
        self.assertIsInstance(reward, float)
        self.assertIsInstance(terminated, bool)
        self.assertIsInstance(truncated, bool)
        self.assertFalse(truncated)
        self.assertEqual(info["time"], 2.0)
        self.assertIn(reward, (0.0, 0.1))
        self.assertEqual(info["crashed"], reward == 0.0)

    def test_empty_road_full_episode(self):
        env = gym.make(HIGHWAY_ENV_ID, config=replace(CONFIG, num_vehicles=0))
        env.reset(seed=_seed_with_ego_lane(2))
        total, terminated, steps = 0.0, False, 0
        actions = [0, 2, 2, 0, 1, 1, 0, 0, 2, 1]  # stays within lanes 1..4
        while not terminated:
            obs, reward, terminated, _, info = env.step(actions[steps])
            total += reward
            steps += 1
            np.testing.assert_array_equal(obs[:2], info["ego_pose"][:2])  # the ego's own row
            np.testing.assert_array_equal(obs[2:], [100.0, 0.0] * 4)  # nobody seen: sentinels
        self.assertEqual(steps, 10)
        self.assertAlmostEqual(total, 1.0, places=12)
        self.assertFalse(info["crashed"])
        np.testing.assert_allclose(info["ego_pose"], [200.0, 8.0 + 4.0 * 1, 0.0], atol=1e-12)
        with self.assertRaisesRegex(RuntimeError, "terminated"):
            env.unwrapped.step(1)

    def test_leaving_the_road_terminates(self):
        env = gym.make(HIGHWAY_ENV_ID, config=replace(CONFIG, num_vehicles=0))
        env.reset(seed=_seed_with_ego_lane(4))
        _, reward, terminated, _, info = env.step(0)  # "left" from the leftmost lane
        self.assertTrue(terminated)
        self.assertTrue(info["crashed"])
        self.assertEqual(reward, 0.0)

    def test_collision_with_a_vehicle_terminates(self):
        # A stopped car 15 m ahead in the ego's lane: "keep" hits it during the first primitive.
        config = replace(CONFIG, num_vehicles=0)
        env = gym.make(HIGHWAY_ENV_ID, config=config)
        env.reset(seed=0)
        inner = env.unwrapped
        lane = int(inner.batch.ego_lane[0])
        inner.batch = HighwayBatch(
            replace(config, num_vehicles=1),
            inner.batch.seeds,
            inner.batch.ego_lane,
            np.array([[lane]]),
            np.array([[15.0]]),
            np.zeros((1, 1, config.num_speed_segments)),
        )
        _, reward, terminated, _, info = env.step(1)
        self.assertTrue(terminated and info["crashed"])
        self.assertEqual(reward, 0.0)

    def test_check_env(self):
        check_env(gym.make(HIGHWAY_ENV_ID, render_mode="rgb_array").unwrapped)


class TestConfig(unittest.TestCase):
    def test_default_config_is_the_scenario(self):
        defaults = HighwayFunnelsEnv.default_config()
        self.assertEqual(defaults, dataclasses.asdict(CONFIG))
        defaults["num_vehicles"] = 0  # a fresh dict each call
        self.assertEqual(HighwayFunnelsEnv.default_config()["num_vehicles"], 12)
        env = HighwayFunnelsEnv(config=HighwayFunnelsEnv.default_config())
        self.assertEqual(env.config, CONFIG)

    def test_dict_and_instance_agree(self):
        env_dict = gym.make(HIGHWAY_ENV_ID, config={"num_vehicles": 3, "speed_range": [1.0, 5.0]})
        config = env_dict.unwrapped.config
        self.assertEqual(config, replace(CONFIG, num_vehicles=3, speed_range=(1.0, 5.0)))
        hash(config)  # lists become tuples, the frozen config stays hashable
        env_instance = gym.make(HIGHWAY_ENV_ID, config=config)
        np.testing.assert_array_equal(env_dict.reset(seed=4)[0], env_instance.reset(seed=4)[0])
        self.assertEqual(env_dict.unwrapped.batch.initial_x.shape, (1, 3))

    def test_num_primitives_sets_episode_length(self):
        env = gym.make(HIGHWAY_ENV_ID, config={"num_vehicles": 0, "num_primitives": 4})
        env.reset(seed=_seed_with_ego_lane(2))
        steps, total = _keep_until_done(env)
        self.assertEqual(steps, 4)
        self.assertAlmostEqual(total, 1.0, places=12)
        # The ego's x bound is ego_speed * horizon + sensor_range.
        self.assertEqual(env.observation_space.high[0], 10.0 * 8.0 + 50.0)
        self.assertEqual(gym.make(HIGHWAY_ENV_ID).observation_space.high[0], 10.0 * 20.0 + 50.0)

    def test_num_observed_sets_observation_space(self):
        env = gym.make(HIGHWAY_ENV_ID, config={"num_observed": 3})
        self.assertEqual(env.observation_space.shape, (6,))
        obs, _ = env.reset(seed=17)
        batch = HighwayBatch.from_seeds([17])
        config = replace(CONFIG, num_observed=3)
        expected = nearest_vehicle_observation(batch.ego_start_xy, batch.vehicle_xy(0.0), config)
        np.testing.assert_array_equal(obs, expected[0])
        self.assertTrue(env.observation_space.contains(obs))

    def test_unknown_key_raises_naming_it(self):
        pattern = r"unknown HighwayFunnelsEnv config key 'num_cars'; valid keys: num_lanes, "
        with self.assertRaisesRegex(ValueError, pattern):
            gym.make(HIGHWAY_ENV_ID, config={"num_cars": 3})
        with self.assertRaisesRegex(ValueError, r"'vehicles_count' \(highway-env's; here num_"):
            HighwayFunnelsEnv(config={"vehicles_count": 3})
        env = HighwayFunnelsEnv()
        with self.assertRaisesRegex(ValueError, "'num_cars'.*far_away_sentinel"):
            env.configure({"num_vehicles": 0, "num_cars": 3})
        self.assertEqual(env.config, CONFIG)  # nothing merged
        with self.assertRaisesRegex(TypeError, "dict"):
            HighwayFunnelsEnv(config=[("num_vehicles", 0)])

    def test_configure_takes_effect_at_next_reset(self):
        env = gym.make(HIGHWAY_ENV_ID, config={"num_vehicles": 0})
        inner = env.unwrapped
        inner.configure({"num_observed": 3})  # before the first reset: at once
        self.assertEqual(env.observation_space.shape, (6,))
        env.reset(seed=_seed_with_ego_lane(2))
        env.step(1)
        inner.configure({"num_primitives": 3})
        inner.configure({"num_observed": 4})  # merged into the pending one
        self.assertEqual(inner.config.num_primitives, 10)  # the running episode's
        self.assertEqual(env.observation_space.shape, (6,))
        steps, _ = _keep_until_done(env)
        self.assertEqual(steps, 9)
        obs, _ = env.reset(seed=_seed_with_ego_lane(2))
        self.assertEqual(
            inner.config, replace(CONFIG, num_vehicles=0, num_primitives=3, num_observed=4)
        )
        self.assertEqual(obs.shape, (8,))
        self.assertEqual(env.observation_space.shape, (8,))
        steps, total = _keep_until_done(env)
        self.assertEqual(steps, 3)
        self.assertAlmostEqual(total, 1.0, places=12)
        inner.configure(replace(CONFIG, num_vehicles=1))  # a whole scenario replaces it
        env.reset(seed=0)
        self.assertEqual(inner.config, replace(CONFIG, num_vehicles=1))

    def test_configure_refuses_what_the_library_does_not_match(self):
        env = HighwayFunnelsEnv()
        env.reset(seed=0)
        with self.assertRaisesRegex(ValueError, "lasts 2.0 s, the scenario's primitives 1.0 s"):
            env.configure({"primitive_duration": 1.0})
        with self.assertRaisesRegex(ValueError, r"lane_width give \(20.0, 3.5\)"):
            env.configure({"lane_width": 3.5})
        with self.assertRaisesRegex(ValueError, r"give \(10.0, 4.0\)"):
            env.configure({"ego_speed": 5.0})
        with self.assertRaisesRegex(ValueError, "num_primitives must be an integer >= 1"):
            env.configure({"num_primitives": 0})
        env.reset(seed=0)
        self.assertEqual(env.config, CONFIG)


class TestObservationLayout(unittest.TestCase):
    def test_kinematics_table(self):
        env = HighwayFunnelsEnv()
        self.assertEqual(env.observation_features, ("x", "y"))
        obs, info = env.reset(seed=17)
        for _ in range(2):
            table = obs.reshape(CONFIG.num_observed, len(env.observation_features))
            np.testing.assert_array_equal(table[0], info["ego_pose"][:2])  # the ego row first
            dist = np.hypot(*table[1:].T)  # the others relative to it, nearest first
            self.assertTrue(np.all(np.diff(dist) >= 0), dist)
            self.assertLess(dist[0], CONFIG.sensor_range)  # someone is seen
            obs, _, _, _, info = env.step(1)


class TestRender(unittest.TestCase):
    def test_rgb_array_of_configured_size(self):
        env = gym.make(HIGHWAY_ENV_ID, render_mode="rgb_array", screen_width=320, screen_height=120)
        env.reset(seed=5)
        image = env.render()
        self.assertEqual(image.shape, (120, 320, 3))
        self.assertEqual(image.dtype, np.uint8)
        ego_pixels = np.all(image == (50, 200, 0), axis=-1)
        self.assertGreater(ego_pixels.sum(), 20)  # the ego is drawn, in green
        env.step(1)
        self.assertFalse(np.array_equal(env.render(), image))  # the traffic moved
        env.close()


class TestLibrary(unittest.TestCase):
    def test_mismatched_primitive_duration_raises(self):
        def primitive(name):
            return SimpleNamespace(
                name=name,
                duration=1.0,
                end_displacement=np.zeros(3),
                nominal_state=lambda t: np.zeros((np.size(t), 3)),
            )

        library = {name: primitive(name) for name in ACTIONS}
        with self.assertRaisesRegex(ValueError, "1.0"):
            HighwayFunnelsEnv(library=library)


if __name__ == "__main__":
    unittest.main()
