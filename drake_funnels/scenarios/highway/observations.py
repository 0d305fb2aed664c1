"""The ego's exteroceptive sensor: relative positions of the nearest vehicles (paper Sec. VI-A).

The observation holds ``m = config.num_observed`` positions (2 m numbers), as highway-env's
``Kinematics`` observation with ``vehicles_count = m`` and ``absolute = False``:

- with ``config.ego_in_observation`` (the default): ``(x_0, y_0, dx_1, dy_1, ...,
  dx_{m-1}, dy_{m-1})``: first the ego's own centre in the road frame [m] (so ``y_0`` tells
  its lane and the road edges), then the ``m - 1`` nearest other vehicles;
- otherwise ``(dx_1, dy_1, ..., dx_m, dy_m)``: the ``m`` nearest other vehicles.

Other vehicles are given by their centres relative to the ego's centre in the road frame [m]
(not rotated into the ego's heading), nearest first by centre distance (ties: lower vehicle
index first). Only vehicles with centre distance <= ``config.sensor_range`` are seen; missing
entries are ``config.far_away_sentinel``.
"""

from __future__ import annotations

import numpy as np

from drake_funnels.scenarios.highway.traffic import HighwayBatch, HighwayScenarioConfig


def nearest_vehicle_observation(ego_xy, vehicle_xy, config: HighwayScenarioConfig) -> np.ndarray:
    """Observations of a batch, vectorised.

    Args:
        ego_xy: (N, 2) one ego centre per environment, or (N, P, 2) P centres per environment
            (e.g. several times or candidate poses) [m].
        vehicle_xy: (N, V, 2) other vehicles' centres [m], shared by the P ego centres, or
            (N, P, V, 2) one set per ego centre.
        config: supplies num_observed, ego_in_observation, sensor_range and
            far_away_sentinel.

    Returns:
        (N, 2 m) or (N, P, 2 m).
    """
    ego = np.asarray(ego_xy, dtype=float)
    veh = np.asarray(vehicle_xy, dtype=float)
    if ego.ndim not in (2, 3) or ego.shape[-1] != 2:
        raise ValueError(f"ego_xy must have shape (N, 2) or (N, P, 2), got {ego.shape}")
    if veh.ndim not in (3, ego.ndim + 1) or veh.shape[-1] != 2 or veh.shape[0] != ego.shape[0]:
        raise ValueError(
            f"vehicle_xy must have shape (N, V, 2) or (N, P, V, 2) matching ego_xy {ego.shape}, "
            f"got {veh.shape}"
        )
    if veh.ndim == 4 and veh.shape[1] != ego.shape[1]:
        raise ValueError(f"vehicle_xy {veh.shape} and ego_xy {ego.shape} disagree on P")
    if not np.all(np.isfinite(ego)):
        raise ValueError(f"ego_xy must be finite, got {ego_xy!r}")
    if not np.all(np.isfinite(veh)):
        raise ValueError("vehicle_xy must be finite (found nan or inf)")

    if ego.ndim == 3 and veh.ndim == 3:
        veh = veh[:, None]
    rel = veh - ego[..., None, :]  # (..., V, 2)
    dist = np.hypot(rel[..., 0], rel[..., 1])
    dist = np.where(dist <= config.sensor_range, dist, np.inf)

    m = config.num_observed - int(config.ego_in_observation)
    sentinel = np.asarray(config.far_away_sentinel, dtype=float)
    num_vehicles = rel.shape[-2]
    if num_vehicles < m:  # pad with unseen vehicles so every row has m candidates
        pad = (rel.shape[:-2]) + (m - num_vehicles,)
        rel = np.concatenate([rel, np.broadcast_to(sentinel, pad + (2,))], axis=-2)
        dist = np.concatenate([dist, np.full(pad, np.inf)], axis=-1)
    order = np.argsort(dist, axis=-1, kind="stable")[..., :m]
    nearest = np.take_along_axis(rel, order[..., None], axis=-2)
    seen = np.isfinite(np.take_along_axis(dist, order, axis=-1))
    nearest = np.where(seen[..., None], nearest, sentinel)
    if config.ego_in_observation:
        nearest = np.concatenate([ego[..., None, :], nearest], axis=-2)
    return nearest.reshape(nearest.shape[:-2] + (2 * config.num_observed,))


def observe_vehicles(batch: HighwayBatch, ego_xy: np.ndarray, t: float) -> np.ndarray:
    """Observations (P, N, 2 m) of the vehicles at time t [s] from ego centres (P, N, 2) [m]
    (road frame); see :func:`nearest_vehicle_observation`."""
    ego_xy = np.asarray(ego_xy, dtype=float)
    if ego_xy.ndim != 3 or ego_xy.shape[1] != len(batch) or ego_xy.shape[2] != 2:
        raise ValueError(f"ego_xy must have shape (P, N={len(batch)}, 2), got {ego_xy.shape}")
    if not np.all(np.isfinite(ego_xy)):
        bad = np.argwhere(~np.isfinite(ego_xy))[0]
        raise ValueError(
            f"non-finite ego position {ego_xy[tuple(bad[:2])]} (policy {bad[0]}, environment "
            f"{bad[1]}) at t = {t} s: cannot observe"
        )
    obs = nearest_vehicle_observation(np.swapaxes(ego_xy, 0, 1), batch.vehicle_xy(t), batch.config)
    return np.swapaxes(obs, 0, 1)
