"""The forest's two costs (paper Sec. VI-B): funnels and rollouts against the obstacle field.

Both are ``1 - k/K`` (``drake_funnels.planning.costs``); here is what failing means in the
forest. Geometry (world frame of ``drake_funnels.scenarios.forest.field``, m, rad): vertical
cylinders of infinite height, side walls with inner faces at ``x = +-config.wall_inner_x``, a
ceiling with lower face at ``z = config.ceiling_z`` and the ground at z = 0; the drone's
collision body is the disc of ``drake_funnels.scenarios.forest.body``, whose horizontal and
vertical reach ``rho_h(alpha)``, ``rho_v(alpha)`` grow with its tilt alpha. A collision is an
overlap of positive depth (touching is not a collision). A box of centre positions
``[x_lo, x_hi] x [y_lo, y_hi] x [z_lo, z_hi]`` whose disc tilts at most alpha *meets*

- a cylinder (centre c, radius r) when the 2-D distance from c to the xy box is below
  ``r + rho_h`` (exact for the box grown by a disc of radius ``rho_h``);
- a wall when ``x_hi + rho_h > wall_inner_x`` or ``x_lo - rho_h < -wall_inner_x``;
- the ground when ``z_lo - rho_v < 0``, the ceiling when ``z_hi + rho_v > ceiling_z``.

Beyond the tilt ``atan(R / h)`` where the reach formulas stop (and for roll or pitch bounds
at or past pi/2, where no tilt bound is computed) both reaches are taken as
``sqrt(R^2 + h^2)``, the largest distance of any point of the disc from its centre, so the
reach stays a non-decreasing over-approximation in the tilt.

**Funnel-sequence cost** ``C(pi, E)`` (:func:`funnel_sequence_cost`): primitive m fails when,
for some interval [t_i, t_i+1] of its funnel, the interval box's positions placed at the anchor
(world = local + anchor), with the disc at the box's tilt bound (``body.tilt_bound`` of its
roll and pitch columns 3 and 4), meet an obstacle (:class:`ForestFunnelTest`). The field is
static, so time does not enter. Computed for all policies and environments at once:
identical (environment, primitive, anchor) cases are tested once; walls, ground and ceiling
against each funnel's extremes over its intervals (the same answer as interval by interval),
cylinders first against the funnel's hull, then against group hulls (``group_size`` intervals
merged), and only where a group is near interval by interval, which gives the same answer as
testing every interval. The reaches carry an outward pad :data:`GEOMETRY_PAD` (1e-9 m) against
rounding: a clearance below it counts as a collision.

**Rollout cost** ``c(pi, E, w)`` (:func:`rollout_cost`): the closed loop simulated by the
batched twin along the stored decisions, chained. Each step between consecutive samples
(:func:`step_hits`) is tested as a box: the hull of the two samples' positions, with the disc
at the larger of the two samples' exact tilts. The hull holds the straight segment between the
samples, and since ``log cos(roll) + log cos(pitch)`` is concave on ``|roll|, |pitch| < pi/2``
the tilt along the linear interpolation of roll and pitch never exceeds the larger endpoint
tilt, so the step test covers the interpolated motion.

**c <= C** (Remark 1). Let a rollout stay in its funnels: its samples lie on a refinement of
the funnel's time grid, so each step [s_k, s_k+1] lies in one funnel interval [t_i, t_i+1],
and both samples, being states reached in that interval, lie in the interval box B_i (local
frame; the rollout's world states are its local states plus the same anchor). Then (a) the
step's position hull is a sub-box of B_i's positions, the box being convex; (b) each sample's
|roll| and |pitch| are at most B_i's, so its tilt ``acos(cos roll cos pitch)`` is at most the
tilt bound of B_i and, the reach being non-decreasing in the tilt, the step's reaches are at
most B_i's. Each obstacle test is monotone in both: a larger box and a larger reach meet
whatever a smaller one meets. So a failing step implies a failing funnel interval of the same
primitive, the rollout's first failure comes no earlier than its funnels' first failure, and
``c <= C``. The pad covers the different order of rounding in the two tests; the property is
checked on random fields, funnels and rollouts in ``tests/test_forest_costs.py``.

**Adversarial disturbance** (:func:`adversarial_disturbance`): one bang-bang signal per
sequence of a nominal plan, at the box corner that pushes the drone, on each switch period,
toward the obstacle surface nearest its nominal position.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from drake_funnels.checks import check_finite, check_int
from drake_funnels.planning.broad_phase import group_bounds, group_boxes
from drake_funnels.planning.costs import (
    CostResult,
    check_plan,
    cost_from_funnel_tests,
    cost_from_rollouts,
)
from drake_funnels.planning.plans import Plan
from drake_funnels.planning.rollout_model import RolloutModel
from drake_funnels.rollouts.disturbances import PiecewiseConstantDisturbance
from drake_funnels.scenarios.forest import body
from drake_funnels.scenarios.forest.field import ForestBatch, ForestConfig

#: Outward pad [m] of every funnel reach: covers floating-point rounding, so a rollout inside
#: its funnel never fails where the funnel does not.
GEOMETRY_PAD = 1e-9

#: Slack [m] of the broad phase's tests: only the speed depends on it, never the answer.
_BROAD_SLACK = 1e-6

#: State columns the costs read: position (0:3), roll (3), pitch (4).
_ROLL, _PITCH, _NEEDED = 3, 4, 5

#: Default horizon: 14 decisions of 1 s through the 14 m deep field at 1 m/s.
DEFAULT_DURATION = 1.0
DEFAULT_NUM_DECISIONS = 14


def disc_reach(tilt, config: ForestConfig) -> tuple[np.ndarray, np.ndarray]:
    """(horizontal, vertical) reach [m] of the drone's disc at tilt(s) ``tilt`` [rad], any
    value >= 0 (``inf`` included): ``body``'s formulas up to ``atan(R / h)`` and
    ``sqrt(R^2 + h^2)`` beyond (module docstring); non-decreasing in the tilt."""
    R, h = config.body_radius, config.body_half_height
    a = np.asarray(tilt, dtype=float)
    if np.any(np.isnan(a)) or np.any(a < 0):
        raise ValueError("tilt must be >= 0 and not NaN")
    limit = body.max_tilt(R, h)
    beyond = a > limit
    inside = np.where(beyond, 0.0, a)
    full = np.hypot(R, h)
    horizontal = np.where(beyond, full, body.horizontal_reach(inside, R, h))
    vertical = np.where(beyond, full, body.vertical_reach(inside, R, h))
    return horizontal, vertical


def interval_tilt_bound(roll_lo, roll_hi, pitch_lo, pitch_hi) -> np.ndarray:
    """An upper bound [rad] of the tilt over roll and pitch boxes [rad]: ``body.tilt_bound``
    where both stay within +-pi/2, ``inf`` elsewhere (the disc's full reach then applies)."""
    roll = np.maximum(np.abs(roll_lo), np.abs(roll_hi))
    pitch = np.maximum(np.abs(pitch_lo), np.abs(pitch_hi))
    valid = (roll < 0.5 * np.pi) & (pitch < 0.5 * np.pi)
    out = np.full(roll.shape, np.inf)
    out[valid] = body.tilt_bound(roll[valid], roll[valid], pitch[valid], pitch[valid])
    return out


def _distance_to_box(cx, cy, x_lo, x_hi, y_lo, y_hi) -> np.ndarray:
    """2-D distance [m] from points (cx, cy) to boxes (arrays broadcast; 0 inside)."""
    dx = np.maximum(np.maximum(x_lo - cx, cx - x_hi), 0.0)
    dy = np.maximum(np.maximum(y_lo - cy, cy - y_hi), 0.0)
    return np.hypot(dx, dy)


@dataclass(frozen=True, eq=False)
class FunnelBodies:
    """A funnel library's interval boxes with the disc's reach, local frame (add the anchor).

    Funnels with fewer intervals than the longest are padded by repeating their last interval
    (a repeated box changes no answer).

    Attributes:
        names: primitives, in decision-index order.
        x_lo, x_hi, y_lo, y_hi: (J, I) each interval's box of centre positions [m].
        reach_h: (J, I) horizontal reach at the interval's tilt bound, plus the pad [m].
        x_max, x_min: (J,) largest ``x_hi + reach_h`` and smallest ``x_lo - reach_h`` [m].
        z_min, z_max: (J,) smallest ``z_lo - reach_v`` and largest ``z_hi + reach_v`` [m].
        bounds: (G+1,) interval indices where the groups start (and the last one ends).
        gx_lo, gx_hi, gy_lo, gy_hi: (J, G) hulls of each group's boxes grown by reach_h.
        hull: (J, 4) (x_lo, x_hi, y_lo, y_hi) hull of every grown box of the funnel.
    """

    names: tuple[str, ...]
    x_lo: np.ndarray
    x_hi: np.ndarray
    y_lo: np.ndarray
    y_hi: np.ndarray
    reach_h: np.ndarray
    x_max: np.ndarray
    x_min: np.ndarray
    z_min: np.ndarray
    z_max: np.ndarray
    bounds: np.ndarray
    gx_lo: np.ndarray
    gx_hi: np.ndarray
    gy_lo: np.ndarray
    gy_hi: np.ndarray
    hull: np.ndarray

    @classmethod
    def from_library(
        cls,
        funnels,
        names: Sequence[str],
        config: ForestConfig,
        group_size: int = 32,
        pad: float = GEOMETRY_PAD,
    ) -> FunnelBodies:
        """From ``funnels[name]`` (``Funnel`` with states (p[3], roll, pitch, ...)) per name."""
        check_int("group_size", group_size, 1)
        if not (np.isfinite(pad) and pad >= 0):
            raise ValueError(f"pad must be finite and >= 0, got {pad!r}")
        if not len(names):
            raise ValueError("names must name at least one primitive")
        fs = [funnels[name] for name in names]
        for name, f in zip(names, fs, strict=True):
            if f.num_states < _NEEDED:
                raise ValueError(
                    f"funnel {name!r} has {f.num_states} state columns; the forest's costs need "
                    f"at least {_NEEDED} (x, y, z, roll, pitch): give the funnel full-state boxes"
                )
            for what in ("interval_lo", "interval_hi"):
                check_finite(
                    getattr(f, what)[:, :_NEEDED], what, f"funnel {name!r} {what}[:, :{_NEEDED}]"
                )
        num = max(f.interval_lo.shape[0] for f in fs)

        def stacked(attr):
            arrs = [getattr(f, attr)[:, :_NEEDED] for f in fs]
            return np.stack([np.pad(a, ((0, num - len(a)), (0, 0)), mode="edge") for a in arrs])

        lo, hi = stacked("interval_lo"), stacked("interval_hi")  # (J, I, 5)
        tilt = interval_tilt_bound(lo[..., _ROLL], hi[..., _ROLL], lo[..., _PITCH], hi[..., _PITCH])
        reach_h, reach_v = disc_reach(tilt, config)
        reach_h, reach_v = reach_h + pad, reach_v + pad
        x_lo, x_hi, y_lo, y_hi = lo[..., 0], hi[..., 0], lo[..., 1], hi[..., 1]
        bounds = group_bounds(num, group_size)
        grown = (x_lo - reach_h, x_hi + reach_h, y_lo - reach_h, y_hi + reach_h)
        gx_lo, gx_hi, gy_lo, gy_hi = group_boxes(*grown, bounds)
        hull = np.stack([gx_lo.min(1), gx_hi.max(1), gy_lo.min(1), gy_hi.max(1)], axis=-1)
        return cls(
            names=tuple(names),
            x_lo=x_lo,
            x_hi=x_hi,
            y_lo=y_lo,
            y_hi=y_hi,
            reach_h=reach_h,
            x_max=grown[1].max(axis=1),
            x_min=grown[0].min(axis=1),
            z_min=(lo[..., 2] - reach_v).min(axis=1),
            z_max=(hi[..., 2] + reach_v).max(axis=1),
            bounds=bounds,
            gx_lo=gx_lo,
            gx_hi=gx_hi,
            gy_lo=gy_lo,
            gy_hi=gy_hi,
            hull=hull,
        )


class ForestFunnelTest:
    """The forest's funnel test (``planning.costs.FunnelTest``): whether funnel j placed at
    an anchor (x, y, z) [m] meets a cylinder, a wall, the ground or the ceiling (module
    docstring); ``t0`` is accepted and unused (the field is static).

    Args:
        batch: the environments.
        funnels: ``funnels[name]`` for every name in ``names`` (boxes with at least the
            columns x, y, z, roll, pitch).
        names: primitives, in decision-index order.
        group_size: intervals per group hull of the broad phase (any value gives the same
            answer; only the speed changes).
        chunk: distinct (environment, primitive, anchor) cases tested at once (bounds memory:
            about ``chunk * num_obstacles`` floats, plus the near pairs' groups).
        pad: outward pad of the reaches [m] (:data:`GEOMETRY_PAD`; 0 for the exact test).
    """

    def __init__(
        self,
        batch: ForestBatch,
        funnels,
        names: Sequence[str],
        group_size: int = 32,
        chunk: int = 4096,
        pad: float = GEOMETRY_PAD,
    ):
        if not isinstance(batch, ForestBatch):
            raise TypeError(f"batch must be a ForestBatch, got {type(batch).__name__}")
        self.batch = batch
        self.bodies = FunnelBodies.from_library(funnels, names, batch.config, group_size, pad)
        self.chunk = check_int("chunk", chunk, 1)

    def __call__(self, env, j, anchor, t0: float = 0.0) -> np.ndarray:
        env, j, anchor = _check_cases(env, j, anchor, len(self.batch), len(self.bodies.names))
        keys = np.column_stack([env, j, anchor])
        uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
        u_env, u_j = uniq[:, 0].astype(np.int64), uniq[:, 1].astype(np.int64)
        ax, ay, az = uniq[:, 2], uniq[:, 3], uniq[:, 4]
        geom, config = self.bodies, self.batch.config
        inner = config.wall_inner_x
        fail = (
            (geom.x_max[u_j] + ax > inner)
            | (geom.x_min[u_j] + ax < -inner)
            | (geom.z_min[u_j] + az < 0.0)
            | (geom.z_max[u_j] + az > config.ceiling_z)
        )
        for s in range(0, len(uniq), self.chunk):
            sl = slice(s, s + self.chunk)
            fail[sl] |= _cylinder_hits(geom, self.batch, u_env[sl], u_j[sl], ax[sl], ay[sl])
        return fail[inverse.reshape(-1)]


def _check_cases(env, j, anchor, num_env: int, num_funnels: int):
    env = np.asarray(env)
    j = np.asarray(j)
    anchor = np.asarray(anchor, dtype=float)
    if env.ndim != 1 or j.shape != env.shape or anchor.shape != env.shape + (3,):
        raise ValueError(
            f"env (R,), j (R,) and anchor (R, 3) must agree, got {env.shape}, {j.shape}, "
            f"{anchor.shape}"
        )
    for name, value, top in (("env", env, num_env), ("j", j, num_funnels)):
        if value.size and (
            not np.issubdtype(value.dtype, np.integer) or value.min() < 0 or value.max() >= top
        ):
            raise ValueError(f"{name} must be integers in [0, {top}), got {value[:5]} ...")
    check_finite(anchor, "anchor", "funnel anchors")
    return env.astype(np.int64), j.astype(np.int64), anchor


def _cylinder_hits(geom: FunnelBodies, batch: ForestBatch, env, j, ax, ay) -> np.ndarray:
    """(U,) whether funnel j placed at (ax, ay) meets a cylinder of ``env``."""
    hit = np.zeros(len(env), dtype=bool)
    # Cylinder centres in each case's local frame: (U, M).
    cx = batch.centres[env, :, 0] - ax[:, None]
    cy = batch.centres[env, :, 1] - ay[:, None]
    r = batch.radii[env]
    h = geom.hull[j][:, None, :]  # (U, 1, 4)
    near = _distance_to_box(cx, cy, h[..., 0], h[..., 1], h[..., 2], h[..., 3])
    u, m = np.nonzero(near < r + _BROAD_SLACK)
    if u.size == 0:
        return hit
    # Groups of the near (case, cylinder) pairs.
    pcx, pcy, pr, pj = cx[u, m][:, None], cy[u, m][:, None], r[u, m][:, None], j[u]
    near = _distance_to_box(
        pcx, pcy, geom.gx_lo[pj], geom.gx_hi[pj], geom.gy_lo[pj], geom.gy_hi[pj]
    )
    p, g = np.nonzero(near < pr + _BROAD_SLACK)
    if p.size == 0:
        return hit
    # Narrow phase: every interval of the near groups.
    start, stop = geom.bounds[g], geom.bounds[g + 1]
    width = int((stop - start).max())
    idx = np.minimum(start[:, None] + np.arange(width), stop[:, None] - 1)  # (H, width)
    jj = pj[p][:, None]
    dist = _distance_to_box(
        pcx[p],
        pcy[p],
        geom.x_lo[jj, idx],
        geom.x_hi[jj, idx],
        geom.y_lo[jj, idx],
        geom.y_hi[jj, idx],
    )
    meet = (dist < pr[p] + geom.reach_h[jj, idx]).any(axis=1)
    np.logical_or.at(hit, u[p], meet)
    return hit


def check_forest_plan(
    plan: Plan,
    batch: ForestBatch,
    *,
    duration: float = DEFAULT_DURATION,
    num_decisions: int = DEFAULT_NUM_DECISIONS,
) -> None:
    """Raises unless ``plan`` was made in ``batch`` (``planning.costs.check_plan``) with
    primitives of ``duration`` [s], at most ``num_decisions`` decisions and finite anchors."""
    if not isinstance(batch, ForestBatch):
        raise TypeError(f"batch must be a ForestBatch, got {type(batch).__name__}")
    check_plan(plan, len(batch), duration, num_decisions)
    check_finite(np.asarray(plan.anchors, dtype=float), "anchors", "plan anchors")


def funnel_sequence_cost(
    plan: Plan,
    batch: ForestBatch,
    funnels,
    prune: bool = True,
    *,
    group_size: int = 32,
    chunk: int = 4096,
    pad: float = GEOMETRY_PAD,
    duration: float = DEFAULT_DURATION,
    num_decisions: int = DEFAULT_NUM_DECISIONS,
) -> CostResult:
    """``C(pi, E)`` for every sequence of ``plan`` (module docstring).

    Args:
        plan: P x N sequences (or P x N x D for an "actual" plan), anchors (x, y, z) [m].
        batch: the N fields the plan was made in.
        funnels: ``funnels[name]`` for every name in ``plan.names``, each lasting ``duration``.
        prune: skip the primitives after a sequence's first failure (they cannot change C);
            with False every primitive is tested and ``failed`` is returned.
        group_size, chunk, pad: as :class:`ForestFunnelTest`.
        duration, num_decisions: the scenario's primitive duration [s] and horizon.

    Returns:
        cost and completed of shape ``plan.decisions.shape[:-1]``.
    """
    check_forest_plan(plan, batch, duration=duration, num_decisions=num_decisions)
    for name in plan.names:
        f = funnels[name]
        if abs(f.duration - duration) > 1e-12:
            raise ValueError(
                f"funnel {name!r} lasts {f.duration!r} s, the scenario's primitives {duration!r} s"
            )
    fails = ForestFunnelTest(batch, funnels, plan.names, group_size, chunk, pad)
    return cost_from_funnel_tests(plan, fails, prune)


# -- rollout cost --------------------------------------------------------------------------


def step_hits(
    states: np.ndarray,
    env: np.ndarray,
    t: np.ndarray,
    batch: ForestBatch,
    chunk: int = 1 << 20,
) -> np.ndarray:
    """Whether each rollout's motion meets a cylinder, a wall, the ground or the ceiling.

    Args:
        states: (R, S+1, n >= 5) world-frame states (x, y, z [m], roll, pitch [rad], ...) at
            the sample times.
        env: (R,) field index of each rollout.
        t: (S+1,) the global sample times [s] (unused: the field is static).
        batch: the fields.
        chunk: (rollout, cylinder, step) triples tested at once in the narrow phase.

    Returns:
        (R,) True where, for some step between consecutive samples, the hull of the two
        samples' positions with the disc at the larger of their exact tilts meets an
        obstacle (module docstring).
    """
    config = batch.config
    x = np.asarray(states, dtype=float)
    env = np.asarray(env)
    if x.ndim != 3 or x.shape[1] < 2 or x.shape[2] < _NEEDED:
        raise ValueError(
            f"states must be (R, S+1 >= 2, n >= {_NEEDED}) (x, y, z, roll, pitch, ...), got "
            f"{x.shape}"
        )
    if env.shape != (x.shape[0],):
        raise ValueError(f"env must be ({x.shape[0]},), got {env.shape}")
    if env.size and (
        not np.issubdtype(env.dtype, np.integer) or env.min() < 0 or env.max() >= len(batch)
    ):
        raise ValueError(f"env must be integers in [0, {len(batch)}), got {env[:5]} ...")
    if not np.all(np.isfinite(x)):
        bad = np.flatnonzero(~np.all(np.isfinite(x), axis=(1, 2)))
        raise ValueError(f"rollout states are not finite (rollouts {bad[:5].tolist()} ...)")
    tilt = body.tilt(x[..., _ROLL], x[..., _PITCH])  # (R, S+1)
    reach_h, reach_v = disc_reach(np.maximum(tilt[:, :-1], tilt[:, 1:]), config)  # (R, S)
    p = x[..., :3]
    lo, hi = np.minimum(p[:, :-1], p[:, 1:]), np.maximum(p[:, :-1], p[:, 1:])  # (R, S, 3)
    inner = config.wall_inner_x
    hit = np.any(
        (hi[..., 0] + reach_h > inner)
        | (lo[..., 0] - reach_h < -inner)
        | (lo[..., 2] - reach_v < 0.0)
        | (hi[..., 2] + reach_v > config.ceiling_z),
        axis=1,
    )
    # Broad phase per (rollout, cylinder): the hull of every grown step box.
    h = [
        (lo[..., 0] - reach_h).min(1),
        (hi[..., 0] + reach_h).max(1),
        (lo[..., 1] - reach_h).min(1),
        (hi[..., 1] + reach_h).max(1),
    ]
    cx, cy, r = batch.centres[env, :, 0], batch.centres[env, :, 1], batch.radii[env]
    near = _distance_to_box(cx, cy, *(v[:, None] for v in h))
    k, m = np.nonzero(near < r + _BROAD_SLACK)
    per = max(1, chunk // lo.shape[1])
    for s in range(0, k.size, per):
        kk, mm = k[s : s + per], m[s : s + per]
        dist = _distance_to_box(
            cx[kk, mm][:, None],
            cy[kk, mm][:, None],
            lo[kk, :, 0],
            hi[kk, :, 0],
            lo[kk, :, 1],
            hi[kk, :, 1],
        )
        meet = (dist < r[kk, mm][:, None] + reach_h[kk]).any(axis=1)
        np.logical_or.at(hit, kk, meet)
    return hit


def rollout_cost(
    plan: Plan,
    batch: ForestBatch,
    rollouts: RolloutModel,
    disturbance: PiecewiseConstantDisturbance,
    chunk: int = 2048,
    *,
    per_sequence: bool = False,
    duration: float = DEFAULT_DURATION,
    num_decisions: int = DEFAULT_NUM_DECISIONS,
) -> CostResult:
    """``c(pi, E, w)`` for every (policy, environment, signal): (P, N, D) (module docstring;
    ``planning.costs.cost_from_rollouts`` with :func:`step_hits`). ``per_sequence``: the
    signals are one per (policy, environment) sequence of a nominal plan, row ``p N + n``
    (as :func:`adversarial_disturbance` makes them); the result is then (P, N, 1)."""
    check_forest_plan(plan, batch, duration=duration, num_decisions=num_decisions)
    fails = functools.partial(step_hits, batch=batch)
    return cost_from_rollouts(plan, rollouts, disturbance, fails, chunk, per_sequence)


__all__ = [
    "DEFAULT_DURATION",
    "DEFAULT_NUM_DECISIONS",
    "GEOMETRY_PAD",
    "ForestFunnelTest",
    "FunnelBodies",
    "check_forest_plan",
    "disc_reach",
    "funnel_sequence_cost",
    "interval_tilt_bound",
    "rollout_cost",
    "step_hits",
]
