"""The highway scenario: batched traffic against highway-env, observations, geometry."""

from __future__ import annotations

import unittest
from dataclasses import replace

import numpy as np
from highway_env import utils as he_utils
from highway_env.road.lane import StraightLane
from highway_env.vehicle.kinematics import Vehicle

from drake_funnels.robots import car
from drake_funnels.scenarios.highway import highway_env_bridge
from drake_funnels.scenarios.highway.observations import nearest_vehicle_observation
from drake_funnels.scenarios.highway.traffic import (
    HighwayBatch,
    HighwayScenarioConfig,
    footprint_corners,
    footprints_overlap,
    leaves_road,
)

CONFIG = HighwayScenarioConfig()
#: The layout without the ego's own row: all five rows are other vehicles.
OTHERS_ONLY = HighwayScenarioConfig(ego_in_observation=False)


class TestConfig(unittest.TestCase):
    def test_matches_highway_env(self):
        self.assertEqual(CONFIG.vehicle_length, Vehicle.LENGTH)
        self.assertEqual(CONFIG.vehicle_width, Vehicle.WIDTH)
        self.assertEqual(CONFIG.lane_width, StraightLane.DEFAULT_WIDTH)
        self.assertEqual(CONFIG.horizon, 20.0)
        self.assertEqual(CONFIG.num_speed_segments, 20)

    def test_road_geometry_is_highway_envs(self):
        np.testing.assert_array_equal(CONFIG.lane_centers, [0.0, 4.0, 8.0, 12.0, 16.0])
        self.assertEqual(CONFIG.road_y_limits, (-2.0, 18.0))
        road = highway_env_bridge.make_road(HighwayBatch.from_seeds([0]), 0)
        lanes = road.network.graph["0"]["1"]
        self.assertEqual(len(lanes), CONFIG.num_lanes)
        for i, lane in enumerate(lanes):
            self.assertEqual(lane.position(50.0, 0.0)[1], CONFIG.lane_centers[i])
            self.assertEqual(lane.width, CONFIG.lane_width)

    def test_bad_config_raises_naming_value(self):
        with self.assertRaisesRegex(ValueError, "num_vehicles.*-1"):
            HighwayScenarioConfig(num_vehicles=-1)
        with self.assertRaisesRegex(ValueError, r"speed_range.*\(9\.0, 0\.0\)"):
            HighwayScenarioConfig(speed_range=(9.0, 0.0))
        with self.assertRaisesRegex(ValueError, "speed_range"):
            HighwayScenarioConfig(speed_range=(-1.0, 9.0))
        with self.assertRaisesRegex(ValueError, "num_lanes.*2.5"):
            HighwayScenarioConfig(num_lanes=2.5)
        with self.assertRaisesRegex(ValueError, "whole number"):
            HighwayScenarioConfig(speed_switch_period=0.7)
        with self.assertRaisesRegex(ValueError, "far_away_sentinel"):
            HighwayScenarioConfig(far_away_sentinel=(10.0, 0.0))
        with self.assertRaisesRegex(ValueError, "lane_width.*-4"):
            HighwayScenarioConfig(lane_width=-4.0)


class TestBatch(unittest.TestCase):
    def setUp(self):
        self.batch = HighwayBatch.from_seeds([3, 11, 42, 1000])

    def test_shapes_and_ranges(self):
        b, v, s = self.batch, CONFIG.num_vehicles, CONFIG.num_speed_segments
        self.assertEqual(b.speeds.shape, (4, v, s))
        self.assertEqual(b.lanes.shape, (4, v))
        self.assertEqual(b.initial_x.shape, (4, v))
        self.assertTrue(np.all((b.speeds >= 0.0) & (b.speeds <= 9.0)))
        self.assertTrue(np.all((b.lanes >= 0) & (b.lanes < 5)))
        self.assertTrue(np.all((b.ego_lane >= 0) & (b.ego_lane < 5)))
        self.assertGreater(b.initial_x.min(), CONFIG.vehicle_length)  # ahead of the ego
        np.testing.assert_array_equal(b.ego_start_xy[:, 0], 0.0)
        np.testing.assert_array_equal(b.ego_start_xy[:, 1], 4.0 * b.ego_lane)
        with self.assertRaises(ValueError):
            b.speeds[0, 0, 0] = 1.0  # read-only

    def test_speeds_are_uniform_over_range(self):
        speeds = HighwayBatch.from_seeds(np.arange(50)).speeds
        self.assertLess(abs(speeds.mean() - 4.5), 0.1)
        self.assertLess(speeds.min(), 0.05)
        self.assertGreater(speeds.max(), 8.95)

    def test_determinism(self):
        again = HighwayBatch.from_seeds([3, 11, 42, 1000])
        alone = HighwayBatch.from_seeds([42])
        for name in ("ego_lane", "lanes", "initial_x", "speeds"):
            np.testing.assert_array_equal(getattr(again, name), getattr(self.batch, name))
            # An environment depends on its seed only, not on the rest of the batch.
            np.testing.assert_array_equal(getattr(alone, name)[0], getattr(self.batch, name)[2])
        other = HighwayBatch.from_seeds([4, 12, 43, 1001])
        self.assertFalse(np.any(np.all(other.speeds == self.batch.speeds, axis=(1, 2))))
        self.assertFalse(np.any(np.all(other.initial_x == self.batch.initial_x, axis=1)))

    def test_positions_piecewise_linear(self):
        b = self.batch
        np.testing.assert_array_equal(b.positions(0.0), b.initial_x)
        switch_times = np.arange(CONFIG.num_speed_segments + 1) * CONFIG.speed_switch_period
        expected = b.initial_x + np.concatenate(
            [np.zeros((4, CONFIG.num_vehicles, 1)), np.cumsum(b.speeds, axis=-1)], axis=-1
        ).transpose(2, 0, 1)
        np.testing.assert_allclose(b.positions(switch_times), expected, rtol=0, atol=1e-12)
        # Inside segment s the velocity is speeds[..., s].
        t = np.array([3.25, 3.75])
        x = b.positions(t)
        np.testing.assert_allclose((x[1] - x[0]) / 0.5, b.speeds[..., 3], rtol=0, atol=1e-12)
        self.assertEqual(b.positions(t[:, None]).shape, (2, 1, 4, CONFIG.num_vehicles))
        with self.assertRaisesRegex(ValueError, "20.5"):
            b.positions(20.5)
        with self.assertRaisesRegex(ValueError, "t must lie"):
            b.positions(-0.1)

    def test_every_vehicle_stays_in_its_lane(self):
        xy = self.batch.vehicle_xy(np.linspace(0.0, CONFIG.horizon, 41))
        np.testing.assert_array_equal(
            xy[..., 1], np.broadcast_to(4.0 * self.batch.lanes, xy.shape[:-1])
        )

    def test_swept_interval_contains_samples(self):
        rng = np.random.default_rng(0)
        for t0, t1 in [(0.0, 2.0), (2.5, 3.5), (4.0, 4.0), (18.0, 20.0)]:
            lo, hi = self.batch.swept_x_interval(t0, t1)
            x = self.batch.positions(np.concatenate([[t0, t1], rng.uniform(t0, t1, 200)]))
            self.assertTrue(np.all(x >= lo) and np.all(x <= hi))
            # Tight: both bounds are attained.
            np.testing.assert_array_equal(lo, x[0])
            np.testing.assert_array_equal(hi, x[1])
        with self.assertRaisesRegex(ValueError, "t0 <= t1"):
            self.batch.swept_x_interval(3.0, 2.0)

    def test_bad_seeds_raise(self):
        with self.assertRaisesRegex(ValueError, "integers.*1.5"):
            HighwayBatch.from_seeds([1.5, 2.0])
        with self.assertRaisesRegex(ValueError, "non-negative.*-3"):
            HighwayBatch.from_seeds([1, -3])
        with self.assertRaisesRegex(ValueError, "1-d"):
            HighwayBatch.from_seeds(7)
        with self.assertRaisesRegex(ValueError, "integers"):
            HighwayBatch.from_seeds([True, False])

    def test_negative_speeds_rejected(self):
        b = self.batch
        speeds = np.array(b.speeds)
        speeds[0, 0, 0] = -0.1
        with self.assertRaisesRegex(ValueError, "non-negative"):
            HighwayBatch(CONFIG, b.seeds, b.ego_lane, b.lanes, b.initial_x, speeds)


class TestAgainstHighwayEnv(unittest.TestCase):
    def test_stepping_highway_env_reproduces_positions(self):
        """highway-env moves a vehicle by speed * dt per step with the speed fixed during the
        step. With dt = 1/16 s the 1 s switch times are exactly step times (16 dt = 1 s, dt
        exact in binary), so highway-env's sums of speed * dt are our piecewise-linear x up to
        rounding (~1e-12 m). Its default 1/15 s is not exact in binary."""
        dt, steps = 1.0 / 16.0, 16 * 20
        batch = HighwayBatch.from_seeds([0, 5, 99])
        times = np.arange(steps + 1) * dt
        for i in range(len(batch)):
            xy = highway_env_bridge.simulate(batch, i, dt, steps)  # (T, V, 2)
            np.testing.assert_allclose(xy[..., 0], batch.positions(times)[:, i], rtol=0, atol=1e-9)
            np.testing.assert_array_equal(
                xy[..., 1], np.broadcast_to(batch.vehicle_y[i], xy.shape[:-1])
            )

    def test_road_at_a_later_time(self):
        batch = HighwayBatch.from_seeds([8])
        road = highway_env_bridge.make_road(batch, 0, time=7.5)
        x = np.array([v.position[0] for v in road.vehicles])
        np.testing.assert_array_equal(x, batch.positions(7.5)[0])
        road.act()
        road.step(0.5)
        x = np.array([v.position[0] for v in road.vehicles])
        np.testing.assert_allclose(x, batch.positions(8.0)[0], rtol=0, atol=1e-9)

    def test_dt_must_divide_switch_period(self):
        batch = HighwayBatch.from_seeds([0])
        with self.assertRaisesRegex(ValueError, "0.3"):
            highway_env_bridge.simulate(batch, 0, 0.3, 10)


class TestObservation(unittest.TestCase):
    def test_hand_built_case(self):
        ego = np.array([[0.0, 4.0]])
        vehicles = np.array(
            [
                [
                    [30.0, 4.0],  # d = 30
                    [-10.0, 0.0],  # d = sqrt(116) ~ 10.77
                    [60.0, 4.0],  # d = 60 > sensor range: unseen
                    [6.0, 12.0],  # d = 10
                    [0.0, 54.0],  # d = 50 = sensor range: seen
                ]
            ]
        )
        obs = nearest_vehicle_observation(ego, vehicles, OTHERS_ONLY)
        expected = [6.0, 8.0, -10.0, -4.0, 30.0, 0.0, 0.0, 50.0, 100.0, 0.0]
        np.testing.assert_array_equal(obs, [expected])

    def test_fewer_vehicles_than_observed_and_ties(self):
        ego = np.array([[0.0, 0.0], [100.0, 0.0]])
        vehicles = np.array([[[0.0, -4.0], [0.0, 4.0]], [[0.0, 0.0], [0.0, 4.0]]])
        obs = nearest_vehicle_observation(ego, vehicles, OTHERS_ONLY)
        sentinel = [100.0, 0.0] * 3
        np.testing.assert_array_equal(obs[0], [0.0, -4.0, 0.0, 4.0] + sentinel)  # tie: index order
        np.testing.assert_array_equal(obs[1], [100.0, 0.0] * 5)  # all out of range
        empty = nearest_vehicle_observation(ego, np.zeros((2, 0, 2)), OTHERS_ONLY)
        np.testing.assert_array_equal(empty, np.tile([100.0, 0.0], (2, 5)))

    def test_batched_forms_agree(self):
        batch = HighwayBatch.from_seeds(np.arange(6))
        times = np.array([0.0, 2.0, 4.0])
        ego_x = np.broadcast_to(10.0 * times, (6, 3))
        ego_y = np.broadcast_to(4.0 * batch.ego_lane[:, None], (6, 3))
        ego = np.stack([ego_x, ego_y], -1)  # (N, P, 2)
        vehicles = np.moveaxis(batch.vehicle_xy(times), 0, 1)  # (N, P, V, 2)
        obs = nearest_vehicle_observation(ego, vehicles, OTHERS_ONLY)
        self.assertEqual(obs.shape, (6, 3, 10))
        for p in range(3):
            np.testing.assert_array_equal(
                obs[:, p], nearest_vehicle_observation(ego[:, p], vehicles[:, p], OTHERS_ONLY)
            )
        shared = nearest_vehicle_observation(ego, vehicles[:, 0], OTHERS_ONLY)
        np.testing.assert_array_equal(shared[:, 0], obs[:, 0])
        # Sorted nearest first, never zeros-padded.
        d = np.hypot(obs[..., 0::2], obs[..., 1::2])
        self.assertTrue(np.all(np.diff(d, axis=-1) >= 0))
        self.assertFalse(np.any(np.all(obs.reshape(6, 3, 5, 2) == 0.0, axis=-1)))

    def test_ego_row_first_then_nearest_others(self):
        """highway-env's Kinematics layout: the ego's own road-frame position, then the
        num_observed - 1 nearest other vehicles, relative to it."""
        batch = HighwayBatch.from_seeds(np.arange(8))
        ego = np.stack([np.full(8, 35.0), 4.0 * batch.ego_lane + 0.3], -1)
        vehicles = batch.vehicle_xy(3.0)
        obs = nearest_vehicle_observation(ego, vehicles, CONFIG)
        self.assertEqual(obs.shape, (8, CONFIG.observation_size))
        np.testing.assert_array_equal(obs[:, :2], ego)
        four = HighwayScenarioConfig(ego_in_observation=False, num_observed=4)
        np.testing.assert_array_equal(obs[:, 2:], nearest_vehicle_observation(ego, vehicles, four))
        with self.assertRaisesRegex(ValueError, "ego_in_observation"):
            HighwayScenarioConfig(ego_in_observation=1)

    def test_bad_input_raises(self):
        with self.assertRaisesRegex(ValueError, "finite"):
            nearest_vehicle_observation(np.array([[np.nan, 0.0]]), np.zeros((1, 3, 2)), CONFIG)
        with self.assertRaisesRegex(ValueError, "finite"):
            nearest_vehicle_observation(np.zeros((1, 2)), np.full((1, 3, 2), np.inf), CONFIG)
        with self.assertRaisesRegex(ValueError, "shape"):
            nearest_vehicle_observation(np.zeros((2, 2)), np.zeros((3, 3, 2)), CONFIG)
        with self.assertRaisesRegex(ValueError, "shape"):
            nearest_vehicle_observation(np.zeros(2), np.zeros((1, 3, 2)), CONFIG)


class TestFootprints(unittest.TestCase):
    def test_overlap_matches_highway_env_polygons(self):
        rng = np.random.default_rng(1)
        n = 300
        ego = rng.uniform([-6.0, -3.0], [6.0, 3.0], (n, 2))
        heading = rng.uniform(-0.6, 0.6, n)
        other = np.zeros((n, 2))
        ours = footprints_overlap(ego, heading, other, CONFIG)
        corners = footprint_corners(ego, heading, CONFIG)
        other_corners = footprint_corners(other, np.zeros(n), CONFIG)
        for i in range(n):
            theirs, _, _ = he_utils.are_polygons_intersecting(
                np.vstack([corners[i], corners[i, :1]]),
                np.vstack([other_corners[i], other_corners[i, :1]]),
                np.zeros(2),
                np.zeros(2),
            )
            self.assertEqual(bool(ours[i]), bool(theirs), msg=f"case {i}: {ego[i]}, {heading[i]}")
        self.assertTrue(10 < ours.sum() < n - 10)  # both outcomes exercised

    def test_touching_is_not_overlap_and_road_edges(self):
        self.assertFalse(footprints_overlap([0.0, 0.0], 0.0, [5.0, 0.0], CONFIG))
        self.assertTrue(footprints_overlap([0.0, 0.0], 0.0, [4.99, 0.0], CONFIG))
        self.assertFalse(footprints_overlap([0.0, 0.0], 0.0, [0.0, 2.0], CONFIG))
        self.assertFalse(leaves_road([0.0, 17.0], 0.0, CONFIG))
        self.assertTrue(leaves_road([0.0, 17.01], 0.0, CONFIG))
        self.assertTrue(leaves_road([0.0, -1.01], 0.0, CONFIG))
        self.assertTrue(leaves_road([0.0, 16.0], 0.5, CONFIG))  # a rotated corner sticks out


class TestScenarioShape(unittest.TestCase):
    """The docstring's claim, on 200 seeds: keeping the lane usually fails, overtaking works."""

    def test_overtaking_needed_and_possible(self):
        library = car.primitive_library()
        tau = np.linspace(0.0, CONFIG.primitive_duration, 41)
        moves = {"left": 1, "keep": 0, "right": -1}
        nominal = {name: library[name].nominal_state(tau) for name in moves}
        batch = HighwayBatch.from_seeds(np.arange(200))
        n = len(batch)

        def survives(k, lane, name):
            s = nominal[name]
            shape = (len(tau), n)
            x = np.broadcast_to(20.0 * k + s[:, :1], shape)
            y = np.broadcast_to(4.0 * np.asarray(lane) + s[:, 1:2], shape)
            xy, h = np.stack([x, y], -1), np.broadcast_to(s[:, 2:3], shape)
            vehicles = batch.vehicle_xy(2.0 * k + tau)  # (T, N, V, 2)
            hit = footprints_overlap(xy[:, :, None], h[:, :, None], vehicles, CONFIG).any((0, 2))
            return ~(hit | leaves_road(xy, h, CONFIG).any(0))

        keep_alive = np.ones(n, bool)
        reachable = np.eye(CONFIG.num_lanes, dtype=bool)[batch.ego_lane]  # (N, lanes)
        for k in range(CONFIG.num_primitives):
            keep_alive &= survives(k, batch.ego_lane, "keep")
            nxt = np.zeros_like(reachable)
            for lane in range(CONFIG.num_lanes):
                for name, d in moves.items():
                    if 0 <= lane + d < CONFIG.num_lanes:
                        nxt[:, lane + d] |= reachable[:, lane] & survives(k, lane, name)
            reachable = nxt
        self.assertLess(keep_alive.mean(), 0.3)
        self.assertGreater(reachable.any(axis=1).mean(), 0.9)


class TestConfigVariants(unittest.TestCase):
    def test_no_vehicles(self):
        config = replace(CONFIG, num_vehicles=0)
        batch = HighwayBatch.from_seeds([1, 2], config)
        self.assertEqual(batch.positions(3.0).shape, (2, 0))
        self.assertEqual(batch.speeds.shape, (2, 0, 20))


if __name__ == "__main__":
    unittest.main()
