"""The highway in Meshcat: the road and its lanes, the traffic moving, the ego car along a
rollout, and the funnel sequence the certificate is about as swept footprints.

Frame: the road frame (``scenarios.highway.traffic``: x along the road, y to the left, m) with
z up. A funnel interval is drawn as what the funnel-sequence cost tests against the traffic:
its (x, y) box grown by the car's footprint over the interval's heading range
(``footprints.interval_footprints``), as a flat slab; green where C counts the primitive
safe, red where it counts it failed.
"""

from __future__ import annotations

import numpy as np
from pydrake.geometry import Box, Meshcat, Rgba

from drake_funnels.scenarios.highway.footprints import interval_footprints
from drake_funnels.scenarios.highway.traffic import HighwayBatch, HighwayScenarioConfig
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

ROAD = Rgba(0.55, 0.55, 0.55, 1.0)
LANE_LINE = Rgba(1.0, 1.0, 1.0, 1.0)
VEHICLE = Rgba(0.95, 0.75, 0.1, 1.0)
EGO = Rgba(0.1, 0.35, 0.9, 1.0)
#: Heights [m]: the funnel slabs lie on the road, the paths above them, the cars above both.
FUNNEL_HEIGHT = 0.1
PATH_HEIGHT = 0.2
CAR_HEIGHT = 1.5


def footprint_boxes(lo, hi, config: HighwayScenarioConfig) -> tuple[np.ndarray, np.ndarray]:
    """(B, 3) corners of the footprint slabs of interval boxes ``lo``, ``hi`` (B, >= 3) with
    states (x, y, theta, ...) (road frame)."""
    x_lo, x_hi, y_lo, y_hi = interval_footprints(lo, hi, config)
    zeros = np.zeros(len(x_lo))
    return (
        np.stack([x_lo, y_lo, zeros], -1),
        np.stack([x_hi, y_hi, zeros + FUNNEL_HEIGHT], -1),
    )


def draw_road(meshcat: Meshcat, config: HighwayScenarioConfig, x_range) -> None:
    """The road surface over ``x_range`` [m] and its lane lines (edges solid, dividers dashed)."""
    x0, x1 = (float(v) for v in x_range)
    y_lo, y_hi = config.road_y_limits
    set_boxes(meshcat, "road/surface", [[x0, y_lo, -0.05]], [[x1, y_hi, 0.0]], ROAD)
    starts, ends = [], []
    for k in range(config.num_lanes + 1):
        y = y_lo + k * config.lane_width
        edge = k in (0, config.num_lanes)
        xs = np.array([x0]) if edge else np.arange(x0, x1, 6.0)
        xe = np.array([x1]) if edge else np.minimum(xs + 3.0, x1)
        starts += [np.stack([xs, np.full_like(xs, y), np.full_like(xs, 0.01)])]
        ends += [np.stack([xe, np.full_like(xe, y), np.full_like(xe, 0.01)])]
    meshcat.SetLineSegments(
        "road/lanes", np.hstack(starts), np.hstack(ends), 2.0, LANE_LINE
    )  # fmt: skip


def draw_funnels(meshcat: Meshcat, episode: Episode, config: HighwayScenarioConfig) -> None:
    """Each executed primitive's funnel as footprint slabs, coloured by C's test."""
    for m, name in enumerate(episode.names):
        lo, hi = footprint_boxes(episode.funnel_lo[m], episode.funnel_hi[m], config)
        rgba = FUNNEL_FAILED if episode.funnel_failed[m] else FUNNEL_OK
        set_boxes(meshcat, f"funnels/{m:02d}_{name}", lo, hi, rgba)


def draw_episode(
    meshcat: Meshcat,
    episode: Episode,
    batch: HighwayBatch,
    *,
    rollout: str | None = None,
    fps: float = 16.0,
) -> dict:
    """The whole scene of ``episode`` (of ``batch``'s environment ``episode.environment``):
    road, funnels, nominal path and every rollout's path, and a recording (``fps`` key frames
    per second) of the traffic and of the ego along ``rollout`` (default: the first rollout,
    else the nominal). Call ``meshcat_scene.finish_recording`` after it.

    Returns ``{"frames": key frames of the ego, "end_time": [s], "ego_final": (x, y, theta)}``.
    """
    rollout = episode.drawing_rollout("highway", batch, rollout)
    config = batch.config
    env = episode.environment
    times = episode.global_times()
    path = episode.path(rollout)
    x_range = (min(-20.0, path[:, 0].min() - 20.0), path[:, 0].max() + 40.0)
    draw_road(meshcat, config, x_range)
    draw_funnels(meshcat, episode, config)
    set_path(meshcat, "paths/nominal", _lifted(episode.path()), NOMINAL)
    for label in episode.rollouts:
        set_path(meshcat, f"paths/{label}", _lifted(episode.path(label)), ROLLOUT)

    x0, y0 = path[0, :2]
    meshcat.SetCameraPose([x0 - 25.0, y0 - 25.0, 25.0], [x0 + 30.0, y0, 0.0])
    size = (config.vehicle_length, config.vehicle_width, CAR_HEIGHT)
    meshcat.SetObject("ego", Box(*size), EGO)
    meshcat.StartRecording(fps, True)
    frames = record_poses(
        meshcat,
        "ego",
        times,
        np.column_stack([path[:, :2], np.full(len(path), 0.5 * CAR_HEIGHT)]),
        np.column_stack([np.zeros((len(path), 2)), path[:, 2]]),
        fps=fps,
    )
    # The traffic is exact at any time: sample it at the frame times of the ego's recording.
    frame_times = np.unique(np.append(np.arange(0.0, times[-1], 1.0 / fps), times[-1]))
    xy = batch.vehicle_xy(frame_times)[:, env]  # (F, V, 2)
    for v in range(xy.shape[1]):
        meshcat.SetObject(f"traffic/{v:02d}", Box(*size), VEHICLE)
        for t, p in zip(frame_times, xy[:, v], strict=True):
            meshcat.SetTransform(f"traffic/{v:02d}", pose([*p, 0.5 * CAR_HEIGHT]), float(t))
    return {"frames": frames, "end_time": float(times[-1]), "ego_final": path[-1, :3].copy()}


def _lifted(states: np.ndarray) -> np.ndarray:
    """(S, 3) the (x, y) of ``states`` at the paths' height."""
    return np.column_stack([states[:, :2], np.full(len(states), PATH_HEIGHT)])
