"""The highway's two costs (paper Sec. VI-A): funnels and rollouts against exact traffic.

Both are ``1 - k/K`` (``drake_funnels.planning.costs``); here is what failing means on the
highway. Geometry (road frame of ``drake_funnels.scenarios.highway.traffic``, m, rad): the
ego and every vehicle are ``vehicle_length x vehicle_width`` rectangles centred on their
(x, y); the others keep heading 0 in their lane. A vehicle's *swept footprint* over a time
interval [t0, t1] is the box x in [x(t0) - L/2, x(t1) + L/2] (``HighwayBatch.swept_x_interval``;
exact, since x(t) is non-decreasing), y in lane centre +- W/2. Overlaps are of positive area
(touching is not a collision), as in ``footprints_overlap``; leaving the road means a part of
the footprint beyond y in ``config.road_y_limits``, as in ``leaves_road``.

**Funnel-sequence cost** ``C(pi, E)`` (:func:`funnel_sequence_cost`): primitive m fails when,
for some funnel interval [t_i, t_i+1], its box (which contains every reachable state in that
interval, nominal motion included) grown by the footprint over the box's heading range and
placed at the anchor meets a vehicle's swept footprint over the same interval
[m T + t_i, m T + t_i+1], unless the two are apart along the car's own axes at every heading
of the box (``footprints.ego_axes_separated``, the heading range in
``config.heading_pieces`` pieces), or when it leaves the road. Computed for all policies and
environments at once (:class:`HighwayFunnelTest`): identical (environment, decision,
primitive, anchor) cases are evaluated once, and each is tested first against group boxes
(``group_size`` intervals merged) and only where a group meets a vehicle interval by
interval, which gives the same answer as testing every interval.

**Rollout cost** ``c(pi, E, w)`` (:func:`rollout_cost`): the closed loop simulated by the
batched twin along the stored decisions, chained. Between twin samples the rollout is the
linear interpolation of consecutive samples; for every step its swept footprint is tested
exactly on the road axes (the footprint's axis-aligned extent over the step's pose box) and,
on the ego's own axes at both samples, with the real rotated rectangle grown by the heading
change over the step, so nothing between samples is missed (:func:`step_hits`). Because the
road-axis test of a step uses a sub-box of the funnel interval box that holds both samples,
and its own-axes test uses the footprint grown by the step's turn, which the funnel's
own-axes check allows for up to ``config.max_step_turn`` (a step turning more is refused), a
rollout that stays in its funnels can only fail where the funnel fails: ``c <= C``
(Remark 1), checked in ``tests/test_costs.py`` and ``tests/test_own_axes.py``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence

import numpy as np

from drake_funnels.planning.costs import (
    CostResult,
    check_plan,
    cost_from_funnel_tests,
    cost_from_rollouts,
    cost_from_simulator,
)
from drake_funnels.planning.plans import Plan
from drake_funnels.planning.rollout_model import RolloutModel
from drake_funnels.primitives.base import MotionPrimitive
from drake_funnels.rollouts.disturbances import PiecewiseConstantDisturbance
from drake_funnels.rollouts.simulator import IntegratorSettings
from drake_funnels.scenarios.highway.footprints import (
    GEOMETRY_PAD,
    FunnelFootprints,
    ego_axes_separated,
    footprint_half_extents,
)
from drake_funnels.scenarios.highway.traffic import HighwayBatch


class _Traffic:
    """Exact vehicle x at arbitrary (environment, vehicle, time) triples: the same formula, in
    the same floating-point operations, as ``HighwayBatch.positions``."""

    def __init__(self, batch: HighwayBatch):
        c = batch.config
        self.period = c.speed_switch_period
        self.num_segments = c.num_speed_segments
        self.horizon = c.horizon
        self.speeds = batch.speeds
        steps = np.cumsum(batch.speeds * c.speed_switch_period, axis=-1)
        x0 = batch.initial_x[..., None]
        self.knots = np.concatenate([x0, x0 + steps], -1)
        self.y = batch.vehicle_y

    def x(self, env: np.ndarray, veh: np.ndarray, t: np.ndarray) -> np.ndarray:
        """x [m] of vehicle ``veh`` (H,) of environment ``env`` (H,) at times t (H, L)."""
        if t.size and (t.min() < 0 or t.max() > self.horizon):
            raise ValueError(f"t must lie in [0, {self.horizon}] s")
        seg = np.clip(np.floor(t / self.period).astype(np.int64), 0, self.num_segments - 1)
        tau = t - seg * self.period
        e, v = env[:, None], veh[:, None]
        return self.knots[e, v, seg] + self.speeds[e, v, seg] * tau


def check_highway_plan(plan: Plan, batch: HighwayBatch) -> None:
    """Raises unless ``plan`` was made in ``batch`` (``planning.costs.check_plan``) with
    heading-0 anchors (funnels are placed by translation)."""
    config = batch.config
    check_plan(plan, len(batch), config.primitive_duration, config.num_primitives)
    if np.any(plan.anchors[..., 2] != 0.0):
        raise ValueError("anchors must have heading 0: funnels are placed by translation")


class HighwayFunnelTest:
    """The highway's funnel test (``planning.costs.FunnelTest``): whether funnel j placed at
    an anchor at time t0 meets a vehicle's swept footprint or leaves the road.

    Args:
        batch: the environments.
        funnels: ``funnels[name]`` for every name in ``names``.
        names: primitives, in decision-index order.
        group_size: intervals per group box of the broad phase (any value gives the same
            answer; only the speed changes).
        chunk: distinct (environment, primitive, anchor) cases tested at once (bounds memory:
            about ``chunk * V * (I / group_size)`` booleans).
    """

    def __init__(
        self,
        batch: HighwayBatch,
        funnels,
        names: Sequence[str],
        group_size: int = 32,
        chunk: int = 4096,
    ):
        self.batch = batch
        self.geometry = FunnelFootprints.from_library(funnels, names, batch.config, group_size)
        self.traffic = _Traffic(batch)
        self.chunk = chunk

    def __call__(self, env, j, anchor, t0: float) -> np.ndarray:
        return _funnel_failures(
            self.geometry, self.batch, self.traffic, env, j, anchor, t0, self.chunk
        )


def funnel_sequence_cost(
    plan: Plan,
    batch: HighwayBatch,
    funnels,
    group_size: int = 32,
    chunk: int = 4096,
    prune: bool = True,
) -> CostResult:
    """``C(pi, E)`` for every sequence of ``plan`` (module docstring).

    Args:
        plan: P x N sequences (or P x N x D for an "actual" plan).
        batch: the N environments the plan was made in.
        funnels: ``funnels[name]`` for every name in ``plan.names``.
        group_size, chunk: as :class:`HighwayFunnelTest`.
        prune: skip the primitives after a sequence's first failure (they cannot change C);
            with False every primitive is tested and ``failed`` is returned.

    Returns:
        cost and completed of shape ``plan.decisions.shape[:-1]``.
    """
    check_highway_plan(plan, batch)
    fails = HighwayFunnelTest(batch, funnels, plan.names, group_size, chunk)
    return cost_from_funnel_tests(plan, fails, prune)


def _funnel_failures(geom, batch, traffic, env, j, anchor, t0, chunk) -> np.ndarray:
    """(R,) whether funnel j[r] placed at anchor[r] at time t0 meets a vehicle of env[r] or
    leaves the road; identical cases are tested once."""
    config = batch.config
    a, b = 0.5 * config.vehicle_length, 0.5 * config.vehicle_width
    road_lo, road_hi = config.road_y_limits
    keys = np.column_stack([env, j, anchor[:, 0], anchor[:, 1]])
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    u_env, u_j = uniq[:, 0].astype(np.int64), uniq[:, 1].astype(np.int64)
    ax, ay = uniq[:, 2], uniq[:, 3]
    fail = (geom.y_lo.min(axis=1)[u_j] + ay < road_lo) | (geom.y_hi.max(axis=1)[u_j] + ay > road_hi)
    # Vehicles' swept x over each group of this decision: (G, N, V).
    g_lo, g_hi = batch.swept_x_interval(
        t0 + geom.times[geom.bounds[:-1]], t0 + geom.times[geom.bounds[1:]]
    )
    for s in range(0, len(uniq), chunk):
        sl = slice(s, s + chunk)
        fail[sl] |= _funnel_hits(
            geom, traffic, g_lo, g_hi, u_env[sl], u_j[sl], ax[sl], ay[sl], t0, (a, b)
        )
    return fail[inverse.reshape(-1)]


def _funnel_hits(geom, traffic, g_lo, g_hi, env, j, ax, ay, t0, half) -> np.ndarray:
    """(U,) whether funnel j placed at (ax, ay) at time t0 meets a vehicle of ``env``;
    ``half``: the vehicles' half length and half width [m]."""
    a, b = half
    veh_y = traffic.y
    # Broad phase: group hulls against the vehicles' swept footprints over the group.
    vlo = np.moveaxis(g_lo[:, env], 0, 1) - a  # (U, G, V)
    vhi = np.moveaxis(g_hi[:, env], 0, 1) + a
    vy = veh_y[env][:, None, :]  # (U, 1, V)
    near = (
        (geom.gx_lo[j][..., None] + ax[:, None, None] < vhi)
        & (vlo < geom.gx_hi[j][..., None] + ax[:, None, None])
        & (geom.gy_lo[j][..., None] + ay[:, None, None] < vy + b)
        & (vy - b < geom.gy_hi[j][..., None] + ay[:, None, None])
    )
    u, g, v = np.nonzero(near)
    hit = np.zeros(len(env), dtype=bool)
    if u.size == 0:
        return hit
    # Narrow phase: every interval of the groups that met a vehicle.
    start, stop = geom.bounds[g], geom.bounds[g + 1]
    width = int((stop - start).max())
    idx = np.minimum(start[:, None] + np.arange(width), stop[:, None] - 1)  # (H, width)
    tk = t0 + geom.times
    x_lo = traffic.x(env[u], v, tk[idx])  # vehicle centre x at each interval's ends
    x_hi = traffic.x(env[u], v, tk[idx + 1])
    jj = j[u][:, None]
    y = traffic.y[env[u], v][:, None]
    meet = (
        (geom.x_lo[jj, idx] + ax[u][:, None] < x_hi + a)
        & (x_lo - a < geom.x_hi[jj, idx] + ax[u][:, None])
        & (geom.y_lo[jj, idx] + ay[u][:, None] < y + b)
        & (y - b < geom.y_hi[jj, idx] + ay[u][:, None])
    )
    h, w = np.nonzero(meet)  # boxes that meet may still be apart along the car's own axes
    shift = np.stack([ax[u][h], ay[u][h], np.zeros(h.size)], -1)
    y_h = np.broadcast_to(y, meet.shape)[h, w]
    meet[h, w] = ~_own_axes_apart(
        geom,
        geom.pose_lo[jj[h, 0], idx[h, w]] + shift,
        geom.pose_hi[jj[h, 0], idx[h, w]] + shift,
        np.stack([x_lo[h, w] - a, y_h - b], -1),
        np.stack([x_hi[h, w] + a, y_h + b], -1),
    )
    np.logical_or.at(hit, u, meet.any(axis=1))
    return hit


def _own_axes_apart(geom, pose_lo, pose_hi, box_lo, box_hi) -> np.ndarray:
    """``footprints.ego_axes_separated`` with the scenario's car, turn and pieces."""
    c = geom.config
    return ego_axes_separated(
        pose_lo,
        pose_hi,
        box_lo,
        box_hi,
        c.vehicle_length,
        c.vehicle_width,
        c.max_step_turn,
        c.heading_pieces,
        GEOMETRY_PAD,
    )


def funnel_contacts(
    geom: FunnelFootprints, batch: HighwayBatch, env: int, j: int, anchor, t0: float
) -> tuple[np.ndarray, np.ndarray]:
    """Why one funnel fails, interval by interval: the same tests as the funnel test, on one
    case and without a broad phase (for diagnosis; ``tests/test_costs.py`` checks that they
    agree).

    Returns:
        (road (I,) whether interval i's footprint box leaves the road, vehicles (I, V) whether
        it meets vehicle v's swept footprint over the interval).
    """
    config = batch.config
    a, b = 0.5 * config.vehicle_length, 0.5 * config.vehicle_width
    road_lo, road_hi = config.road_y_limits
    ax, ay = float(anchor[0]), float(anchor[1])
    x_lo, x_hi = geom.x_lo[j] + ax, geom.x_hi[j] + ax  # (I,)
    y_lo, y_hi = geom.y_lo[j] + ay, geom.y_hi[j] + ay
    road = (y_lo < road_lo) | (y_hi > road_hi)
    tk = t0 + geom.times
    traffic = _Traffic(batch)
    num = traffic.y.shape[1]
    envs, vehs = np.full(num, env), np.arange(num)
    x0 = traffic.x(envs, vehs, np.broadcast_to(tk[:-1], (num, len(tk) - 1))).T  # (I, V)
    x1 = traffic.x(envs, vehs, np.broadcast_to(tk[1:], (num, len(tk) - 1))).T
    y = np.broadcast_to(traffic.y[env][None, :], x0.shape)
    vehicles = (
        (x_lo[:, None] < x1 + a)
        & (x0 - a < x_hi[:, None])
        & (y_lo[:, None] < y + b)
        & (y - b < y_hi[:, None])
    )
    shift = np.array([ax, ay, 0.0])
    apart = _own_axes_apart(
        geom,
        np.broadcast_to((geom.pose_lo[j] + shift)[:, None], x0.shape + (3,)),
        np.broadcast_to((geom.pose_hi[j] + shift)[:, None], x0.shape + (3,)),
        np.stack([x0 - a, y - b], -1),
        np.stack([x1 + a, y + b], -1),
    )
    return road, vehicles & ~apart


# -- rollout cost --------------------------------------------------------------------------


def step_hits(
    states: np.ndarray,
    env: np.ndarray,
    t: np.ndarray,
    batch: HighwayBatch,
) -> np.ndarray:
    """Whether each rollout's motion meets a vehicle or leaves the road.

    Args:
        states: (R, S+1, >=3) road-frame poses (x [m], y [m], theta [rad]) at sample times.
        env: (R,) environment index of each rollout.
        t: (S+1,) the global sample times [s].
        batch: the environments.

    Returns:
        (R,) True where, for some step [t_s, t_s+1], the footprint swept by the linear
        interpolation of the two samples meets a vehicle's swept footprint over the step, or
        leaves the road (module docstring).
    """
    config = batch.config
    a, b = 0.5 * config.vehicle_length, 0.5 * config.vehicle_width
    p = np.asarray(states, dtype=float)[..., :3]
    if not np.all(np.isfinite(p)):
        bad = np.argwhere(~np.all(np.isfinite(p), axis=(1, 2)))[:, 0]
        raise ValueError(f"rollout states are not finite (rollouts {bad[:5].tolist()} ...)")
    A, B = p[:, :-1], p[:, 1:]
    dth = B[..., 2] - A[..., 2]
    if np.any(np.abs(dth) > config.max_step_turn):
        r, s = np.unravel_index(np.argmax(np.abs(dth)), dth.shape)
        raise ValueError(
            f"rollout {r} turns by {abs(dth[r, s]):.4g} rad in step {s}, more than "
            f"HighwayScenarioConfig.max_step_turn = {config.max_step_turn!r} rad, which the "
            "funnel test allows for (c <= C needs it): use a smaller twin step"
        )
    lo, hi = np.minimum(A, B), np.maximum(A, B)  # (R, S, 3) pose box of each step
    e_x, e_y = footprint_half_extents(lo[..., 2], hi[..., 2], 2 * a, 2 * b)
    road_lo, road_hi = config.road_y_limits
    hit = np.any((lo[..., 1] - e_y < road_lo) | (hi[..., 1] + e_y > road_hi), axis=1)

    # Broad phase per (rollout, vehicle) over the whole sequence of steps.
    ex_all = e_x.max(axis=1)
    ey_all = e_y.max(axis=1)
    v_lo, v_hi = batch.swept_x_interval(t[0], t[-1])  # (N, V)
    vy = batch.vehicle_y
    r, v = np.nonzero(
        (lo[:, :, 0].min(1)[:, None] - ex_all[:, None] < v_hi[env] + a)
        & (v_lo[env] - a < hi[:, :, 0].max(1)[:, None] + ex_all[:, None])
        & (lo[:, :, 1].min(1)[:, None] - ey_all[:, None] < vy[env] + b)
        & (vy[env] - b < hi[:, :, 1].max(1)[:, None] + ey_all[:, None])
    )
    if r.size == 0:
        return hit
    traffic = _Traffic(batch)
    xs = traffic.x(env[r], v, np.broadcast_to(t, (r.size, t.size)))  # (H, S+1)
    x0, x1 = xs[:, :-1] - a, xs[:, 1:] + a  # vehicle swept footprint over each step
    y = vy[env[r], v][:, None]
    y0, y1 = y - b, y + b
    lo_r, hi_r, ex_r, ey_r = lo[r], hi[r], e_x[r], e_y[r]
    meet = (
        (lo_r[..., 0] - ex_r < x1)
        & (x0 < hi_r[..., 0] + ex_r)
        & (lo_r[..., 1] - ey_r < y1)
        & (y0 < hi_r[..., 1] + ey_r)
    )
    # The ego's own axes at both samples; the vehicle box has centre c, half widths h.
    cx, cy = 0.5 * (x0 + x1), np.broadcast_to(y, x0.shape)
    hx, hy = 0.5 * (x1 - x0), b
    grow = np.abs(np.sin(dth[r]))
    for pose in (A[r], B[r]):
        c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
        for ux, uy, ego_half in ((c, s, a + b * grow), (-s, c, b + a * grow)):
            centre_a = A[r][..., 0] * ux + A[r][..., 1] * uy
            centre_b = B[r][..., 0] * ux + B[r][..., 1] * uy
            e_lo = np.minimum(centre_a, centre_b) - ego_half
            e_hi = np.maximum(centre_a, centre_b) + ego_half
            vc = cx * ux + cy * uy
            vr = hx * np.abs(ux) + hy * np.abs(uy)
            meet &= (e_lo < vc + vr) & (vc - vr < e_hi)
    np.logical_or.at(hit, r, meet.any(axis=1))
    return hit


def rollout_cost(
    plan: Plan,
    batch: HighwayBatch,
    rollouts: RolloutModel,
    disturbance: PiecewiseConstantDisturbance,
    chunk: int = 2048,
) -> CostResult:
    """``c(pi, E, w)`` for every (policy, environment, signal): (P, N, D) (module docstring;
    ``planning.costs.cost_from_rollouts`` with :func:`step_hits`)."""
    check_highway_plan(plan, batch)
    return cost_from_rollouts(
        plan, rollouts, disturbance, functools.partial(step_hits, batch=batch), chunk
    )


def rollout_cost_simulator(
    plan: Plan,
    batch: HighwayBatch,
    library: Sequence[MotionPrimitive],
    disturbance: PiecewiseConstantDisturbance,
    policy: int,
    environment: int,
    signal: int = 0,
    *,
    closed_loop: Callable[..., object],
    settings: IntegratorSettings | None = None,
    step: float = 1.0 / 256.0,
) -> tuple[int, np.ndarray]:
    """Reference for :func:`rollout_cost` on one (policy, environment, signal): Drake's
    ``Simulator`` on ``closed_loop(primitive)`` (e.g. ``car.closed_loop``), checked by
    :func:`step_hits` (``planning.costs.cost_from_simulator``).

    Returns:
        (completed k, road-frame states (K', S+1, n) of the K' primitives simulated).
    """
    check_highway_plan(plan, batch)
    fails = functools.partial(step_hits, batch=batch)
    return cost_from_simulator(
        plan, library, closed_loop, disturbance, fails, policy, environment, signal, settings, step
    )
