"""The highway funnel test's own-axes check (``footprints.ego_axes_separated``): sound for
collisions (no footprint of a pose in the box meets a box it calls apart, by sampling and an
exact rectangle test), never below the rollout test (no step the rollout test calls a hit lies
in a box it calls apart: ``c <= C``), and that check finds the violation of a deliberately
unsound variant (no growth for the step's turn). Budget: ~10 s."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from drake_funnels.scenarios.highway import costs
from drake_funnels.scenarios.highway.footprints import (
    ego_axes_separated,
    footprint_half_extents,
)
from drake_funnels.scenarios.highway.traffic import (
    HighwayBatch,
    HighwayScenarioConfig,
    footprint_corners,
)

CONFIG = replace(HighwayScenarioConfig(), num_vehicles=1)
L, W = CONFIG.vehicle_length, CONFIG.vehicle_width
CAR = np.array([30.0, 8.0])  # the parked car's centre (lane 2) [m]
CAR_LO, CAR_HI = CAR - [L / 2, W / 2], CAR + [L / 2, W / 2]


def parked_car() -> HighwayBatch:
    return HighwayBatch(
        CONFIG,
        seeds=np.array([0]),
        ego_lane=np.array([2]),
        lanes=np.array([[2]]),
        initial_x=np.array([[CAR[0]]]),
        speeds=np.zeros((1, 1, CONFIG.num_speed_segments)),
    )


def random_pose_boxes(rng, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Pose boxes around the parked car, most of them with a footprint hull that meets it."""
    centre = CAR + rng.uniform([-8.0, -3.5], [8.0, 3.5], (count, 2))
    theta = rng.uniform(-0.35, 0.35, count)
    half = np.column_stack(
        [rng.uniform(0, 0.5, count), rng.uniform(0, 0.4, count), rng.uniform(0, 0.2, count)]
    )
    mid = np.column_stack([centre, theta])
    return mid - half, mid + half


def hull_meets(lo, hi) -> np.ndarray:
    e_x, e_y = footprint_half_extents(lo[:, 2], hi[:, 2], L, W)
    return (
        (lo[:, 0] - e_x < CAR_HI[0])
        & (CAR_LO[0] < hi[:, 0] + e_x)
        & (lo[:, 1] - e_y < CAR_HI[1])
        & (CAR_LO[1] < hi[:, 1] + e_y)
    )


def rectangle_meets_car(xy, theta) -> np.ndarray:
    """Exact: whether footprints (..., 2), (...,) overlap the parked car (separating axes of
    two rectangles: the world's two and the footprint's two)."""
    corners = footprint_corners(xy, theta, CONFIG)  # (..., 4, 2)
    car = np.array([[CAR_LO[0], CAR_LO[1]], [CAR_HI[0], CAR_LO[1]], CAR_HI, [CAR_LO[0], CAR_HI[1]]])
    c, s = np.cos(theta), np.sin(theta)
    meets = np.ones(theta.shape, dtype=bool)
    for u in (
        np.array([1.0, 0.0]),
        np.array([0.0, 1.0]),
        np.stack([c, s], -1),
        np.stack([-s, c], -1),
    ):
        u = np.broadcast_to(u, theta.shape + (2,))
        ego = np.einsum("...kd,...d->...k", corners, u)
        other = np.einsum("kd,...d->...k", car, u)
        meets &= (ego.min(-1) < other.max(-1)) & (other.min(-1) < ego.max(-1))
    return meets


def sample_in(lo, hi, rng, count):
    return lo + rng.uniform(0, 1, (count,) + lo.shape) * (hi - lo)


def test_apart_boxes_hold_no_colliding_footprint():
    rng = np.random.default_rng(0)
    lo, hi = random_pose_boxes(rng, 3000)
    apart = ego_axes_separated(
        lo, hi, CAR_LO, CAR_HI, L, W, CONFIG.max_step_turn, CONFIG.heading_pieces
    )
    meets = hull_meets(lo, hi)
    assert np.sum(apart & meets) >= 50  # it removes hull overlaps ...
    poses = sample_in(lo[apart], hi[apart], rng, 400)  # (400, B, 3)
    assert not np.any(rectangle_meets_car(poses[..., :2], poses[..., 2]))  # ... soundly
    # and the sampling sees collisions in boxes it does not call apart
    poses = sample_in(lo[~apart & meets], hi[~apart & meets], rng, 400)
    assert np.any(rectangle_meets_car(poses[..., :2], poses[..., 2]))


@pytest.mark.parametrize("step_turn, sound", [(CONFIG.max_step_turn, True), (0.0, False)])
def test_no_rollout_step_in_an_apart_box_is_a_hit(step_turn, sound):
    """Steps of two samples in a box, turning by up to ``max_step_turn``: the rollout test
    (``costs.step_hits``) never reports a hit in a box called apart with the real growth;
    without the growth for the turn it does (the check can fail)."""
    rng = np.random.default_rng(1)
    batch = parked_car()
    lo, hi = random_pose_boxes(rng, 4000)
    apart = ego_axes_separated(lo, hi, CAR_LO, CAR_HI, L, W, step_turn, CONFIG.heading_pieces)
    lo, hi = lo[apart], hi[apart]
    a = sample_in(lo, hi, rng, 60).reshape(-1, 3)
    b = sample_in(lo, hi, rng, 60).reshape(-1, 3)
    # the second sample's heading within max_step_turn of the first's, inside the box
    box_lo, box_hi = np.tile(lo, (60, 1)), np.tile(hi, (60, 1))
    turn = rng.uniform(-1, 1, len(a)) * CONFIG.max_step_turn
    b[:, 2] = np.clip(a[:, 2] + turn, box_lo[:, 2], box_hi[:, 2])
    states = np.stack([a, b], axis=1)  # (R, 2, 3)
    hits = costs.step_hits(
        states, np.zeros(len(states), dtype=int), np.array([0.0, 1 / 256]), batch
    )
    off_road = np.any(
        (states[..., 1] - 2.0 < CONFIG.road_y_limits[0])
        | (states[..., 1] + 2.0 > CONFIG.road_y_limits[1]),
        axis=1,
    )
    hits &= ~off_road  # the road is not what the check is about
    if sound:
        assert not np.any(hits)
    else:
        assert np.any(hits)


def test_a_step_turning_more_than_allowed_is_refused():
    states = np.array([[[0.0, 8.0, 0.0], [0.04, 8.0, 0.06]]])
    with pytest.raises(ValueError, match="turns by 0.06 rad.*max_step_turn"):
        costs.step_hits(states, np.array([0]), np.array([0.0, 1 / 256]), parked_car())
    with pytest.raises(ValueError, match="step_turn must lie in"):
        ego_axes_separated(np.zeros(3), np.zeros(3), CAR_LO, CAR_HI, L, W, -0.1)
    with pytest.raises(ValueError, match="max_step_turn must be positive"):
        HighwayScenarioConfig(max_step_turn=0.0)
