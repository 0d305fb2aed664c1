"""The forest's costs (``drake_funnels.scenarios.forest.costs``): the funnel test and the
rollout step test on hand-built fields with known answers, their agreement with brute-force
references, ``c <= C`` (Remark 1) on random fields, funnels and rollouts inside them, and the
adversarial disturbance.

Funnels here are synthetic ``Funnel`` objects with 12-column interval boxes (the drone's
state layout: p[3], rpy[3], p'[3], rpy'[3], primitive-local frame); rollouts are samples drawn
inside them (on the funnel's grid and a refinement), run through the cost drivers by a
stand-in for the twin. Budget: ~3 s.
"""

from __future__ import annotations

import unittest
from dataclasses import replace

import numpy as np

from drake_funnels.funnels.funnel import Funnel
from drake_funnels.funnels.sets import Box
from drake_funnels.planning.plans import Plan
from drake_funnels.primitives.drone_primitives import forward_primitive
from drake_funnels.rollouts import disturbances
from drake_funnels.scenarios.forest import adversarial, body, costs
from drake_funnels.scenarios.forest.field import ForestBatch, ForestConfig

CONFIG = ForestConfig()
INNER = CONFIG.wall_inner_x
R, H = CONFIG.body_radius, CONFIG.body_half_height
N_STATES = 12
#: A config whose lengths are dyadic, so touching can be set up exactly.
#: The paper's disturbance box (a_x, a_y, a_z [m/s^2], M_x, M_y, M_z [N m]).
BOX = np.array([0.1, 0.1, 0.1, 0.025, 0.025, 0.025])
DYADIC = replace(CONFIG, wall_x=5.0, wall_thickness=0.25, body_radius=0.25, body_half_height=0.0625)


def make_funnel(lo, hi, duration: float = 1.0, name: str = "f") -> Funnel:
    """A Funnel from (I, 12) interval boxes on a uniform grid."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    mid = 0.5 * (lo + hi)
    nominal = np.vstack([mid, mid[-1:]])
    return Funnel(
        primitive=name,
        times=np.linspace(0.0, duration, len(lo) + 1),
        interval_lo=lo,
        interval_hi=hi,
        nominal=nominal,
        inlet=Box(lo[0], hi[0]),
        outlet=Box(lo[-1], hi[-1]),
        method="synthetic",
        soundness="test boxes",
        disturbance_bound=np.zeros(6),
    )


def straight_boxes(num: int = 16, half: float = 0.05, roll=(0.0, 0.0), pitch=(0.0, 0.0)):
    """(lo, hi) of a straight funnel along +y from 0 to 1 m: x, z in +-half, y over each
    interval +- half, the given roll and pitch ranges, other columns +-0.1."""
    t = np.linspace(0.0, 1.0, num + 1)
    lo = np.full((num, N_STATES), -0.1)
    hi = np.full((num, N_STATES), 0.1)
    lo[:, [0, 2]], hi[:, [0, 2]] = -half, half
    lo[:, 1], hi[:, 1] = t[:-1] - half, t[1:] + half
    lo[:, 3], hi[:, 3] = roll
    lo[:, 4], hi[:, 4] = pitch
    return lo, hi


def one_field(centres, radii, config=CONFIG) -> ForestBatch:
    return ForestBatch.from_obstacles(
        np.asarray(centres, float).reshape(-1, 2), np.asarray(radii, float).reshape(-1), config
    )


def fails_at(test, anchor, env: int = 0, j: int = 0) -> bool:
    return bool(test(np.array([env]), np.array([j]), np.asarray(anchor, float)[None], 0.0)[0])


def rollout(positions, roll=0.0, pitch=0.0) -> np.ndarray:
    """(1, S+1, 12) states at the given positions (S+1, 3)."""
    p = np.asarray(positions, float)
    x = np.zeros((1, len(p), N_STATES))
    x[0, :, :3] = p
    x[0, :, 3], x[0, :, 4] = roll, pitch
    return x


# -- brute-force references -------------------------------------------------------------------


def brute_funnel_fails(funnel: Funnel, anchor, batch: ForestBatch, env: int, pad: float) -> bool:
    """Every interval against every obstacle, one at a time."""
    c = batch.config
    for lo, hi in zip(funnel.interval_lo, funnel.interval_hi, strict=True):
        a = body.tilt_bound(lo[3], hi[3], lo[4], hi[4])
        rh = float(body.horizontal_reach(a, c.body_radius, c.body_half_height)) + pad
        rv = float(body.vertical_reach(a, c.body_radius, c.body_half_height)) + pad
        x0, x1 = lo[0] + anchor[0], hi[0] + anchor[0]
        y0, y1 = lo[1] + anchor[1], hi[1] + anchor[1]
        z0, z1 = lo[2] + anchor[2], hi[2] + anchor[2]
        if x1 + rh > c.wall_inner_x or x0 - rh < -c.wall_inner_x:
            return True
        if z0 - rv < 0 or z1 + rv > c.ceiling_z:
            return True
        for (cx, cy), r in zip(batch.centres[env], batch.radii[env], strict=True):
            dx = max(x0 - cx, cx - x1, 0.0)
            dy = max(y0 - cy, cy - y1, 0.0)
            if np.hypot(dx, dy) < r + rh:
                return True
    return False


def brute_clearance(states: np.ndarray, batch: ForestBatch, env: int) -> float:
    """Smallest clearance [m] over the steps of one rollout (S+1, n): negative where a step
    box with its reach overlaps an obstacle."""
    c = batch.config
    best = np.inf
    for a, b in zip(states[:-1], states[1:], strict=True):
        tilt = max(float(body.tilt(a[3], a[4])), float(body.tilt(b[3], b[4])))
        rh = float(body.horizontal_reach(tilt, c.body_radius, c.body_half_height))
        rv = float(body.vertical_reach(tilt, c.body_radius, c.body_half_height))
        lo, hi = np.minimum(a[:3], b[:3]), np.maximum(a[:3], b[:3])
        gaps = [
            c.wall_inner_x - (hi[0] + rh),
            (lo[0] - rh) + c.wall_inner_x,
            lo[2] - rv,
            c.ceiling_z - (hi[2] + rv),
        ]
        for (cx, cy), r in zip(batch.centres[env], batch.radii[env], strict=True):
            d = np.hypot(max(lo[0] - cx, cx - hi[0], 0.0), max(lo[1] - cy, cy - hi[1], 0.0))
            gaps.append(d - (r + rh))
        best = min(best, min(gaps))
    return best


# -- random synthetic cases -------------------------------------------------------------------


def random_funnel(rng, num: int, name: str) -> Funnel:
    """Boxes along a random smooth path (positions, roll, pitch), random half widths; every
    pair of consecutive boxes shares the path point at their common grid time."""
    t = np.linspace(0.0, 1.0, num + 1)
    ax, az = rng.uniform(-0.5, 0.5, 2)
    path = np.zeros((num + 1, N_STATES))
    path[:, 0] = ax * np.sin(np.pi * t) + rng.uniform(-0.2, 0.2) * t
    path[:, 1] = t * rng.uniform(0.8, 1.2)
    path[:, 2] = az * t
    path[:, 3] = rng.uniform(-0.4, 0.4) * np.sin(2 * np.pi * t)
    path[:, 4] = rng.uniform(-0.4, 0.4) * np.sin(np.pi * t)
    half = np.zeros((num, N_STATES))
    half[:, :3] = rng.uniform(0.005, 0.12, (num, 3))
    half[:, 3:5] = rng.uniform(0.0, 0.15, (num, 2))
    half[:, 5:] = 0.1
    lo = np.minimum(path[:-1], path[1:]) - half
    hi = np.maximum(path[:-1], path[1:]) + half
    return make_funnel(lo, hi, name=name)


def random_states_inside(rng, funnel: Funnel, refine: int) -> tuple[np.ndarray, np.ndarray]:
    """(times (S+1,), local states (S+1, 12)): samples on the funnel's grid refined
    ``refine`` times, each inside the box of every interval its time belongs to;
    coordinates at a box face with probability 0.3."""
    lo, hi, grid = funnel.interval_lo, funnel.interval_hi, funnel.times
    times, out = [], []
    for i in range(len(lo)):
        for k in range(refine):
            if k == 0:  # a grid time: inside both adjacent boxes
                a = lo[i] if i == 0 else np.maximum(lo[i - 1], lo[i])
                b = hi[i] if i == 0 else np.minimum(hi[i - 1], hi[i])
                times.append(grid[i])
            else:
                a, b = lo[i], hi[i]
                times.append(grid[i] + k / refine * (grid[i + 1] - grid[i]))
            out.append(_draw(rng, a, b))
    times.append(grid[-1])
    out.append(_draw(rng, lo[-1], hi[-1]))
    return np.array(times), np.array(out)


def _draw(rng, a, b):
    x = rng.uniform(a, b)
    face = rng.random(a.shape) < 0.3
    return np.where(face, np.where(rng.random(a.shape) < 0.5, a, b), x)


def random_cases(seed: int, num_cases: int = 48, rollouts_per_case: int = 3):
    """Random fields (one per case: cylinders near the funnel, anchors sometimes near a wall,
    the ground or the ceiling), random funnels and rollouts inside them: (batch, funnels,
    names, j, anchor, samples, case), ``samples[k] = (times, local states)`` of case
    ``case[k]``."""
    rng = np.random.default_rng(seed)
    funnels = {f"f{j}": random_funnel(rng, int(rng.integers(6, 40)), f"f{j}") for j in range(4)}
    names = list(funnels)
    j = rng.integers(0, len(names), num_cases)
    anchor = np.column_stack(
        [
            rng.uniform(-INNER + 0.1, INNER - 0.1, num_cases) * rng.choice([0.3, 1.0], num_cases),
            rng.uniform(1.0, 12.0, num_cases),
            rng.uniform(0.4, CONFIG.ceiling_z - 0.4, num_cases),
        ]
    )
    m = 2
    centres = np.empty((num_cases, m, 2))
    centres[..., 0] = anchor[:, :1] + rng.uniform(-1.5, 1.5, (num_cases, m))
    centres[..., 1] = anchor[:, 1:2] + rng.uniform(-0.6, 1.8, (num_cases, m))
    radii = rng.uniform(*CONFIG.radius_range, (num_cases, m))
    batch = ForestBatch.from_obstacles(centres, radii, CONFIG)
    states, case = [], []
    for c in range(num_cases):
        f = funnels[names[j[c]]]
        for k in range(rollouts_per_case):
            states.append(random_states_inside(rng, f, refine=1 + 2 * (k % 2)))
            case.append(c)
    return batch, funnels, names, j, anchor, states, np.array(case)


def world(samples, case, anchor) -> list[np.ndarray]:
    """Each sample's world-frame states: the local states plus its case's anchor."""
    out = []
    for (_, x), c in zip(samples, case, strict=True):
        x = x.copy()
        x[:, :3] += anchor[c]
        out.append(x)
    return out


def rollout_failures(states, case, batch, config=None) -> np.ndarray:
    """step_hits of each world-frame rollout (their lengths differ: one call per length)."""
    b = batch if config is None else ForestBatch.from_obstacles(batch.centres, batch.radii, config)
    out = np.zeros(len(states), dtype=bool)
    lengths = np.array([len(s) for s in states])
    for n in np.unique(lengths):
        idx = np.flatnonzero(lengths == n)
        x = np.stack([states[i] for i in idx])
        out[idx] = costs.step_hits(x, case[idx], np.linspace(0, 1, n), b)
    return out


class TestFunnelTest(unittest.TestCase):
    def setUp(self):
        self.funnels = {"straight": make_funnel(*straight_boxes())}

    def test_cylinder_ahead_fails_and_beside_passes(self):
        batch = ForestBatch.from_obstacles(
            np.array([[[0.0, 5.8]], [[1.0, 5.5]]]), np.array([[0.2], [0.2]])
        )
        test = costs.ForestFunnelTest(batch, self.funnels, ["straight"])
        self.assertTrue(fails_at(test, (0.0, 5.0, 2.0), env=0))
        self.assertFalse(fails_at(test, (0.0, 5.0, 2.0), env=1))
        self.assertFalse(fails_at(test, (0.0, 9.0, 2.0), env=0))  # the cylinder is behind it

    def test_bank_grows_the_reach_at_a_wall(self):
        batch = one_field([[0.0, -5.0]], [0.1])
        level = make_funnel(*straight_boxes(roll=(-0.01, 0.01)))
        banked = make_funnel(*straight_boxes(roll=(0.29, 0.3)))
        test = costs.ForestFunnelTest(
            batch, {"level": level, "banked": banked}, ["level", "banked"]
        )
        a_level = body.tilt_bound(-0.01, 0.01, 0.0, 0.0)
        gap = 0.5 * float(body.horizontal_reach(0.3, R, H) - body.horizontal_reach(a_level, R, H))
        self.assertGreater(gap, 1e-4)
        # x_hi = 0.05 local; the level reach misses the wall by `gap`, the banked one reaches it.
        ax = INNER - 0.05 - float(body.horizontal_reach(a_level, R, H)) - gap
        self.assertFalse(fails_at(test, (ax, 2.0, 2.0), j=0))
        self.assertTrue(fails_at(test, (ax, 2.0, 2.0), j=1))
        self.assertFalse(fails_at(test, (-ax, 2.0, 2.0), j=0))
        self.assertTrue(fails_at(test, (-ax, 2.0, 2.0), j=1))
        # Vertically the bank matters more: z_lo = 0.06 m clears the ground only when level.
        self.assertFalse(fails_at(test, (0.0, 2.0, 0.11), j=0))
        self.assertTrue(fails_at(test, (0.0, 2.0, 0.11), j=1))
        self.assertTrue(fails_at(test, (0.0, 2.0, CONFIG.ceiling_z - 0.11), j=1))
        self.assertFalse(fails_at(test, (0.0, 2.0, CONFIG.ceiling_z - 0.11), j=0))

    def test_ground(self):
        batch = one_field([[0.0, -5.0]], [0.1])
        test = costs.ForestFunnelTest(batch, self.funnels, ["straight"])
        # z_lo = anchor - 0.05; the level reach is H = 0.05 m.
        self.assertTrue(fails_at(test, (0.0, 2.0, 0.099), j=0))
        self.assertFalse(fails_at(test, (0.0, 2.0, 0.101), j=0))

    def test_touching_is_not_a_collision(self):
        """With pad 0 the funnel test is strict: a grown box touching a wall, the ground or a
        cylinder passes, one ulp further in fails."""
        batch = one_field([[0.0, -5.0]], [0.1], DYADIC)
        test = costs.ForestFunnelTest(batch, self.funnels, ["straight"], pad=0.0)
        g = test.bodies
        inner = DYADIC.wall_inner_x
        ax = inner - g.x_max[0]
        self.assertEqual(g.x_max[0] + ax, inner)  # exactly touching
        self.assertFalse(fails_at(test, (ax, 2.0, 2.0)))
        self.assertTrue(fails_at(test, (np.nextafter(ax, 9.0), 2.0, 2.0)))
        az = -g.z_min[0]
        self.assertEqual(g.z_min[0] + az, 0.0)
        self.assertFalse(fails_at(test, (0.0, 2.0, az)))
        self.assertTrue(fails_at(test, (0.0, 2.0, np.nextafter(az, -1.0))))
        # A cylinder dead ahead at exactly r + reach from the last box's front face.
        y_hi, reach = g.y_hi[0, -1], g.reach_h[0, -1]
        r = 0.25
        while (y_hi + (r + reach)) - y_hi != r + reach:  # a radius whose sum is exact
            r = np.nextafter(r, 1.0)
        cy = y_hi + (r + reach)
        for y, expected in ((cy, False), (np.nextafter(cy, 0.0), True)):
            cyl = costs.ForestFunnelTest(
                one_field([[0.0, y]], [r], DYADIC), self.funnels, ["straight"], pad=0.0
            )
            self.assertEqual(fails_at(cyl, (0.0, 0.0, 2.0)), expected)
        # The default pad counts a clearance under it as a collision.
        padded = costs.ForestFunnelTest(batch, self.funnels, ["straight"])
        self.assertTrue(fails_at(padded, (ax, 2.0, 2.0)))

    def test_matches_brute_force_for_any_grouping(self):
        batch, funnels, names, j, anchor, _, _ = random_cases(seed=3, num_cases=40)
        env = np.arange(len(j))
        expected = np.array(
            [brute_funnel_fails(funnels[names[j[c]]], anchor[c], batch, c, 0.0) for c in env]
        )
        self.assertTrue(0 < expected.sum() < len(expected))
        for group_size in (1, 5, 32, 1000):
            test = costs.ForestFunnelTest(batch, funnels, names, group_size, chunk=7, pad=0.0)
            np.testing.assert_array_equal(test(env, j, anchor, 0.0), expected)
        # Duplicated cases are answered like their originals.
        test = costs.ForestFunnelTest(batch, funnels, names)
        rep = np.tile(env, 3)
        np.testing.assert_array_equal(
            test(rep, j[rep], anchor[rep], 4.0), np.tile(test(env, j, anchor), 3)
        )

    def test_needs_roll_and_pitch_columns(self):
        lo, hi = straight_boxes()
        short = make_funnel(lo[:, :3], hi[:, :3])
        with self.assertRaisesRegex(ValueError, "3 state columns.*at least 5"):
            costs.ForestFunnelTest(one_field([[0.0, 5.0]], [0.1]), {"s": short}, ["s"])
        lo[2, 0] = -np.inf
        with self.assertRaisesRegex(ValueError, "must be finite"):
            costs.ForestFunnelTest(
                one_field([[0.0, 5.0]], [0.1]), {"s": make_funnel(lo, hi)}, ["s"]
            )

    def test_large_tilt_bounds_take_the_full_reach(self):
        lo, hi = straight_boxes(roll=(-1.6, 0.0))  # past pi/2: no tilt bound
        geom = costs.FunnelBodies.from_library({"f": make_funnel(lo, hi)}, ["f"], CONFIG, pad=0.0)
        np.testing.assert_array_equal(geom.reach_h, np.hypot(R, H))
        reach_h, reach_v = costs.disc_reach(np.array([0.0, 0.3, 1.4, 2.0, np.inf]), CONFIG)
        self.assertTrue(np.all(np.diff(reach_h) >= 0) and np.all(np.diff(reach_v) >= 0))
        self.assertEqual(reach_v[-1], np.hypot(R, H))


class TestStepHits(unittest.TestCase):
    def test_touching_is_not_a_collision(self):
        """Dyadic lengths: the level disc (reach R = 0.25, h = 0.0625) exactly touching each
        obstacle passes; moved 2^-30 m in it fails."""
        batch = one_field([[0.0, 1.0]], [0.25], DYADIC)
        inner = DYADIC.wall_inner_x
        eps = 2.0**-30
        touching = [
            ([0.0, 0.5, 2.0], [0.0, eps, 0.0]),  # the cylinder ahead
            ([inner - 0.25, -3.0, 2.0], [eps, 0.0, 0.0]),  # the right wall
            ([-inner + 0.25, -3.0, 2.0], [-eps, 0.0, 0.0]),  # the left wall
            ([0.0, -3.0, 0.0625], [0.0, 0.0, -eps]),  # the ground
            ([0.0, -3.0, DYADIC.ceiling_z - 0.0625], [0.0, 0.0, eps]),  # the ceiling
        ]
        t = np.array([0.0, 0.5, 1.0])
        for point, push in touching:
            path = np.array([point, point, point])
            self.assertFalse(costs.step_hits(rollout(path), np.array([0]), t, batch)[0], point)
            path[1] += push
            self.assertTrue(costs.step_hits(rollout(path), np.array([0]), t, batch)[0], point)

    def test_a_step_is_its_whole_box(self):
        """Two samples either side of a thin cylinder: neither alone meets it, the step does."""
        batch = one_field([[0.0, 1.0]], [0.05])
        path = np.array([[-1.0, 1.0, 2.0], [1.0, 1.0, 2.0]])
        self.assertTrue(
            costs.step_hits(rollout(path), np.array([0]), np.array([0.0, 1.0]), batch)[0]
        )
        for p in path:
            still = rollout([p, p])
            self.assertFalse(costs.step_hits(still, np.array([0]), np.array([0.0, 1.0]), batch)[0])

    def test_tilt_of_either_sample_counts(self):
        batch = one_field([[0.0, -5.0]], [0.1])
        z = 0.08  # clears the ground level (0.05 m), not at 0.3 rad of pitch
        path = np.array([[0.0, 1.0, z], [0.0, 1.1, z]])
        x = np.concatenate([rollout(path), rollout(path)])
        x[0, 1, 4] = 0.3
        hits = costs.step_hits(x, np.array([0, 0]), np.array([0.0, 0.1]), batch)
        np.testing.assert_array_equal(hits, [True, False])

    def test_matches_brute_force(self):
        batch, _, _, _, anchor, samples, case = random_cases(seed=5, num_cases=30)
        states = world(samples, case, anchor)
        hits = rollout_failures(states, case, batch)
        expected = np.array(
            [brute_clearance(s, batch, c) < 0 for s, c in zip(states, case, strict=True)]
        )
        np.testing.assert_array_equal(hits, expected)
        self.assertTrue(0 < expected.sum() < len(expected))

    def test_non_finite_states(self):
        x = rollout([[0.0, 1.0, 2.0], [0.0, 1.1, 2.0]])
        x[0, 1, 7] = np.nan
        with self.assertRaisesRegex(ValueError, "not finite"):
            costs.step_hits(x, np.array([0]), np.array([0.0, 0.1]), one_field([[0.0, 5.0]], [0.1]))
        with self.assertRaisesRegex(ValueError, "n >= 5"):
            costs.step_hits(
                x[..., :3], np.array([0]), np.array([0.0, 0.1]), one_field([[0, 5]], [0.1])
            )


class SampleRollouts:
    """A stand-in for ``RolloutModel``: primitive j always "simulates" to the same samples
    inside its funnel (local frame), whatever the start state and the signal."""

    def __init__(self, funnels, names, rng):
        self.names = tuple(names)
        self.samples = [random_states_inside(rng, funnels[n], 2) for n in names]
        self.calls = 0

    def end_displacements(self) -> np.ndarray:
        return np.tile([0.0, 1.0, 0.0], (len(self.names), 1))

    def simulate(self, j, x0, signal):
        self.calls += 1
        assert signal.num_rollouts == len(j) and x0.shape == (len(j), N_STATES)
        times = self.samples[0][0]
        return times, np.stack([self.samples[k][1] for k in j])


class TestRemark1(unittest.TestCase):
    """Rollouts inside their funnels fail only where the funnels fail (c <= C)."""

    @classmethod
    def setUpClass(cls):
        cls.cases = random_cases(seed=11, num_cases=96)
        batch, funnels, names, j, anchor, samples, case = cls.cases
        cls.states = world(samples, case, anchor)
        cls.funnel_fail = costs.ForestFunnelTest(batch, funnels, names)(
            np.arange(len(j)), j, anchor, 0.0
        )
        cls.rollout_fail = rollout_failures(cls.states, case, batch)

    def test_rollout_failure_implies_funnel_failure(self):
        _, funnels, names, j, _, samples, case = self.cases
        for (t, x), c in zip(samples, case, strict=True):  # the samples are inside the funnels
            self.assertTrue(np.all(funnels[names[j[c]]].contains(t, x)))
        self.assertFalse(np.any(self.rollout_fail & ~self.funnel_fail[case]))

    def test_not_trivial(self):
        """A stated share of the cases fail (C < 1), some rollouts fail, some pass where their
        funnel fails, and at least 5 % of the passing rollouts miss by under 5 cm."""
        batch, _, _, _, _, _, case = self.cases
        states = self.states
        share = self.funnel_fail.mean()
        self.assertTrue(0.3 <= share <= 0.8, share)
        self.assertGreaterEqual(self.rollout_fail.mean(), 0.1)
        self.assertTrue(np.any(self.funnel_fail[case] & ~self.rollout_fail))
        passing = np.flatnonzero(~self.rollout_fail)
        clearance = np.array([brute_clearance(states[i], batch, case[i]) for i in passing])
        self.assertTrue(np.all(clearance >= 0))
        self.assertGreaterEqual(np.mean(clearance < 0.05), 0.05)

    def test_unsound_variant_is_caught(self):
        """A rollout test with a 20 % larger disc than the funnel test breaks the property."""
        batch, _, _, _, _, _, case = self.cases
        larger = replace(CONFIG, body_radius=1.2 * R)
        fail = rollout_failures(self.states, case, batch, larger)
        self.assertTrue(np.any(fail & ~self.funnel_fail[case]))

    def test_sequence_costs(self):
        """funnel_sequence_cost against brute force, and each sequence's rollouts (inside its
        funnels, chained by hand) complete at least as many primitives: c <= C."""
        rng = np.random.default_rng(2)
        funnels = {f"f{j}": random_funnel(rng, 12, f"f{j}") for j in range(3)}
        names = tuple(funnels)
        P, N, K = 3, 4, 5
        centres = np.column_stack([rng.uniform(-3, 3, 4), rng.uniform(0.5, K + 1, 4)])
        batch = ForestBatch.from_obstacles(
            np.stack([centres + rng.normal(0, 0.3, centres.shape) for _ in range(N)]),
            rng.uniform(0.05, 0.2, (N, 4)),
        )
        dec = rng.integers(0, 3, (P, N, K))
        dec[0, 0, 3:] = -1
        anchors = np.zeros((P, N, K, 3))
        anchors[..., 0] = rng.uniform(-0.3, 0.3, (P, N, 1))
        anchors[..., 1] = np.arange(K)
        anchors[..., 2] = 2.0
        plan = Plan(dec, anchors, names, 1.0)
        result = costs.funnel_sequence_cost(plan, batch, funnels, num_decisions=K)
        full = costs.funnel_sequence_cost(plan, batch, funnels, prune=False, num_decisions=K)
        np.testing.assert_array_equal(full.completed, result.completed)
        fails = np.zeros((P, N, K), dtype=bool)
        done_rollout = np.full((P, N), K)
        for p in range(P):
            for n in range(N):
                for m in range(K):
                    j = dec[p, n, m]
                    if j < 0:
                        fails[p, n, m] = True
                        done_rollout[p, n] = min(done_rollout[p, n], m)
                        continue
                    f = funnels[names[j]]
                    fails[p, n, m] = brute_funnel_fails(f, anchors[p, n, m], batch, n, 1e-9)
                    _, x = random_states_inside(rng, f, 2)
                    x[:, :3] += anchors[p, n, m]
                    if costs.step_hits(x[None], np.array([n]), np.linspace(0, 1, len(x)), batch)[0]:
                        done_rollout[p, n] = min(done_rollout[p, n], m)
        np.testing.assert_array_equal(full.failed, fails)
        first = np.where(fails.any(-1), fails.argmax(-1), K)
        np.testing.assert_array_equal(result.completed, first)
        np.testing.assert_allclose(result.cost, 1 - first / K)
        self.assertTrue(np.all(done_rollout >= result.completed))
        share = np.mean(result.completed < K)
        self.assertTrue(0 < share < 1, share)

    def test_rollout_cost_through_the_drivers(self):
        """``rollout_cost`` (``planning.costs.cost_from_rollouts`` with ``step_hits``) with
        rollouts inside their funnels: c <= C, under D shared signals and per sequence under
        the adversarial signals."""
        rng = np.random.default_rng(4)
        lib = [forward_primitive(dx) for dx in (-0.2, 0.0, 0.2)]
        names = tuple(p.name for p in lib)
        funnels = {n: random_funnel(rng, 8, n) for n in names}
        P, N, K = 2, 6, 6
        batch = ForestBatch.from_obstacles(
            np.stack(
                [np.column_stack([rng.uniform(-2, 2, 5), rng.uniform(1, K, 5)]) for _ in range(N)]
            ),
            rng.uniform(0.05, 0.2, (N, 5)),
        )
        dec = rng.integers(0, 3, (P, N, K))
        anchors = np.zeros((P, N, K, 3))
        anchors[..., 1] = np.arange(K)
        anchors[..., 2] = 2.0
        plan = Plan(dec, anchors, names, 1.0, initial_state=np.zeros(N_STATES))
        C = costs.funnel_sequence_cost(plan, batch, funnels, num_decisions=K)
        model = SampleRollouts(funnels, names, rng)
        w = disturbances.zero(2, 6, K * 1.0)
        c = costs.rollout_cost(plan, batch, model, w, num_decisions=K)
        self.assertEqual(c.completed.shape, (P, N, 2))
        self.assertTrue(np.all(c.completed >= C.completed[..., None]))
        self.assertTrue(0 < np.mean(C.completed < K) < 1)
        self.assertTrue(np.any(c.completed < K))
        w_adv = adversarial.adversarial_disturbance(plan, batch, lib, BOX, 0.25)
        c_adv = costs.rollout_cost(plan, batch, model, w_adv, per_sequence=True, num_decisions=K)
        self.assertEqual(c_adv.completed.shape, (P, N, 1))
        # The stand-in ignores the signal: the same answers as under the shared signals.
        np.testing.assert_array_equal(c_adv.completed[..., 0], c.completed[..., 0])

    def test_plan_checks(self):
        funnels = {"straight": make_funnel(*straight_boxes())}
        plan = Plan(np.zeros((1, 1, 2), int), np.zeros((1, 1, 2, 3)), ("straight",), 0.5)
        batch = one_field([[0.0, 5.0]], [0.1])
        with self.assertRaisesRegex(ValueError, "last 0.5 s"):
            costs.funnel_sequence_cost(plan, batch, funnels)
        plan = replace(plan, duration=1.0)
        with self.assertRaisesRegex(ValueError, "K = 2 decisions"):
            costs.funnel_sequence_cost(plan, batch, funnels, num_decisions=1)
        with self.assertRaisesRegex(ValueError, "lasts 2.0 s"):
            costs.funnel_sequence_cost(
                plan, batch, {"straight": make_funnel(*straight_boxes(), duration=2.0)}
            )


class TestAdversarialDisturbance(unittest.TestCase):
    def test_pushes_toward_the_nearest_obstacle(self):
        lib = [forward_primitive(0.0)]
        # Field 0: a cylinder 1 m to the right of y = 1.5; field 1: the same, flown 0.5 m above
        # the ground.
        batch = ForestBatch.from_obstacles(
            np.array([[[1.0, 1.5]], [[1.0, 1.5]]]), np.full((2, 1), 0.2)
        )
        K = 3
        anchors = np.zeros((1, 2, K, 3))
        anchors[..., 1] = np.arange(K)
        anchors[0, 0, :, 2], anchors[0, 1, :, 2] = 2.0, 0.5
        dec = np.zeros((1, 2, K), dtype=int)
        dec[0, 1, 2] = -1
        plan = Plan(dec, anchors, (lib[0].name,), 1.0)
        w = adversarial.adversarial_disturbance(plan, batch, lib, BOX, 0.5)
        np.testing.assert_allclose(w.breaks, 0.5 * np.arange(7))
        self.assertEqual(w.values.shape, (2, 6, 6))
        self.assertTrue(np.all(np.abs(w.values) <= BOX))
        self.assertTrue(np.all(np.isin(np.abs(w.values), [0.0, *BOX])))
        # Middles 0.25, 0.75, ... s: the drone at (0, t, 2); the cylinder's axis at
        # (1, 1.5) is nearest (0.8 m off at t = 1.5, walls 4.9 m, ground and ceiling 2 m).
        v = w.values[0]
        for s, t in enumerate(0.25 + 0.5 * np.arange(6)):
            dy = np.sign(1.5 - t)
            np.testing.assert_array_equal(v[s], [0.1, 0.1 * dy, 0.0, -0.025 * dy, 0.025, 0.0])
        # Field 1: the ground is nearest (0.5 m); the sequence ends at the third decision.
        np.testing.assert_array_equal(w.values[1, :4], np.tile([0, 0, -0.1, 0, 0, 0], (4, 1)))
        np.testing.assert_array_equal(w.values[1, 4:], 0.0)

    def test_moment_signs_tilt_the_thrust_toward_the_push(self):
        """Positive roll tilts the body z axis toward -y, positive pitch toward +x
        (``R_WB = Rz Ry Rx``): the moments' signs follow."""
        from drake_funnels.systems.quadrotor import rotation_matrix_from_rpy

        z_roll = rotation_matrix_from_rpy([0.1, 0.0, 0.0])[:, 2]
        z_pitch = rotation_matrix_from_rpy([0.0, 0.1, 0.0])[:, 2]
        self.assertLess(z_roll[1], 0.0)
        self.assertGreater(z_pitch[0], 0.0)
        lib = [forward_primitive(0.0)]
        batch = one_field([[-1.0, 0.5], [3.0, 9.0]], [0.1, 0.1])
        plan = Plan(np.zeros((1, 1, 1), int), np.array([[[[0.0, 1.0, 2.0]]]]), (lib[0].name,), 1.0)
        w = adversarial.adversarial_disturbance(plan, batch, lib, BOX, 1.0).values[0, 0]
        # Nominal middle (0, 1.5, 2): the cylinder at (-1, 0.5) lies toward -x, -y.
        np.testing.assert_array_equal(w, [-0.1, -0.1, 0.0, 0.025, -0.025, 0.0])
        # The roll moment tilts the thrust toward -y, the pitch moment toward -x: the push.
        self.assertEqual(np.sign(w[3]) * np.sign(z_roll[1]), -1.0)
        self.assertEqual(np.sign(w[4]) * np.sign(z_pitch[0]), -1.0)

    def test_refuses_actual_plans_and_bad_boxes(self):
        lib = [forward_primitive(0.0)]
        batch = one_field([[0.0, 5.0]], [0.1])
        plan = Plan(np.zeros((1, 1, 1), int), np.zeros((1, 1, 1, 3)), (lib[0].name,), 1.0)
        with self.assertRaisesRegex(ValueError, "6 entries"):
            adversarial.adversarial_disturbance(plan, batch, lib, BOX[:3], 1.0)
        with self.assertRaisesRegex(ValueError, "nominal plan"):
            adversarial.adversarial_disturbance(
                replace(plan, observe="actual"), batch, lib, BOX, 1.0
            )


if __name__ == "__main__":
    unittest.main()
