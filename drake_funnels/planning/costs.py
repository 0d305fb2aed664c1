"""The two costs of a planned primitive sequence (paper Sec. IV-A, Remark 1, Sec. VI-A).

Both are ``1 - k/K``: k counts the primitives executed before the first one that fails, K the
decisions. Geometry (road frame of ``drake_funnels.scenarios.highway``, m, rad): the ego and
every vehicle are ``vehicle_length x vehicle_width`` rectangles centred on their (x, y); the
others keep heading 0 in their lane. A vehicle's *swept footprint* over a time interval
[t0, t1] is the box x in [x(t0) - L/2, x(t1) + L/2] (``HighwayBatch.swept_x_interval``; exact,
since x(t) is non-decreasing), y in lane centre +- W/2. Overlaps are of positive area
(touching is not a collision), as in ``footprints_overlap``; leaving the road means a part of
the footprint beyond y in ``config.road_y_limits``, as in ``leaves_road``.

**Funnel-sequence cost** ``C(pi, E)``: primitive m fails when, for some funnel interval
[t_i, t_i+1], its box (which contains every reachable state in that interval, nominal motion
included) grown by the footprint over the box's heading range and placed at the anchor meets a
vehicle's swept footprint over the same interval [m T + t_i, m T + t_i+1], or leaves the road.
Computed for all policies and environments at once: identical (environment, decision,
primitive, anchor) cases are evaluated once, and each is tested first against group boxes
(``group_size`` intervals merged) and only where a group meets a vehicle interval by interval,
which gives the same answer as testing every interval.

**Rollout cost** ``c(pi, E, w)``: the closed loop simulated by the batched twin along the
stored decisions, chained (each primitive starts from the previous one's final state,
expressed in the new primitive's local frame: minus the end displacement). Between twin
samples the rollout is the linear interpolation of consecutive samples; for every step its
swept footprint is tested exactly on the road axes (the footprint's axis-aligned extent over
the step's pose box) and, on the ego's own axes at both samples, with the real rotated
rectangle grown by the heading change over the step, so nothing between samples is missed.
Because the road-axis test of a step uses a sub-box of the funnel interval box that holds
both samples, a rollout that stays in its funnels can only fail where the funnel fails:
``c <= C`` (Remark 1), checked in ``tests/test_costs.py``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drake_funnels.planning.planner import Plan, RolloutModel, window
from drake_funnels.rollouts.disturbances import PiecewiseConstantDisturbance
from drake_funnels.scenarios.highway import HighwayBatch, HighwayScenarioConfig

#: Outward padding [m] of every funnel footprint box: covers floating-point rounding in the
#: heading-extent evaluation, so a rollout inside the funnel never fails where it does not.
GEOMETRY_PAD = 1e-9


@dataclass(frozen=True, eq=False)
class CostResult:
    """Costs of planned sequences.

    Attributes:
        cost: ``1 - completed / K``, (P, N) for C, (P, N, D) for c.
        completed: k, primitives executed before the first failure (K if none fails).
        num_decisions: K.
        failed: completed.shape + (K,) whether each primitive fails on its own (whatever
            happened before it), from ``funnel_sequence_cost(..., prune=False)``; else None.
    """

    cost: np.ndarray
    completed: np.ndarray
    num_decisions: int
    failed: np.ndarray | None = None


def footprint_half_extents(theta_lo, theta_hi, length: float, width: float):
    """Largest axis-aligned half extents (along x, along y) [m] of a ``length x width``
    rectangle over all headings in [theta_lo, theta_hi] [rad] (arrays broadcast).

    ``e_x(th) = (L/2)|cos th| + (W/2)|sin th|`` and ``e_y(th) = e_x(th - pi/2)``; their only
    interior maxima (the half diagonal) are at ``+-atan2(W, L) + k pi`` (resp. shifted by
    pi/2), kinks are minima, so the maximum is the half diagonal when such a point lies in the
    range, else the larger endpoint value.
    """
    lo = np.asarray(theta_lo, dtype=float)
    hi = np.asarray(theta_hi, dtype=float)
    a, b = 0.5 * length, 0.5 * width
    diag = np.hypot(a, b)
    phi = np.arctan2(b, a)

    def peak_inside(offset):
        hit = np.zeros(np.broadcast(lo, hi).shape, dtype=bool)
        for c in (phi + offset, -phi + offset):
            k = np.ceil((lo - c) / np.pi)
            hit |= c + k * np.pi <= hi
        return hit

    def along(th, first, second):  # first * |cos th| + second * |sin th|
        return first * np.abs(np.cos(th)) + second * np.abs(np.sin(th))

    e_x = np.where(peak_inside(0.0), diag, np.maximum(along(lo, a, b), along(hi, a, b)))
    e_y = np.where(peak_inside(0.5 * np.pi), diag, np.maximum(along(lo, b, a), along(hi, b, a)))
    return e_x, e_y


@dataclass(frozen=True, eq=False)
class FunnelFootprints:
    """Footprint boxes of a funnel library, local frame (add the anchor's x, y).

    Attributes:
        names: primitives, in decision-index order.
        times: (I+1,) the funnels' shared time grid [s].
        x_lo, x_hi, y_lo, y_hi: (J, I) per interval, the funnel box grown by the footprint's
            half extents over its heading range, padded by ``GEOMETRY_PAD``.
        bounds: (G+1,) interval indices where the groups start (and the last one ends).
        gx_lo, gx_hi, gy_lo, gy_hi: (J, G) hulls of the interval boxes of each group.
    """

    names: tuple[str, ...]
    times: np.ndarray
    x_lo: np.ndarray
    x_hi: np.ndarray
    y_lo: np.ndarray
    y_hi: np.ndarray
    bounds: np.ndarray
    gx_lo: np.ndarray
    gx_hi: np.ndarray
    gy_lo: np.ndarray
    gy_hi: np.ndarray

    @classmethod
    def from_library(
        cls,
        funnels,
        names,
        config: HighwayScenarioConfig,
        group_size: int = 32,
        pad: float = GEOMETRY_PAD,
    ) -> FunnelFootprints:
        """From ``funnels[name]`` (``Funnel`` with states (x, y, theta, ...)) for each name."""
        if not (isinstance(group_size, int) and group_size >= 1):
            raise ValueError(f"group_size must be an integer >= 1, got {group_size!r}")
        fs = [funnels[name] for name in names]
        times = np.asarray(fs[0].times, dtype=float)
        for name, f in zip(names, fs, strict=True):
            if f.num_states < 3:
                raise ValueError(f"funnel {name!r} has {f.num_states} states, need (x, y, theta)")
            if f.times.shape != times.shape or np.any(f.times != times):
                raise ValueError(
                    f"funnel {name!r} has another time grid than {names[0]!r}: the funnel "
                    "cost needs one grid for the whole library"
                )
            if abs(f.duration - config.primitive_duration) > 1e-12:
                raise ValueError(
                    f"funnel {name!r} lasts {f.duration!r} s, the scenario's primitives "
                    f"{config.primitive_duration!r} s"
                )
            for what, arr in (("interval_lo", f.interval_lo), ("interval_hi", f.interval_hi)):
                if not np.all(np.isfinite(arr[:, :3])):
                    raise ValueError(f"funnel {name!r} {what} is not finite")
        lo = np.stack([f.interval_lo[:, :3] for f in fs])  # (J, I, 3)
        hi = np.stack([f.interval_hi[:, :3] for f in fs])
        e_x, e_y = footprint_half_extents(
            lo[..., 2], hi[..., 2], config.vehicle_length, config.vehicle_width
        )
        x_lo, x_hi = lo[..., 0] - e_x - pad, hi[..., 0] + e_x + pad
        y_lo, y_hi = lo[..., 1] - e_y - pad, hi[..., 1] + e_y + pad
        num = lo.shape[1]
        bounds = np.append(np.arange(0, num, group_size), num)
        starts = bounds[:-1]
        return cls(
            names=tuple(names),
            times=times,
            x_lo=x_lo,
            x_hi=x_hi,
            y_lo=y_lo,
            y_hi=y_hi,
            bounds=bounds,
            gx_lo=np.minimum.reduceat(x_lo, starts, axis=1),
            gx_hi=np.maximum.reduceat(x_hi, starts, axis=1),
            gy_lo=np.minimum.reduceat(y_lo, starts, axis=1),
            gy_hi=np.maximum.reduceat(y_hi, starts, axis=1),
        )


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


def _check_plan(plan: Plan, batch: HighwayBatch) -> None:
    if not isinstance(plan, Plan):
        raise ValueError(f"plan must be a Plan, got {type(plan).__name__}")
    if plan.num_environments != len(batch):
        raise ValueError(
            f"plan is for {plan.num_environments} environments, batch has {len(batch)}"
        )
    if abs(plan.duration - batch.config.primitive_duration) > 1e-12:
        raise ValueError(
            f"plan primitives last {plan.duration!r} s, the scenario's "
            f"{batch.config.primitive_duration!r} s"
        )
    if plan.num_decisions > batch.config.num_primitives:
        raise ValueError(
            f"plan has K = {plan.num_decisions} decisions, the scenario only "
            f"{batch.config.num_primitives}"
        )
    if np.any(plan.anchors[..., 2] != 0.0):
        raise ValueError("anchors must have heading 0: funnels are placed by translation")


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
        group_size: intervals per group box of the broad phase (any value gives the same
            answer; only the speed changes).
        chunk: distinct (environment, primitive, anchor) cases tested at once (bounds memory:
            about ``chunk * V * (I / group_size)`` booleans).
        prune: skip the primitives after a sequence's first failure (they cannot change C);
            with False every primitive is tested and ``failed`` is returned.

    Returns:
        cost and completed of shape ``plan.decisions.shape[:-1]``.
    """
    _check_plan(plan, batch)
    config = batch.config
    geom = FunnelFootprints.from_library(funnels, plan.names, config, group_size)
    traffic = _Traffic(batch)
    T, K, N = plan.duration, plan.num_decisions, len(batch)
    dec = plan.decisions
    lead = dec.shape[:-1]
    env = np.broadcast_to(np.arange(N).reshape((1, N) + (1,) * (dec.ndim - 3)), lead).reshape(-1)
    dec = dec.reshape(-1, K)
    anc = plan.anchors.reshape(-1, K, 3)
    completed = np.full(dec.shape[0], K, dtype=np.int64)
    failed = np.zeros(dec.shape, dtype=bool)
    for m in range(K):
        rows = np.flatnonzero(completed == K) if prune else np.arange(dec.shape[0])
        if rows.size == 0:
            break
        j = dec[rows, m]
        failed[rows[j < 0], m] = True  # nothing was composable: the sequence ends here
        live = rows[j >= 0]
        if live.size:
            failed[live, m] = _funnel_failures(
                geom, batch, traffic, env[live], dec[live, m], anc[live, m], m * T, chunk
            )
        completed = np.where((completed == K) & failed[:, m], m, completed)
    completed = completed.reshape(lead)
    return CostResult(
        cost=1.0 - completed / K,
        completed=completed,
        num_decisions=K,
        failed=None if prune else failed.reshape(lead + (K,)),
    )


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
    np.logical_or.at(hit, u, meet.any(axis=1))
    return hit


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
    if np.any(np.abs(dth) >= 0.5 * np.pi):
        raise ValueError("heading changes by pi/2 or more within one step: use a smaller step")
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


def _rows(plan: Plan, disturbance: PiecewiseConstantDisturbance):
    """Flattened (p, n, d) rollouts: decisions (R, K), anchors (R, K, 3), env, signal index."""
    P, N, K = plan.num_policies, plan.num_environments, plan.num_decisions
    D = disturbance.num_rollouts
    if plan.observe == "actual":
        ref = plan.disturbance
        same = (
            ref is not None
            and ref.breaks.shape == disturbance.breaks.shape
            and ref.values.shape == disturbance.values.shape
            and np.array_equal(ref.breaks, disturbance.breaks)
            and np.array_equal(ref.values, disturbance.values)
        )
        if not same:
            raise ValueError(
                'an observe="actual" plan can only be rolled out under the disturbance it was '
                "planned with"
            )
    dec = np.broadcast_to(plan.decisions_4d(), (P, N, D, K)).reshape(-1, K)
    anc = np.broadcast_to(plan.anchors_4d(), (P, N, D, K, 3)).reshape(-1, K, 3)
    env = np.broadcast_to(np.arange(N)[None, :, None], (P, N, D)).reshape(-1)
    sig = np.broadcast_to(np.arange(D), (P, N, D)).reshape(-1)
    return dec, anc, env, sig


def rollout_cost(
    plan: Plan,
    batch: HighwayBatch,
    rollouts: RolloutModel,
    disturbance: PiecewiseConstantDisturbance,
    chunk: int = 2048,
) -> CostResult:
    """``c(pi, E, w)`` for every (policy, environment, signal): (P, N, D) (module docstring).

    Args:
        plan: the decisions (a nominal plan is rolled out under every signal; an "actual" plan
            only under the signals it was made with).
        rollouts: twin models of the plan's primitives.
        disturbance: D zero-order-hold signals on [0, K T] (global time), inside the box.
        chunk: rollouts simulated at once (bounds memory: ``chunk * (T/step + 1) * 3``
            floats).
    """
    _check_plan(plan, batch)
    if rollouts.names != plan.names:
        raise ValueError(f"rollouts are for primitives {rollouts.names}, plan for {plan.names}")
    dec, anc, env, sig = _rows(plan, disturbance)
    K, T = plan.num_decisions, plan.duration
    disp = rollouts.end_displacements()
    completed = np.full(len(dec), K, dtype=np.int64)
    for s in range(0, len(dec), chunk):
        rows = np.arange(s, min(s + chunk, len(dec)))
        x = np.broadcast_to(plan.initial_state, (len(rows), 3)).copy()
        for m in range(K):
            live = completed[rows] == K
            j = dec[rows, m]
            completed[rows[live & (j < 0)]] = m
            live &= j >= 0
            if not np.any(live):
                break
            r = rows[live]
            signal = window(disturbance, m * T, T).select(sig[r])
            times, states = rollouts.simulate(j[live], x[live], signal)
            glob = states + anc[r, m][:, None, :]
            fail = step_hits(glob, env[r], m * T + times, batch)
            completed[r[fail]] = m
            x[live] = states[:, -1] - disp[j[live]]
    completed = completed.reshape(plan.num_policies, plan.num_environments, -1)
    return CostResult(cost=1.0 - completed / K, completed=completed, num_decisions=K)


def rollout_cost_simulator(
    plan: Plan,
    batch: HighwayBatch,
    library,
    disturbance: PiecewiseConstantDisturbance,
    policy: int,
    environment: int,
    signal: int = 0,
    closed_loop=None,
    settings=None,
    step: float = 1.0 / 256.0,
) -> tuple[int, np.ndarray]:
    """Reference for ``rollout_cost`` on one (policy, environment, signal): Drake's
    ``Simulator`` on each primitive's closed-loop Diagram (reference from a
    ``TrajectorySource``), chained like the twin, sampled every ``step``, checked by the same
    geometry.

    Returns:
        (completed k, road-frame states (K', S+1, n) of the K' primitives simulated).
    """
    from drake_funnels.rollouts.simulator import ClosedLoopSimulator, IntegratorSettings

    if closed_loop is None:
        from drake_funnels.robots import car

        closed_loop = car.closed_loop
    _check_plan(plan, batch)
    dec4 = plan.decisions_4d()
    d_index = signal if dec4.shape[2] > 1 else 0
    decisions = dec4[policy, environment, d_index]
    anchors = plan.anchors_4d()[policy, environment, d_index]
    prims = {p.name: p for p in library}
    settings = settings if settings is not None else IntegratorSettings("runge_kutta3", step)
    sims: dict[int, ClosedLoopSimulator] = {}
    T, K = plan.duration, plan.num_decisions
    times = step * np.arange(int(round(T / step)) + 1)
    x = np.asarray(plan.initial_state, dtype=float).copy()
    one = disturbance.select([signal])
    out = []
    for m in range(K):
        j = int(decisions[m])
        if j < 0:
            return m, np.array(out)
        prim = prims[plan.names[j]]
        if j not in sims:
            sims[j] = ClosedLoopSimulator(closed_loop(prim), settings)
        states = sims[j].rollout(x, window(one, m * T, T), times, index=0)
        glob = states + np.pad(anchors[m], (0, states.shape[1] - 3))
        out.append(glob)
        if step_hits(glob[None], np.array([environment]), m * T + times, batch)[0]:
            return m, np.array(out)
        x = states[-1].copy()
        x[:3] -= np.asarray(prim.end_displacement, dtype=float)[:3]
    return K, np.array(out)
