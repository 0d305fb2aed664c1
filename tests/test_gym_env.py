"""drake_funnels/HighwayFunnels-v0: the gymnasium view over HighwayBatch."""

from __future__ import annotations

import subprocess
import sys
import unittest
from dataclasses import replace
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env

import drake_funnels.scenarios  # noqa: F401  (registers the environment)
from drake_funnels.scenarios import HIGHWAY_ENV_ID
from drake_funnels.scenarios.gym_env import ACTIONS, HighwayFunnelsEnv
from drake_funnels.scenarios.highway import HighwayBatch, HighwayScenarioConfig
from drake_funnels.scenarios.observations import nearest_vehicle_observation

CONFIG = HighwayScenarioConfig()


def _seed_with_ego_lane(lane: int) -> int:
    batch = HighwayBatch.from_seeds(np.arange(50))
    return int(batch.seeds[np.flatnonzero(batch.ego_lane == lane)[0]])


class TestRegistration(unittest.TestCase):
    def test_import_does_not_load_pygame(self):
        code = (
            "import sys, drake_funnels.scenarios, gymnasium;"
            "assert 'drake_funnels/HighwayFunnels-v0' in gymnasium.registry;"
            "assert 'pygame' not in sys.modules, 'pygame imported';"
            "assert 'highway_env' not in sys.modules, 'highway_env imported'"
        )
        subprocess.run([sys.executable, "-c", code], check=True)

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
