"""The forest's adversarial disturbance: at every switch, the box's corner that pushes the drone
towards the obstacle nearest its nominal path (a search for bad disturbances, not a worst case).

Signs (``drake_funnels.systems.quadrotor``, R_WB = Rz Ry Rx): at yaw 0 the body z axis is
``(sin(theta) cos(phi), -sin(phi), cos(theta) cos(phi))``, so a positive roll moment tilts the
thrust towards -y and a positive pitch moment towards +x: towards a direction d the signal is
``a = box * sign(d)`` on the linear acceleration and ``M_x = -box * sign(d_y)``,
``M_y = +box * sign(d_x)``, ``M_z = 0`` on the body moment.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from drake_funnels.planning.plans import Plan
from drake_funnels.primitives.base import MotionPrimitive
from drake_funnels.rollouts.disturbances import PiecewiseConstantDisturbance, check_bound
from drake_funnels.scenarios.forest.field import ForestBatch


def nearest_obstacle(
    points: np.ndarray, env: np.ndarray, batch: ForestBatch
) -> tuple[np.ndarray, np.ndarray]:
    """The nearest obstacle surface to each point: (distance (Q,) [m], unit direction (Q, 3)
    from the point toward it, world frame).

    Candidates: each cylinder (distance from the axis minus the radius, negative inside;
    direction horizontal, toward the axis, zero on it), the wall at +x, the wall at -x, the
    ground (-z) and the ceiling (+z); ties go to the first in that order.

    Args:
        points: (Q, 3) positions (x, y, z) [m].
        env: (Q,) field index of each point.
    """
    config = batch.config
    q = np.asarray(points, dtype=float)
    vx = batch.centres[env, :, 0] - q[:, :1]  # (Q, M)
    vy = batch.centres[env, :, 1] - q[:, 1:2]
    axis = np.hypot(vx, vy)
    inner = config.wall_inner_x
    dist = np.column_stack(
        [
            axis - batch.radii[env],
            inner - q[:, 0],
            q[:, 0] + inner,
            q[:, 2],
            config.ceiling_z - q[:, 2],
        ]
    )
    scale = np.where(axis > 0, 1.0 / np.where(axis > 0, axis, 1.0), 0.0)
    num = batch.num_obstacles
    fixed = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 0, -1.0], [0, 0, 1.0]])
    best = np.argmin(dist, axis=1)
    rows = np.arange(len(q))
    direction = np.zeros((len(q), 3))
    cyl = best < num
    b = best[cyl]
    direction[cyl, 0] = (vx * scale)[rows[cyl], b]
    direction[cyl, 1] = (vy * scale)[rows[cyl], b]
    direction[~cyl] = fixed[best[~cyl] - num]
    return dist[rows, best], direction


def adversarial_disturbance(
    plan: Plan,
    batch: ForestBatch,
    library: Sequence[MotionPrimitive],
    box_half_widths,
    switch_period: float,
    *,
    tolerance: float = 1e-9,
) -> PiecewiseConstantDisturbance:
    """One bang-bang signal per sequence of a nominal plan that pushes the drone toward the
    nearest obstacle.

    The signals switch every ``switch_period`` [s] on [0, K T] (the last period may end after
    K T). On each period, at the nominal position at the period's middle (clipped to K T),
    ``anchor + primitive.nominal_state(tau)[:3]`` of the primitive flown then, the direction d
    toward the nearest obstacle surface (:func:`nearest_obstacle`) sets
    ``w[0:3] = box[0:3] * sign(d)`` (world-frame acceleration) and the body moments that tilt
    the thrust toward it. With ``R_WB = Rz(yaw) Ry(pitch) Rx(roll)`` the body z axis at small
    roll phi and pitch theta is ``theta x_B - phi y_B + z_B``: a positive moment about body x
    (roll) tilts the thrust toward ``-y_B``, about body y (pitch) toward ``+x_B``. So
    ``M_x = -box[3] * sign(d . y_B)``, ``M_y = +box[4] * sign(d . x_B)``, ``M_z = 0``, with
    ``x_B = (cos yaw, sin yaw, 0)``, ``y_B = (-sin yaw, cos yaw, 0)`` at the nominal yaw
    (state column 5; at yaw 0 ``M_x = -box sign(d_y)``, ``M_y = +box sign(d_x)``). A
    component whose direction magnitude is at most ``tolerance`` is 0; so is the whole
    signal once the sequence has ended (decision -1).

    Args:
        plan: a nominal plan (decisions (P, N, K)) made in ``batch``.
        batch: the N fields.
        library: the primitives, containing every name of ``plan.names``.
        box_half_widths: (6,) the disturbance box (a_x, a_y, a_z [m/s^2], M_x, M_y, M_z [N m]).
        switch_period: [s].

    Returns:
        P*N signals, row ``p * N + n`` for policy p in field n; values (P*N, S, 6).
    """
    if not isinstance(plan, Plan):
        raise TypeError(f"plan must be a Plan, got {type(plan).__name__}")
    if plan.observe != "nominal" or plan.decisions.ndim != 3:
        raise ValueError("adversarial_disturbance needs a nominal plan (decisions (P, N, K))")
    if plan.num_environments != len(batch):
        raise ValueError(
            f"plan is for {plan.num_environments} environments, batch has {len(batch)}"
        )
    box = check_bound(box_half_widths, "box_half_widths", "box_half_widths")
    if box.shape != (6,):
        raise ValueError(f"box_half_widths must have 6 entries, got {box.shape}")
    period = float(switch_period)
    if not (np.isfinite(period) and period > 0):
        raise ValueError(f"switch_period must be positive and finite, got {switch_period!r}")
    prims = {p.name: p for p in library}
    missing = [name for name in plan.names if name not in prims]
    if missing:
        raise ValueError(f"library lacks the plan's primitives {missing}")
    P, N, K = plan.decisions.shape
    T = plan.duration
    horizon = K * T
    num = int(np.ceil(horizon / period - 1e-12))
    breaks = period * np.arange(num + 1)
    mid = 0.5 * (breaks[:-1] + np.minimum(breaks[1:], horizon))  # (S,)
    m = np.clip(np.floor(mid / T).astype(np.int64), 0, K - 1)
    tau = np.clip(mid - m * T, 0.0, T)
    dec = plan.decisions[:, :, m]  # (P, N, S)
    pos = np.asarray(plan.anchors, dtype=float)[:, :, m].copy()  # (P, N, S, 3)
    yaw = np.zeros(dec.shape)
    for j in np.unique(dec[dec >= 0]):
        nominal = np.asarray(prims[plan.names[j]].nominal_state(tau)).reshape(len(tau), -1)
        sel = dec == j
        s_index = np.broadcast_to(np.arange(len(tau)), dec.shape)[sel]
        pos[sel] += nominal[s_index, :3]
        if nominal.shape[1] > 5:
            yaw[sel] = nominal[s_index, 5]
    env = np.broadcast_to(np.arange(N)[None, :, None], dec.shape).reshape(-1)
    _, d = nearest_obstacle(pos.reshape(-1, 3), env, batch)
    c, s = np.cos(yaw.reshape(-1)), np.sin(yaw.reshape(-1))
    along_x = d[:, 0] * c + d[:, 1] * s
    along_y = -d[:, 0] * s + d[:, 1] * c

    def sign(v):
        return np.where(np.abs(v) > tolerance, np.sign(v), 0.0)

    values = np.zeros((d.shape[0], 6))
    values[:, 0:3] = box[0:3] * sign(d)
    values[:, 3] = 0.0 - box[3] * sign(along_y)  # 0.0 - : no negative zeros
    values[:, 4] = box[4] * sign(along_x)
    values[dec.reshape(-1) < 0] = 0.0
    return PiecewiseConstantDisturbance(breaks, values.reshape(P * N, len(mid), 6))
