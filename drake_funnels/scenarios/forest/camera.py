"""The drone's depth camera in the forest (Sec. VI-B): analytic, batched ray casting.

**Pose.** An image is taken at the drone's planned (nominal) pose; at every decision the
nominal attitude is level with yaw 0, so a pose is a position p = (x, y, z) [m] in the forest's
world frame W (x right, y along the flight, z up; ``field.py``). The camera C sits at
``p + mount_offset`` (0.17 m ahead of and 0.09 m below the centre) and looks along +y pitched
``pitch_deg`` (4.4 degrees) down, as the base code's ``envs/Quad_Simulator.py`` ``mount_cam``
(camera vector (1, 1, -0.11) and offset (0.12, 0.12, -0.09) in its body frame, whose x axis
points 45 degrees off the flight direction).

**Camera frame** (Drake's ``RgbdSensor``): +Z_C is the optical axis, +X_C image right (world
+x), +Y_C image down; with pitch theta, ``R_WC = [X_C Y_C Z_C]`` has columns (1, 0, 0),
(0, -sin theta, -cos theta), (0, cos theta, -sin theta) (:func:`camera_rotation`).

**Pixels.** Drake's ``CameraInfo(width, height, fov_y)``: ``fov_deg`` is the *vertical* field
of view (130 degrees; aspect 1, so the horizontal one is the same), focal length
``f = height / (2 tan(fov_y / 2))`` [px] and principal point ``cx = width / 2 - 0.5``,
``cy = height / 2 - 0.5``. Row v = 0 is the image's top, column u = 0 its left. Pixel (u, v)
is the ray ``d_C = ((u + PIXEL_OFFSET - cx) / f, (v + PIXEL_OFFSET - cy) / f, 1)`` with
``PIXEL_OFFSET = 0.5``: measured against Drake's VTK renderer (``drake_render.py``), which
samples half a pixel off ``CameraInfo``'s principal point; ``tests/test_forest_camera.py``
shows that ``PIXEL_OFFSET = 0`` disagrees with it on many pixels. For the default 50 x 50
image column 24 and row 24 are thus the optical axis' column and row.

**Depth** is z-depth along the optical axis, what ``RgbdSensor`` returns: the point
``c + t R_WC d_C`` is at depth t. :func:`render_depth_metric` gives it in metres (inf where a
ray hits nothing); :func:`render_depth` clips it at ``max_depth`` and scales it to [0, 1]
(``depth / max_depth``; misses and anything beyond ``max_depth`` are 1).

**Scene.** The batch's vertical cylinders (infinitely tall), the walls' inner faces
``x = +-ForestConfig.wall_inner_x``, the ceiling's lower face ``z = ceiling_z`` and the ground
``z = 0``, the last four as planes. For a camera inside the corridor (``|x| < wall_inner_x``,
``0 < z < ceiling_z``) this is exactly the scene of boxes ``drake_render.py`` renders; outside
it the planes stand in for the boxes (seen from either side, of no thickness). A ray hits a
cylinder at the smallest positive root of its 2-d ray-circle equation in xy (the z-depth t is
the ray parameter of ``d_W = R_WC d_C``, whose xy part depends on the pixel's column and row).

**Speed.** One compiled loop (numba, one thread) per image: the walls' depth depends only on
the column and the ground's and ceiling's only on the row; each cylinder is culled when it lies
behind the camera or (for :func:`render_depth`) every point of it between the ground and the
ceiling is deeper than ``max_depth``, and is otherwise tested only on the columns of each row
its silhouette can cover (the tangent rays' interval, widened by a pixel).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from drake_funnels.checks import check_finite, check_int, is_int, is_real
from drake_funnels.scenarios.forest.field import ForestBatch

#: Pixel (u, v)'s ray passes through ``(u + PIXEL_OFFSET, v + PIXEL_OFFSET)`` in Drake's
#: ``CameraInfo`` pixel coordinates (module docstring).
PIXEL_OFFSET = 0.5


@dataclass(frozen=True)
class CameraConfig:
    """The depth camera (module docstring). Lengths in m, angles in degrees.

    Attributes:
        width, height: image size [px].
        fov_deg: vertical field of view (Drake's ``CameraInfo`` fov_y); the horizontal one is
            ``2 atan(width / height tan(fov_y / 2))``, the same for the square default.
        mount_offset: camera position minus the drone's centre, world frame (level, yaw 0).
        pitch_deg: optical axis below the horizontal (positive down).
        max_depth: depths beyond this are "far" (1 in :func:`render_depth`).
    """

    width: int = 50
    height: int = 50
    fov_deg: float = 130.0
    mount_offset: tuple[float, float, float] = (0.0, 0.17, -0.09)
    pitch_deg: float = 4.4
    max_depth: float = 10.0

    def __post_init__(self):
        check_int("CameraConfig.width", self.width, 1)
        check_int("CameraConfig.height", self.height, 1)
        for name in ("fov_deg", "pitch_deg", "max_depth"):
            value = getattr(self, name)
            if not (is_real(value) and np.isfinite(value)):
                raise ValueError(f"CameraConfig.{name} must be a finite number, got {value!r}")
        if not 0 < self.fov_deg < 180:
            raise ValueError(f"CameraConfig.fov_deg must lie in (0, 180), got {self.fov_deg!r}")
        if not self.max_depth > 0:
            raise ValueError(f"CameraConfig.max_depth must be positive, got {self.max_depth!r}")
        if not abs(self.pitch_deg) + 0.5 * self.fov_deg < 90:
            raise ValueError(
                f"CameraConfig: |pitch_deg| + fov_deg / 2 = "
                f"{abs(self.pitch_deg) + 0.5 * self.fov_deg!r} must be < 90: every pixel's ray "
                "must head forward (+y)"
            )
        offset = tuple(float(v) for v in np.asarray(self.mount_offset, dtype=float).ravel())
        if len(offset) != 3 or not all(np.isfinite(offset)):
            raise ValueError(
                f"CameraConfig.mount_offset must be 3 finite numbers, got {self.mount_offset!r}"
            )
        object.__setattr__(self, "mount_offset", offset)

    @property
    def focal(self) -> float:
        """Focal length [px], both axes (``CameraInfo.focal_x()``, ``focal_y()``)."""
        return 0.5 * self.height / np.tan(0.5 * np.radians(self.fov_deg))

    @property
    def center(self) -> tuple[float, float]:
        """Principal point (cx, cy) [px] (``CameraInfo.center_x()``, ``center_y()``)."""
        return 0.5 * self.width - 0.5, 0.5 * self.height - 0.5


def camera_rotation(config: CameraConfig) -> np.ndarray:
    """``R_WC`` (3, 3): the camera frame's axes (X_C right, Y_C down, Z_C optical) in W."""
    theta = np.radians(config.pitch_deg)
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[1.0, 0.0, 0.0], [0.0, -s, c], [0.0, -c, -s]])


def pixel_rays(config: CameraConfig, pixel_offset: float = PIXEL_OFFSET) -> np.ndarray:
    """(H, W, 3) each pixel's ray ``d_C = (a, b, 1)`` in the camera frame (module docstring),
    row v = 0 at the top; ``pixel_offset`` other than ``PIXEL_OFFSET`` only to compare
    conventions."""
    cx, cy = config.center
    a = (np.arange(config.width) + pixel_offset - cx) / config.focal
    b = (np.arange(config.height) + pixel_offset - cy) / config.focal
    rays = np.ones((config.height, config.width, 3))
    rays[..., 0] = a[None, :]
    rays[..., 1] = b[:, None]
    return rays


def world_rays(config: CameraConfig, pixel_offset: float = PIXEL_OFFSET) -> np.ndarray:
    """(H, W, 3) ``d_W = R_WC d_C``: the point ``c + t d_W`` is at z-depth t."""
    return pixel_rays(config, pixel_offset) @ camera_rotation(config).T


def camera_positions(positions: np.ndarray, config: CameraConfig) -> np.ndarray:
    """(R, 3) camera positions [m] of the drone positions ``positions`` (R, 3) [m]."""
    return np.asarray(positions, dtype=float) + np.asarray(config.mount_offset)


def render_depth_metric(
    batch: ForestBatch,
    env: np.ndarray,
    positions: np.ndarray,
    config: CameraConfig | None = None,
    *,
    pixel_offset: float = PIXEL_OFFSET,
) -> np.ndarray:
    """(R, H, W) float32 z-depth [m] (inf where a ray hits nothing) of the field
    ``batch[env[i]]`` seen from the drone position ``positions[i]`` (module docstring)."""
    return _render(batch, env, positions, config, np.inf, pixel_offset)


def render_depth(
    batch: ForestBatch,
    env: np.ndarray,
    positions: np.ndarray,
    config: CameraConfig | None = None,
    *,
    pixel_offset: float = PIXEL_OFFSET,
) -> np.ndarray:
    """(R, H, W) float32 depth images in [0, 1]: ``min(depth, max_depth) / max_depth``, so
    misses and depths beyond ``config.max_depth`` are 1 (:func:`render_depth_metric`)."""
    config = _config(config)
    depth = _render(batch, env, positions, config, config.max_depth, pixel_offset)
    np.minimum(depth, config.max_depth, out=depth)
    depth /= np.float32(config.max_depth)
    return depth


def check_poses(batch: ForestBatch, env, positions) -> tuple[np.ndarray, np.ndarray]:
    """(env (R,) int64, positions (R, 3) float) checked: ``env`` integers indexing ``batch``,
    ``positions`` finite; a TypeError or ValueError naming the bad value otherwise."""
    if not isinstance(batch, ForestBatch):
        raise TypeError(f"batch must be a ForestBatch, got {type(batch).__name__}")
    env_array = np.asarray(env)
    if env_array.ndim != 1:
        raise ValueError(f"env must be a 1-d array of field indices, got shape {env_array.shape}")
    if env_array.size and not np.issubdtype(env_array.dtype, np.integer):
        bad = next((e for e in env_array.tolist() if not is_int(e)), env_array[0])
        raise TypeError(f"env must hold integer field indices, got {bad!r}")
    env_array = env_array.astype(np.int64)
    outside = (env_array < 0) | (env_array >= len(batch))
    if outside.any():
        i = int(np.flatnonzero(outside)[0])
        raise ValueError(
            f"env[{i}] = {int(env_array[i])} is out of range for a batch of {len(batch)} fields"
        )
    pos = np.asarray(positions)
    if pos.shape != (env_array.size, 3):
        raise ValueError(
            f"positions must be (R, 3) = ({env_array.size}, 3) for {env_array.size} field "
            f"indices, got shape {pos.shape}"
        )
    if (pos.size and not np.issubdtype(pos.dtype, np.number)) or np.iscomplexobj(pos):
        raise TypeError(f"positions must be real numbers [m], got dtype {pos.dtype}")
    pos = pos.astype(float)
    check_finite(pos, "positions", "positions [m]")
    return env_array, pos


def _config(config) -> CameraConfig:
    config = CameraConfig() if config is None else config
    if not isinstance(config, CameraConfig):
        raise TypeError(f"config must be a CameraConfig, got {type(config).__name__}")
    return config


def _render(batch, env, positions, config, cull_depth, pixel_offset) -> np.ndarray:
    config = _config(config)
    env, positions = check_poses(batch, env, positions)
    rays = world_rays(config, pixel_offset)
    out = np.empty((env.size, config.height, config.width), dtype=np.float32)
    forest = batch.config
    _render_kernel(
        np.ascontiguousarray(batch.centres),
        np.ascontiguousarray(batch.radii),
        env,
        camera_positions(positions, config),
        np.ascontiguousarray(rays[0, :, 0]),  # d_x: one per column
        np.ascontiguousarray(rays[:, 0, 1]),  # d_y: one per row
        np.ascontiguousarray(rays[:, 0, 2]),  # d_z: one per row
        config.focal,
        config.center[0] - pixel_offset,
        np.radians(config.pitch_deg),
        forest.wall_inner_x,
        forest.ceiling_z,
        float(cull_depth),
        out,
    )
    return out


@numba.njit(cache=True, inline="always")
def _plane_depth(plane: float, origin: float, direction: float) -> float:
    """Ray parameter of the plane ``coordinate = plane`` (inf if not ahead)."""
    if direction == 0.0:
        return np.inf
    t = (plane - origin) / direction
    return t if t > 0.0 else np.inf


@numba.njit(cache=True)
def _render_kernel(
    centres, radii, env, cams, dx, dy, dz, focal, u_zero, pitch, wall, ceiling, cull, out
):
    """``out[i, v, u]``: z-depth of pixel (u, v) of image i (module docstring). ``dx[u]``,
    ``dy[v]``, ``dz[v]``: the world ray's components (it is level in x: pitch only); column u
    has ``dx = (u - u_zero) / focal``; cylinders deeper than ``cull`` everywhere are skipped."""
    H, W = dy.size, dx.size
    M = radii.shape[1]
    c, s = np.cos(pitch), np.sin(pitch)
    row_bg = np.empty(H)
    # The largest horizontal distance per unit z-depth along each row.
    dx_max = max(abs(dx[0]), abs(dx[W - 1]))
    row_speed = np.sqrt(dx_max * dx_max + dy * dy)
    dy_lo, dy_hi = dy.min(), dy.max()
    a_lo, a_hi = dx[0] - 1.0 / focal, dx[W - 1] + 1.0 / focal  # the columns, widened by one
    col_bg = np.empty(W)
    for i in range(env.size):
        e = env[i]
        ox, oy, oz = cams[i, 0], cams[i, 1], cams[i, 2]
        for v in range(H):
            row_bg[v] = min(_plane_depth(0.0, oz, dz[v]), _plane_depth(ceiling, oz, dz[v]))
        for u in range(W):
            col_bg[u] = min(_plane_depth(wall, ox, dx[u]), _plane_depth(-wall, ox, dx[u]))
        image = out[i]
        for v in range(H):
            for u in range(W):
                image[v, u] = min(row_bg[v], col_bg[u])
        # The shallowest point of a cylinder between the ground and the ceiling (the only part
        # visible from inside the slab): y nearest, z at the top (pitched down) or bottom.
        in_slab = 0.0 <= oz <= ceiling
        z_gain = max((ceiling - oz) * s, -oz * s)
        for j in range(M):
            r = radii[e, j]
            wx, wy = ox - centres[e, j, 0], oy - centres[e, j, 1]  # camera minus centre
            if wy > r:  # behind the camera: every ray heads forward (+y)
                continue
            if in_slab and (-wy - r) * c - z_gain > cull:
                continue
            cc = wx * wx + wy * wy - r * r
            # Tangent rays: dx / dy in [lo, hi] (dy > 0) when the circle lies ahead.
            bounded = wy * wy > r * r and cc > 0.0
            if bounded:
                root = r * np.sqrt(cc)
                lo = (wx * wy - root) / (wy * wy - r * r)
                hi = (wx * wy + root) / (wy * wy - r * r)
                if min(lo * dy_lo, lo * dy_hi) > a_hi or max(hi * dy_lo, hi * dy_hi) < a_lo:
                    continue  # outside the field of view
            reach = np.sqrt(cc + r * r) - r  # horizontal distance to the circle
            for v in range(H):
                if reach > row_bg[v] * row_speed[v]:  # the ground or ceiling is nearer
                    continue
                u0, u1 = 0, W - 1
                if bounded:  # the tangent rays' columns, widened by one
                    first = dy[v] * lo * focal + u_zero - 1.0
                    last = dy[v] * hi * focal + u_zero + 1.0
                    if first > W - 1 or last < 0.0:
                        continue
                    u0, u1 = int(max(first, 0.0)), int(np.ceil(min(last, W - 1.0)))
                for u in range(u0, u1 + 1):
                    aa = dx[u] * dx[u] + dy[v] * dy[v]
                    bb = wx * dx[u] + wy * dy[v]
                    disc = bb * bb - aa * cc
                    if disc < 0.0:
                        continue
                    sq = np.sqrt(disc)
                    t = (-bb - sq) / aa
                    if t <= 0.0:
                        t = (-bb + sq) / aa
                    if 0.0 < t < image[v, u]:
                        image[v, u] = t
