"""The forest in Meshcat: ground, side walls, cylinders, the drone's collision disc flying a
rollout, its funnels as boxes along the path, and the camera's view at each decision.

Frame: the forest's (``scenarios.forest.field``: x across, y along the flight, z up, m). A
funnel interval is drawn as what the funnel-sequence cost tests: its position box grown by the
disc's horizontal and vertical reach at the interval's tilt bound
(``costs.disc_reach``); green where C counts the primitive safe, red where it counts it
failed. The ceiling is not drawn (it would hide the field from above).
"""

from __future__ import annotations

import numpy as np
from pydrake.geometry import Cylinder, Meshcat, Rgba

from drake_funnels.scenarios.forest.camera import CameraConfig, camera_positions, world_rays
from drake_funnels.scenarios.forest.costs import disc_reach, interval_tilt_bound
from drake_funnels.scenarios.forest.field import ForestBatch, ForestConfig
from drake_funnels.visualization.episode import Episode
from drake_funnels.visualization.meshcat_scene import (
    FUNNEL_FAILED,
    FUNNEL_OK,
    NOMINAL,
    ROLLOUT,
    pose,
    record_poses,
    set_boxes,
    set_path,
)

GROUND = Rgba(0.75, 0.7, 0.6, 1.0)
WALL = Rgba(0.6, 0.6, 0.65, 0.6)
TREE = Rgba(0.45, 0.3, 0.15, 1.0)
DRONE = Rgba(0.1, 0.35, 0.9, 1.0)
FRUSTUM = Rgba(0.9, 0.5, 0.0, 1.0)
#: Length of the drawn camera frustum along the optical axis [m].
FRUSTUM_DEPTH = 1.0


def reach_boxes(lo, hi, config: ForestConfig) -> tuple[np.ndarray, np.ndarray]:
    """(B, 3) corners of interval boxes ``lo``, ``hi`` (B, >= 5: x, y, z, roll, pitch, ...)
    grown by the disc's reach at each box's tilt bound."""
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    tilt = interval_tilt_bound(lo[:, 3], hi[:, 3], lo[:, 4], hi[:, 4])
    h, v = disc_reach(tilt, config)
    grow = np.stack([h, h, v], -1)
    return lo[:, :3] - grow, hi[:, :3] + grow


def draw_field(meshcat: Meshcat, batch: ForestBatch, environment: int, y_range) -> None:
    """The ground and side walls over ``y_range`` [m] and the environment's cylinders."""
    config = batch.config
    y0, y1 = (float(v) for v in y_range)
    w, t, z = config.wall_x, config.wall_thickness, config.ceiling_z
    set_boxes(meshcat, "field/ground", [[-w - t, y0, -0.05]], [[w + t, y1, 0.0]], GROUND)
    set_boxes(
        meshcat,
        "field/walls",
        [[-w - 0.5 * t, y0, 0.0], [w - 0.5 * t, y0, 0.0]],
        [[-w + 0.5 * t, y1, z], [w + 0.5 * t, y1, z]],
        WALL,
    )
    for k, (c, r) in enumerate(
        zip(batch.centres[environment], batch.radii[environment], strict=True)
    ):
        meshcat.SetObject(f"field/trees/{k:02d}", Cylinder(float(r), z), TREE)
        meshcat.SetTransform(f"field/trees/{k:02d}", pose([c[0], c[1], 0.5 * z]))


def frustum_segments(positions, camera: CameraConfig, depth: float = FRUSTUM_DEPTH):
    """(3, 8 D) start and end points of the camera frustum's 8 edges at drone positions
    ``positions`` (D, 3) (level, yaw 0, as ``observe`` renders)."""
    rays = world_rays(camera)
    corners = rays[[0, 0, -1, -1], [0, -1, -1, 0]]  # (4, 3), z-depth 1
    origin = camera_positions(np.atleast_2d(positions), camera)  # (D, 3)
    far = origin[:, None, :] + depth * corners[None]  # (D, 4, 3)
    start = np.concatenate([np.repeat(origin[:, None], 4, 1), far], 1)  # edges out, then rim
    end = np.concatenate([far, np.roll(far, -1, axis=1)], 1)
    return np.asfortranarray(start.reshape(-1, 3).T), np.asfortranarray(end.reshape(-1, 3).T)


def draw_episode(
    meshcat: Meshcat,
    episode: Episode,
    batch: ForestBatch,
    camera: CameraConfig | None = None,
    *,
    rollout: str | None = None,
    fps: float = 16.0,
) -> dict:
    """The whole scene of ``episode`` (of ``batch``'s environment ``episode.environment``): the
    field, funnels, the nominal and every rollout's path, the camera frustum at each decision
    (on the nominal: ``observe="nominal"`` decides there), and a recording of the disc along
    ``rollout`` (default: the first rollout, else the nominal). Call
    ``meshcat_scene.finish_recording`` after it.

    Returns ``{"frames": key frames, "end_time": [s], "final_position": (x, y, z)}``.
    """
    rollout = episode.drawing_rollout("forest", batch, rollout)
    camera = camera if camera is not None else CameraConfig()
    config = batch.config
    env = episode.environment
    path = episode.path(rollout)
    draw_field(meshcat, batch, env, (min(-1.0, path[:, 1].min() - 1.0), path[:, 1].max() + 2.0))
    for m, name in enumerate(episode.names):
        lo, hi = reach_boxes(episode.funnel_lo[m], episode.funnel_hi[m], config)
        rgba = FUNNEL_FAILED if episode.funnel_failed[m] else FUNNEL_OK
        set_boxes(meshcat, f"funnels/{m:02d}_{name}", lo, hi, rgba)
    set_path(meshcat, "paths/nominal", episode.path()[:, :3], NOMINAL)
    for label in episode.rollouts:
        set_path(meshcat, f"paths/{label}", episode.path(label)[:, :3], ROLLOUT)
    if episode.num_primitives:
        start, end = frustum_segments(episode.nominal[:, 0, :3], camera)
        meshcat.SetLineSegments("camera_frustums", start, end, 1.5, FRUSTUM)

    start = path[0, :3]
    meshcat.SetCameraPose(start + [0.0, -4.0, 4.0], start + [0.0, 5.0, -1.0])
    meshcat.SetObject(
        "drone", Cylinder(config.body_radius, 2.0 * config.body_half_height), DRONE
    )  # fmt: skip
    meshcat.StartRecording(fps, True)
    frames = record_poses(
        meshcat, "drone", episode.global_times(), path[:, :3], path[:, 3:6], fps=fps
    )  # fmt: skip
    return {
        "frames": frames,
        "end_time": float(episode.global_times()[-1]),
        "final_position": path[-1, :3].copy(),
    }
