"""Meshcat drawing shared by every scenario: boxes as one triangle mesh, paths, a body moved
along a trajectory in a recording, a fixed top view, and the self-contained HTML page.

Frames: Meshcat's world is the scenario's world frame (the highway's road frame with z up, the
forest's frame). Lengths in m, times in s.

    meshcat = start_meshcat()
    set_boxes(meshcat, "funnels/keep", lo, hi, FUNNEL_OK)
    record_poses(meshcat, "ego", times, positions, fps=32)
    size, seconds = write_html(meshcat, "out/scene.html")

pydrake's ``Meshcat`` serves on localhost and needs no display: a scene is built, recorded and
exported headless (CI has no browser session; the browser tests open the written page).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
from pydrake.geometry import Meshcat, Rgba
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix

#: A funnel the certificate's cost counts as safe / as failed (translucent).
FUNNEL_OK = Rgba(0.15, 0.65, 0.25, 0.35)
FUNNEL_FAILED = Rgba(0.85, 0.1, 0.1, 0.45)
#: The nominal path and a disturbed rollout.
NOMINAL = Rgba(0.1, 0.1, 0.1, 1.0)
ROLLOUT = Rgba(0.1, 0.35, 0.9, 1.0)

# The 12 triangles of a unit box on its 8 corners (corner k: bit 0 x, bit 1 y, bit 2 z).
_BOX_FACES = np.array(
    [
        [0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6],  # z = lo, z = hi
        [0, 1, 4], [1, 5, 4], [2, 6, 3], [3, 6, 7],  # y = lo, y = hi
        [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5],  # x = lo, x = hi
    ],
    dtype=np.int32,
)  # fmt: skip
_CORNER_BITS = (np.arange(8)[:, None] >> np.arange(3)[None, :]) & 1  # (8, 3)


def start_meshcat(port: int | None = None) -> Meshcat:
    """A Meshcat server on localhost (``port``, or the first free one from 7000), with a
    plain white background and no grid or axes: scenes draw their own ground."""
    meshcat = Meshcat(port) if port is not None else Meshcat()
    meshcat.SetProperty("/Grid", "visible", False)
    meshcat.SetProperty("/Axes", "visible", False)
    meshcat.SetProperty("/Background", "top_color", [1.0, 1.0, 1.0])
    meshcat.SetProperty("/Background", "bottom_color", [1.0, 1.0, 1.0])
    # Even light over scenes hundreds of metres long: the viewer's point lights sit near the
    # origin (a bright spot there, dark far away).
    for light in ("PointLightNegativeX", "PointLightPositiveX", "SpotLight"):
        meshcat.SetProperty(f"/Lights/{light}", "visible", False)
    meshcat.SetProperty("/Lights/AmbientLight/<object>", "intensity", 1.2)
    meshcat.SetProperty("/Lights/FillLight/<object>", "intensity", 1.0)
    return meshcat


def box_mesh(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (3, 8 B) and faces (3, 12 B) of B axis-aligned boxes ``lo``, ``hi`` (B, 3)."""
    lo = np.atleast_2d(np.asarray(lo, dtype=float))
    hi = np.atleast_2d(np.asarray(hi, dtype=float))
    if lo.shape != hi.shape or lo.shape[-1] != 3:
        raise ValueError(f"box corners must both be (B, 3), got {lo.shape} and {hi.shape}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ValueError("box corners must be finite")
    if np.any(hi < lo):
        b = int(np.argwhere(hi < lo)[0, 0])
        raise ValueError(f"box {b} has hi < lo: lo {lo[b].tolist()}, hi {hi[b].tolist()}")
    corners = lo[:, None, :] + _CORNER_BITS[None] * (hi - lo)[:, None, :]  # (B, 8, 3)
    faces = _BOX_FACES[None] + 8 * np.arange(len(lo))[:, None, None]  # (B, 12, 3)
    return (
        np.asfortranarray(corners.reshape(-1, 3).T),
        np.asfortranarray(faces.reshape(-1, 3).T.astype(np.int32)),
    )


def set_boxes(meshcat: Meshcat, path: str, lo, hi, rgba: Rgba) -> None:
    """B axis-aligned boxes (world frame, (B, 3) corners) as one triangle mesh at ``path``:
    one Meshcat object however many boxes (a funnel has hundreds of intervals)."""
    vertices, faces = box_mesh(lo, hi)
    meshcat.SetTriangleMesh(path, vertices, faces, rgba)


def set_path(meshcat: Meshcat, path: str, points, rgba: Rgba, line_width: float = 2.0) -> None:
    """A polyline through ``points`` (S, 3) (world frame)."""
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 2:
        raise ValueError(f"a path needs points of shape (S >= 2, 3), got {points.shape}")
    meshcat.SetLine(path, np.asfortranarray(points.T), line_width, rgba)


def pose(position, rpy=(0.0, 0.0, 0.0)) -> RigidTransform:
    """The transform at ``position`` (3,) [m] with roll, pitch, yaw ``rpy`` [rad]."""
    return RigidTransform(RotationMatrix(RollPitchYaw(np.asarray(rpy, dtype=float))), position)


def recording_frames(times, fps: float) -> np.ndarray:
    """Indices into ``times`` (S,) of the samples nearest to each frame time ``k / fps`` from
    the first sample to the last (both included): the frames of a recording."""
    times = np.asarray(times, dtype=float)
    if times.ndim != 1 or len(times) < 1 or np.any(np.diff(times) <= 0):
        raise ValueError("times must be an increasing 1-d array")
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps!r}")
    frame_times = times[0] + np.arange(int(np.floor((times[-1] - times[0]) * fps + 1e-9)) + 1) / fps
    index = np.clip(np.searchsorted(times, frame_times), 0, len(times) - 1)
    before = np.clip(index - 1, 0, len(times) - 1)
    nearer = np.abs(times[before] - frame_times) < np.abs(times[index] - frame_times)
    index = np.where(nearer, before, index)
    return np.unique(np.append(index, len(times) - 1))


def record_poses(
    meshcat: Meshcat, path: str, times, positions, rpy=None, *, fps: float = 32.0
) -> int:
    """Moves the object at ``path`` through ``positions`` (S, 3) (and ``rpy`` (S, 3) [rad])
    at ``times`` (S,) [s] in Meshcat's recording (``StartRecording`` first), one key frame per
    ``1 / fps`` s and one at the last sample; leaves the object at its last pose. Returns the
    number of key frames."""
    times = np.asarray(times, dtype=float)
    positions = np.asarray(positions, dtype=float)
    rpy = np.zeros_like(positions) if rpy is None else np.asarray(rpy, dtype=float)
    if positions.shape != (len(times), 3) or rpy.shape != positions.shape:
        raise ValueError(
            f"positions and rpy must be ({len(times)}, 3), got {positions.shape}, {rpy.shape}"
        )
    frames = recording_frames(times, fps)
    for k in frames:
        meshcat.SetTransform(path, pose(positions[k], rpy[k]), float(times[k]))
    return len(frames)


def top_view(meshcat: Meshcat, x_range, y_range, height: float = 50.0) -> None:
    """An orthographic camera looking down -z from ``height`` [m], world x to the right and y up,
    showing ``x_range`` x ``y_range`` (the aspect the page's window should have)."""
    (x0, x1), (y0, y1) = (tuple(float(v) for v in r) for r in (x_range, y_range))
    if not (x0 < x1 and y0 < y1):
        raise ValueError(f"top_view needs increasing ranges, got x {x_range}, y {y_range}")
    # 2-D mode looks along the camera frame's +y with its +z up: rotate that onto -z_W, +y_W.
    # The camera stays above the origin (the viewer's orbit target: a camera anywhere else
    # is turned towards it, an oblique view); the window is offset instead.
    meshcat.SetCameraTarget([0.0, 0.0, 0.0])  # undo a scene's SetCameraPose target
    X_WC = RigidTransform(RotationMatrix.MakeXRotation(-np.pi / 2), [0.0, 0.0, height])
    meshcat.Set2dRenderMode(X_WC, x0, x1, y0, y1)


def finish_recording(meshcat: Meshcat, autoplay: bool = True) -> None:
    """Stops the recording and publishes it (the page's slider plays it, once, then holds
    the last frame)."""
    meshcat.StopRecording()
    animation = meshcat.get_mutable_recording()
    animation.set_autoplay(autoplay)
    animation.set_repetitions(1)
    animation.set_clamp_when_finished(True)
    meshcat.PublishRecording()


def write_html(meshcat: Meshcat, path: str | Path) -> tuple[int, float]:
    """Writes Meshcat's self-contained page (``StaticHtml``: the scene, the recording and the
    viewer's JavaScript; opens offline) to ``path``; returns (bytes, seconds taken)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    html = meshcat.StaticHtml()
    path.write_text(html)
    return len(html.encode()), time.perf_counter() - start


def serve(meshcat: Meshcat, seconds: float | None = None) -> None:
    """Keeps the live server up for a browser: prints its URL, then waits ``seconds`` [s], or
    for Enter when None (and returns at once when stdin is not a terminal)."""
    print(f"Meshcat: open {meshcat.web_url()} in a browser", flush=True)
    if seconds is not None:
        time.sleep(float(seconds))
    elif sys.stdin is not None and sys.stdin.isatty():
        input("press Enter to stop the server ")
