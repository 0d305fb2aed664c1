"""Receding-horizon planning and the two costs (issue 5, items 3-7): ``c <= C`` (Remark 1).

Funnels: ``car.funnel_library()`` when this checkout has it (rigorous interval funnels);
otherwise a stand-in, nominal +- (0.15 m, 0.4 m, 0.15 rad) (``planner.NominalBoxFunnels``),
which is *not* rigorous: ``test_rollouts_stay_in_funnels`` then checks on a sample of the
rollouts that they stay inside it. ``ZERO`` (zero-width funnels: the nominal) is always a
stand-in, as the tests ask for.

Budget: ~55 s on 2 cores, mostly twin rollouts (about 5 s per chained 10-primitive batch).
"""

from __future__ import annotations

import functools
import pickle
import unittest
from dataclasses import replace

import numpy as np

from drake_funnels.learning import policy
from drake_funnels.planning import planner
from drake_funnels.planning.plans import Plan
from drake_funnels.planning.rollout_model import RolloutModel, window
from drake_funnels.robots import car
from drake_funnels.rollouts import disturbances
from drake_funnels.scenarios.base import Scenario
from drake_funnels.scenarios.highway import costs
from drake_funnels.scenarios.highway.footprints import (
    GEOMETRY_PAD,
    ego_axes_separated,
    footprint_half_extents,
)
from drake_funnels.scenarios.highway.gym_env import HighwayFunnelsEnv
from drake_funnels.scenarios.highway.observations import observe_vehicles
from drake_funnels.scenarios.highway.scenario import HighwayScenario
from drake_funnels.scenarios.highway.traffic import (
    HighwayBatch,
    HighwayScenarioConfig,
    footprints_overlap,
)

LIBRARY = car.primitive_library()
CONFIG = HighwayScenarioConfig()
BOUND = car.DISTURBANCE_BOX.half_widths
STEP = 1.0 / 256.0  # the twin's step [s]


StandInFunnels = planner.NominalBoxFunnels


def _real_funnels():
    if not hasattr(car, "funnel_library"):
        return None
    return car.funnel_library()


_REAL = _real_funnels()
FUNNELS = _REAL if _REAL is not None else StandInFunnels(LIBRARY, (0.15, 0.4, 0.15))
USING_STAND_IN = _REAL is None
ZERO = StandInFunnels(LIBRARY, (0.0, 0.0, 0.0))


@functools.cache
def model() -> RolloutModel:
    return RolloutModel.build(LIBRARY, car.closed_loop)


def plan_in(policy_scores_fn, batch: HighwayBatch, *args, **kwargs) -> Plan:
    """``planner.plan`` in the highway scenario ``batch`` was drawn for."""
    return planner.plan(policy_scores_fn, HighwayScenario(batch.config), batch, *args, **kwargs)


def random_policies(num: int, seed: int, scale: float = 0.5) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return scale * rng.standard_normal((num, policy.num_parameters()))


def scores_fn(theta):
    return functools.partial(policy.scores, theta)


def constant_policy(name: str, num_env: int):
    """One policy that always prefers ``name``."""
    score = np.zeros(3)
    score[LIBRARY.names.index(name)] = 1.0
    return lambda obs: np.broadcast_to(score, (1, num_env, 3))


def parked_car_batch(ego_lane: int, car_lane: int, car_x: float) -> HighwayBatch:
    """One environment: a single vehicle standing still (speed 0) at ``car_x``."""
    config = replace(CONFIG, num_vehicles=1)
    return HighwayBatch(
        config,
        seeds=np.array([0]),
        ego_lane=np.array([ego_lane]),
        lanes=np.array([[car_lane]]),
        initial_x=np.array([[car_x]]),
        speeds=np.zeros((1, 1, config.num_speed_segments)),
    )


def brute_force_funnel_cost(plan, batch, funnels) -> np.ndarray:
    """k by testing every funnel interval against every vehicle, one (p, n, m) at a time."""
    config = batch.config
    a, b = 0.5 * config.vehicle_length, 0.5 * config.vehicle_width
    lo_road, hi_road = config.road_y_limits
    P, N, K = plan.decisions.shape
    out = np.full((P, N), K)
    for p in range(P):
        for n in range(N):
            for m in range(K):
                j = plan.decisions[p, n, m]
                if j < 0:
                    out[p, n] = m
                    break
                f = funnels[plan.names[j]]
                ex, ey = footprint_half_extents(
                    f.interval_lo[:, 2], f.interval_hi[:, 2], 2 * a, 2 * b
                )
                ax, ay = plan.anchors[p, n, m, :2]
                xl, xh = f.interval_lo[:, 0] + ax - ex, f.interval_hi[:, 0] + ax + ex
                yl, yh = f.interval_lo[:, 1] + ay - ey, f.interval_hi[:, 1] + ay + ey
                vl, vh = batch.swept_x_interval(
                    m * plan.duration + f.times[:-1], m * plan.duration + f.times[1:]
                )
                vl, vh = vl[:, n] - a, vh[:, n] + a  # (I, V)
                vy = batch.vehicle_y[n]
                meet = (
                    (xl[:, None] < vh)
                    & (vl < xh[:, None])
                    & (yl[:, None] < vy + b)
                    & (vy - b < yh[:, None])
                )
                # ... unless apart along the car's own axes (tested by sampling on its own)
                shift = np.array([ax, ay, 0.0])
                apart = ego_axes_separated(
                    np.broadcast_to((f.interval_lo[:, :3] + shift)[:, None], vl.shape + (3,)),
                    np.broadcast_to((f.interval_hi[:, :3] + shift)[:, None], vl.shape + (3,)),
                    np.stack([vl, np.broadcast_to(vy - b, vl.shape)], -1),
                    np.stack([vh, np.broadcast_to(vy + b, vl.shape)], -1),
                    2 * a,
                    2 * b,
                    config.max_step_turn,
                    config.heading_pieces,
                    GEOMETRY_PAD,
                )
                meet &= ~apart
                if meet.any() or yl.min() < lo_road or yh.max() > hi_road:
                    out[p, n] = m
                    break
    return out


def chained_states(plan, disturbance, p, n, d):
    """Road-frame twin states (K, S+1, 3) of one rollout and the local ones, per primitive."""
    x = np.array(plan.initial_state, dtype=float)
    local, glob = [], []
    one = disturbance.select([d])
    for m in range(plan.num_decisions):
        j = plan.decisions[p, n, m]
        _, s = model().simulate(np.array([j]), x[None], window(one, m * 2.0, 2.0))
        local.append((plan.names[j], s[0]))
        glob.append(s[0] + plan.anchors[p, n, m])
        x = s[0, -1] - np.asarray(LIBRARY[j].end_displacement)[:3]
    return local, glob


# -- planner -------------------------------------------------------------------------------


class TestPlanner(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.batch = HighwayBatch.from_seeds(np.arange(12))
        cls.theta = random_policies(4, seed=1)
        cls.plan = plan_in(scores_fn(cls.theta), cls.batch, LIBRARY, FUNNELS)

    def test_shapes_and_anchors(self):
        plan = self.plan
        self.assertEqual(plan.decisions.shape, (4, 12, 10))
        self.assertEqual(plan.anchors.shape, (4, 12, 10, 3))
        self.assertEqual(plan.names, ("left", "keep", "right"))
        np.testing.assert_array_equal(
            plan.anchors[:, :, 0, 1], np.broadcast_to(self.batch.ego_start_xy[:, 1], (4, 12))
        )
        disp = np.stack([p.end_displacement for p in LIBRARY])
        np.testing.assert_array_equal(
            plan.anchors[:, :, 1:], plan.anchors[:, :, :-1] + disp[plan.decisions[:, :, :-1]]
        )
        self.assertTrue(np.all(plan.decisions >= 0))  # all car funnels compose
        # The policies do not all drive the same way.
        self.assertGreater(len(np.unique(plan.decisions.reshape(-1, 10), axis=0)), 5)

    def test_decisions_match_gym_env_replay(self):
        """The nominal plan is what the nominal gym env sees and a policy picks there."""
        env = HighwayFunnelsEnv(library=LIBRARY)
        for p in range(4):
            for n in range(12):
                obs, _ = env.reset(seed=int(self.batch.seeds[n]))
                for m in range(10):
                    s = policy.scores(self.theta[p], obs[None])[0]
                    a = int(np.argmax(s))
                    self.assertEqual(a, self.plan.decisions[p, n, m], (p, n, m))
                    obs, _, terminated, _, info = env.step(a)
                    if terminated:
                        break
                    np.testing.assert_array_equal(info["ego_pose"], self.plan.anchors[p, n, m + 1])

    def test_composability_rule(self):
        """Blocked transitions are never taken; the best allowed one is."""
        blocked = {("left", "left"), ("keep", "right"), ("right", "keep")}
        funnels = StandInFunnels(LIBRARY, (0.15, 0.4, 0.15), blocked=blocked)
        plan = plan_in(scores_fn(self.theta), self.batch, LIBRARY, funnels)
        d = plan.decisions
        names = np.array(LIBRARY.names)
        pairs = set(zip(names[d[..., :-1]].ravel(), names[d[..., 1:]].ravel(), strict=True))
        self.assertFalse(pairs & blocked)
        # Re-derive each decision: argmax over allowed primitives of the policy's scores.
        comp = planner.composability_matrix(funnels, LIBRARY.names)
        for m in range(1, 10):
            obs = observe_vehicles(self.batch, plan.anchors[:, :, m, :2], 2.0 * m)
            s = policy.scores(self.theta, obs)
            masked = np.where(comp[d[..., m - 1]], s, -np.inf)
            np.testing.assert_array_equal(d[..., m], masked.argmax(-1))
        changed = np.any(d != self.plan.decisions)
        self.assertTrue(changed)

    def test_nothing_composable_ends_the_sequence(self):
        blocked = {(a, b) for a in LIBRARY.names for b in LIBRARY.names}
        funnels = StandInFunnels(LIBRARY, (0.15, 0.4, 0.15), blocked=blocked)
        plan = plan_in(scores_fn(self.theta), self.batch, LIBRARY, funnels, K=3)
        self.assertTrue(np.all(plan.decisions[..., 0] >= 0))
        self.assertTrue(np.all(plan.decisions[..., 1:] == -1))
        result = costs.funnel_sequence_cost(plan, self.batch, funnels)
        self.assertTrue(np.all(result.completed <= 1))

    def test_actual_observation_mode(self):
        """Without disturbance the actual plan is the nominal one; with it, sequences can
        differ, one per signal, and a plan only rolls out under its own signals."""
        batch = HighwayBatch.from_seeds(np.arange(8))
        fn = scores_fn(self.theta[:3])
        nominal = plan_in(fn, batch, LIBRARY, FUNNELS)
        zero = disturbances.zero(1, 3, 20.0)
        actual = plan_in(
            fn, batch, LIBRARY, FUNNELS, observe="actual", rollouts=model(), disturbance=zero
        )
        self.assertEqual(actual.decisions.shape, (3, 8, 1, 10))
        np.testing.assert_array_equal(actual.decisions[:, :, 0], nominal.decisions)
        w = disturbances.bang_bang(4, BOUND, 20.0, 0.25, np.random.default_rng(5))
        actual = plan_in(
            fn, batch, LIBRARY, FUNNELS, observe="actual", rollouts=model(), disturbance=w
        )
        self.assertEqual(actual.decisions.shape, (3, 8, 4, 10))
        with self.assertRaisesRegex(ValueError, "planned with"):
            costs.rollout_cost(actual, batch, model(), zero)
        # Remark 1 for each disturbance's own sequence.
        c = costs.rollout_cost(actual, batch, model(), w).cost
        big_c = costs.funnel_sequence_cost(actual, batch, FUNNELS).cost
        self.assertEqual(big_c.shape, (3, 8, 4))
        self.assertTrue(np.all(c <= big_c))


# -- funnel-sequence cost ------------------------------------------------------------------


class TestFunnelSequenceCost(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.batch = HighwayBatch.from_seeds(np.arange(100, 130))
        cls.plan = plan_in(scores_fn(random_policies(6, seed=2)), cls.batch, LIBRARY, FUNNELS)

    def test_matches_brute_force_for_any_grouping(self):
        expected = brute_force_funnel_cost(self.plan, self.batch, FUNNELS)
        for group in (1, 7, 32, 512):
            got = costs.funnel_sequence_cost(self.plan, self.batch, FUNNELS, group_size=group)
            np.testing.assert_array_equal(got.completed, expected, f"group_size {group}")
            np.testing.assert_array_equal(got.cost, 1 - expected / 10)
        self.assertTrue(0 < np.mean(expected < 10) < 1)  # both outcomes occur
        full = costs.funnel_sequence_cost(self.plan, self.batch, FUNNELS, prune=False)
        np.testing.assert_array_equal(full.completed, expected)
        first = np.where(full.failed.any(-1), full.failed.argmax(-1), 10)
        np.testing.assert_array_equal(first, expected)
        self.assertGreater(full.failed.sum(), np.sum(expected < 10))  # later failures too

    def test_parked_car(self):
        """A car parked 30 m ahead in the ego's lane: "keep" reaches it (front at 27.5 m)
        when the ego's centre is near x = 25 m, i.e. in primitive index 1; "left" never
        meets it and leaves the road in primitive index 4 (lane 4 -> 5)."""
        batch = parked_car_batch(ego_lane=0, car_lane=0, car_x=30.0)
        for funnels in (FUNNELS, ZERO):
            keep = plan_in(constant_policy("keep", 1), batch, LIBRARY, funnels, K=4)
            np.testing.assert_array_equal(keep.decisions, [[[1, 1, 1, 1]]])
            result = costs.funnel_sequence_cost(keep, batch, funnels)
            self.assertEqual(result.completed[0, 0], 1)
            self.assertAlmostEqual(result.cost[0, 0], 0.75)
            left = plan_in(constant_policy("left", 1), batch, LIBRARY, funnels, K=4)
            self.assertEqual(costs.funnel_sequence_cost(left, batch, funnels).cost[0, 0], 0.0)
            left5 = plan_in(constant_policy("left", 1), batch, LIBRARY, funnels, K=5)
            self.assertEqual(costs.funnel_sequence_cost(left5, batch, funnels).completed[0, 0], 4)
        # The rollouts agree, under every constant corner disturbance.
        w = disturbances.constant_corners(BOUND, 20.0)
        c_keep = costs.rollout_cost(keep, batch, model(), w)
        np.testing.assert_array_equal(c_keep.completed, 1)
        c_left = costs.rollout_cost(left, batch, model(), w)
        np.testing.assert_array_equal(c_left.cost, 0.0)
        # Moved out of the lane, the parked car is no obstacle to "keep".
        clear = parked_car_batch(ego_lane=0, car_lane=1, car_x=30.0)
        keep = plan_in(constant_policy("keep", 1), clear, LIBRARY, FUNNELS, K=4)
        self.assertEqual(costs.funnel_sequence_cost(keep, clear, FUNNELS).cost[0, 0], 0.0)

    def test_funnel_contacts_explain_every_verdict(self):
        """The per-case contact table (road, vehicles) fails exactly where the funnel test
        does, on every primitive of every sequence; the parked car is the contact of "keep"."""
        full = costs.funnel_sequence_cost(self.plan, self.batch, FUNNELS, prune=False)
        geom = costs.FunnelFootprints.from_library(FUNNELS, self.plan.names, self.batch.config)
        for p, n, m in np.ndindex(self.plan.decisions.shape):
            j = self.plan.decisions[p, n, m]
            if j < 0:
                continue
            road, vehicles = costs.funnel_contacts(
                geom, self.batch, n, j, self.plan.anchors[p, n, m], m * self.plan.duration
            )
            self.assertEqual(road.any() or vehicles.any(), full.failed[p, n, m], (p, n, m))
        batch = parked_car_batch(ego_lane=0, car_lane=0, car_x=30.0)
        keep = plan_in(constant_policy("keep", 1), batch, LIBRARY, FUNNELS, K=4)
        geom = costs.FunnelFootprints.from_library(FUNNELS, keep.names, batch.config)
        road, vehicles = costs.funnel_contacts(geom, batch, 0, 1, keep.anchors[0, 0, 1], 2.0)
        self.assertFalse(road.any())
        parked = int(np.argmin(np.abs(batch.positions(0.0)[0] - 30.0)))
        self.assertEqual(set(np.nonzero(vehicles)[1]), {parked})

    def test_wider_funnels_cost_more(self):
        wide = costs.funnel_sequence_cost(self.plan, self.batch, FUNNELS).completed
        zero = costs.funnel_sequence_cost(self.plan, self.batch, ZERO).completed
        self.assertTrue(np.all(wide <= zero))
        self.assertTrue(np.any(wide < zero))

    def test_footprint_half_extents(self):
        L, W = CONFIG.vehicle_length, CONFIG.vehicle_width
        np.testing.assert_allclose(footprint_half_extents(0.0, 0.0, L, W), (2.5, 1.0))
        np.testing.assert_allclose(footprint_half_extents(np.pi / 2, np.pi / 2, L, W), (1.0, 2.5))
        rng = np.random.default_rng(0)
        lo = rng.uniform(-4, 4, 300)
        hi = lo + rng.uniform(0, 2, 300)
        ex, ey = footprint_half_extents(lo, hi, L, W)
        th = lo[:, None] + (hi - lo)[:, None] * np.linspace(0, 1, 4001)
        th = np.concatenate([lo[:, None], th, hi[:, None]], axis=1)
        sx = 2.5 * np.abs(np.cos(th)) + np.abs(np.sin(th))
        sy = 2.5 * np.abs(np.sin(th)) + np.abs(np.cos(th))
        # Never below any sampled heading's extent (up to one rounding of the sample's sum).
        self.assertTrue(np.all(ex >= sx.max(1) - 1e-15) and np.all(ey >= sy.max(1) - 1e-15))
        np.testing.assert_allclose(ex, sx.max(1), atol=1e-5)
        np.testing.assert_allclose(ey, sy.max(1), atol=1e-5)


# -- rollout cost and Remark 1 ---------------------------------------------------------------


class TestRolloutCost(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.batch = HighwayBatch.from_seeds(np.arange(200, 240))
        cls.plan = plan_in(scores_fn(random_policies(8, seed=3)), cls.batch, LIBRARY, FUNNELS)
        cls.C = costs.funnel_sequence_cost(cls.plan, cls.batch, FUNNELS).cost
        rng = np.random.default_rng(7)
        cls.signals = {
            "uniform": disturbances.uniform_random(6, BOUND, 20.0, 1.0 / 16.0, rng),
            "bang_bang": disturbances.bang_bang(6, BOUND, 20.0, 1.0 / 16.0, rng),
            "corners": disturbances.constant_corners(BOUND, 20.0),
        }
        cls.c = {
            name: costs.rollout_cost(cls.plan, cls.batch, model(), w)
            for name, w in cls.signals.items()
        }

    def test_remark_1_c_below_funnel_cost(self):
        self.assertGreaterEqual(np.mean(self.C < 1), 0.3)  # not trivially 1
        self.assertGreaterEqual(np.mean((self.C > 0) & (self.C < 1)), 0.3)
        near_misses = 0
        for name, w in self.signals.items():
            c = self.c[name].cost
            self.assertEqual(c.shape, self.C.shape + (w.num_rollouts,))
            violations = np.argwhere(c > self.C[..., None])
            self.assertEqual(len(violations), 0, f"{name}: c > C at {violations[:5].tolist()}")
            near_misses += int(np.sum(c < self.C[..., None]))
        self.assertGreater(near_misses, 0)  # the funnels are more conservative somewhere

    def test_rollouts_stay_in_funnels(self):
        """The premise of Remark 1 on a sample: the chained rollouts stay in their funnels
        (local frame, at every twin sample) and every end state lies in the next inlet."""
        rng = np.random.default_rng(11)
        for name, w in self.signals.items():
            for _ in range(4):
                p, n, d = rng.integers(8), rng.integers(40), rng.integers(w.num_rollouts)
                local, _ = chained_states(self.plan, w, p, n, d)
                for prim, states in local:
                    f = FUNNELS[prim]
                    inside = f.contains(STEP * np.arange(len(states)), states)
                    self.assertTrue(np.all(inside), f"{name}: ({p}, {n}, {d}) leaves {prim}")
                    end = states[-1] - np.asarray(LIBRARY[prim].end_displacement)[:3]
                    self.assertTrue(all(FUNNELS[q].inlet.contains(end) for q in LIBRARY.names))

    def test_zero_width_funnels_bound_nominal_rollouts(self):
        """C with zero-width funnels >= c without disturbance; equal wherever the nominal
        rollout has a margin: its cost does not change when every footprint grows by 0.85 m
        on each side (more than the 1.64 m the footprint's box can stick out of the rotated
        footprint at the 0.36 rad lane-change heading, L sin cos = 5 * 0.351 * 0.936)."""
        zero = disturbances.zero(1, 3, 20.0)
        big_c = costs.funnel_sequence_cost(self.plan, self.batch, ZERO).completed
        c = costs.rollout_cost(self.plan, self.batch, model(), zero).completed[..., 0]
        self.assertTrue(np.all(big_c <= c))
        grown_config = replace(CONFIG, vehicle_length=5.0 + 1.7, vehicle_width=2.0 + 1.7)
        b = self.batch
        grown = HighwayBatch(grown_config, b.seeds, b.ego_lane, b.lanes, b.initial_x, b.speeds)
        c_grown = costs.rollout_cost(self.plan, grown, model(), zero).completed[..., 0]
        margin = c_grown == c
        self.assertGreaterEqual(np.mean(margin), 0.3)
        np.testing.assert_array_equal(big_c[margin], c[margin])
        self.assertTrue(np.any(big_c < c))  # the box is the more conservative test

    def test_twin_matches_drake_simulator(self):
        w = self.signals["bang_bang"]
        twin = self.c["bang_bang"].completed
        for p, n, d in ((0, 0, 0), (3, 17, 2), (5, 31, 4)):
            k, states = costs.rollout_cost_simulator(
                self.plan, self.batch, LIBRARY, w, p, n, d, closed_loop=car.closed_loop
            )
            self.assertEqual(k, twin[p, n, d])
            _, glob = chained_states(self.plan, w, p, n, d)
            np.testing.assert_allclose(states, np.stack(glob[: len(states)]), atol=1e-9)

    def test_step_check_misses_nothing_between_samples(self):
        batch = parked_car_batch(ego_lane=0, car_lane=0, car_x=30.0)
        # Two samples 20.5 m apart straddle the car: neither footprint overlaps it.
        xs = np.array([20.0, 40.5])
        poses = np.stack([xs, np.zeros(2), np.zeros(2)], -1)[None]
        t = np.array([0.0, 1.0])
        sample_hits = footprints_overlap(poses[0, :, :2], poses[0, :, 2], [30.0, 0.0], batch.config)
        self.assertFalse(np.any(sample_hits))
        self.assertTrue(costs.step_hits(poses, np.array([0]), t, batch)[0])
        # ... but a sample overlap is always found.
        rng = np.random.default_rng(3)
        poses = np.stack(
            [rng.uniform(20, 40, 200), rng.uniform(-3, 3, 200), rng.uniform(-0.4, 0.4, 200)], -1
        )
        for pose in poses:
            hit = footprints_overlap(pose[:2], pose[2], [30.0, 0.0], batch.config)
            two = np.stack([pose, pose + [1e-3, 0, 0]])[None]
            if hit:
                self.assertTrue(costs.step_hits(two, np.array([0]), t, batch)[0], pose)


# -- the scenario interface -----------------------------------------------------------------


class TestHighwayScenario(unittest.TestCase):
    def test_scenario_methods_are_the_highway_costs(self):
        scenario = HighwayScenario()
        self.assertIsInstance(scenario, Scenario)
        self.assertEqual(pickle.loads(pickle.dumps(scenario)), scenario)
        self.assertIs(scenario.robot, car)
        batch = scenario.environments(np.arange(6))
        np.testing.assert_array_equal(scenario.start_poses(batch)[:, 1], batch.ego_start_xy[:, 1])
        plan = planner.plan(
            scores_fn(random_policies(2, seed=7)), scenario, batch, LIBRARY, FUNNELS, K=4
        )
        np.testing.assert_array_equal(
            scenario.funnel_sequence_cost(plan, batch, FUNNELS).cost,
            costs.funnel_sequence_cost(plan, batch, FUNNELS).cost,
        )
        zero = disturbances.zero(1, 3, 8.0)
        np.testing.assert_array_equal(
            scenario.rollout_cost(plan, batch, model(), zero).completed,
            costs.rollout_cost(plan, batch, model(), zero).completed,
        )
        np.testing.assert_array_equal(scenario.disturbance_box.half_widths, BOUND)
        with self.assertRaisesRegex(ValueError, "another HighwayScenarioConfig"):
            HighwayScenario(replace(CONFIG, num_vehicles=3)).start_poses(batch)
        with self.assertRaisesRegex(ValueError, r"poses must have shape \(P, N, 3\)"):
            scenario.observe(batch, np.zeros((1, 6, 2)), 0.0)


# -- bad input -------------------------------------------------------------------------------


class TestBadInput(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.batch = HighwayBatch.from_seeds(np.arange(5))
        cls.fn = scores_fn(random_policies(2, seed=4))

    def test_bad_K(self):
        for bad in (0, -1, 2.5, True):
            with self.assertRaisesRegex(ValueError, f"K must be an integer >= 1, got {bad!r}"):
                plan_in(self.fn, self.batch, LIBRARY, FUNNELS, K=bad)
        with self.assertRaisesRegex(ValueError, "K = 11 .* horizon of 10"):
            plan_in(self.fn, self.batch, LIBRARY, FUNNELS, K=11)

    def test_non_finite_observations(self):
        ego = np.zeros((1, 5, 2))
        ego[0, 3, 1] = np.nan
        with self.assertRaisesRegex(
            ValueError, r"non-finite ego position \[ 0. nan\].*environment 3"
        ):
            observe_vehicles(self.batch, ego, 2.0)
        with self.assertRaisesRegex(ValueError, r"initial_state must be 3 finite.*nan"):
            plan_in(self.fn, self.batch, LIBRARY, FUNNELS, initial_state=[0.0, np.nan, 0.0])
        with self.assertRaisesRegex(ValueError, "non-finite score nan"):
            plan_in(lambda obs: np.full((2, 5, 3), np.nan), self.batch, LIBRARY, FUNNELS)
        with self.assertRaisesRegex(ValueError, "obs contains NaN"):
            policy.scores(random_policies(2, 0), np.full((5, 10), np.inf))

    def test_mismatched_shapes(self):
        with self.assertRaisesRegex(
            ValueError, r"shape \(2, 5, 2\) at decision 0, expected \(2, 5, 3\)"
        ):
            plan_in(lambda obs: np.zeros((2, 5, 2)), self.batch, LIBRARY, FUNNELS)
        with self.assertRaisesRegex(ValueError, "observe must be one of.*'sideways'"):
            plan_in(self.fn, self.batch, LIBRARY, FUNNELS, observe="sideways")
        plan = plan_in(self.fn, self.batch, LIBRARY, FUNNELS, K=2)
        other = HighwayBatch.from_seeds(np.arange(6))
        with self.assertRaisesRegex(ValueError, "plan is for 5 environments, batch has 6"):
            costs.funnel_sequence_cost(plan, other, FUNNELS)
        with self.assertRaisesRegex(ValueError, "plan is for 5 environments, batch has 6"):
            costs.rollout_cost(plan, other, model(), disturbances.zero(1, 3, 20.0))
        with self.assertRaisesRegex(ValueError, 'observe="actual" needs rollouts='):
            plan_in(self.fn, self.batch, LIBRARY, FUNNELS, observe="actual")
        with self.assertRaisesRegex(ValueError, "group_size must be an integer >= 1, got 0"):
            costs.funnel_sequence_cost(plan, self.batch, FUNNELS, group_size=0)
        with self.assertRaisesRegex(ValueError, r"ego_xy must have shape \(P, N=5, 2\)"):
            observe_vehicles(self.batch, np.zeros((5, 2)), 0.0)


if __name__ == "__main__":
    unittest.main()
