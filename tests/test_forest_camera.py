"""The forest's depth camera (``scenarios/forest/camera.py``) against Drake's ``RgbdSensor``
(``scenarios/forest/drake_render.py``), a brute-force ray caster and a hand-computed image.

*Silhouette pixel*: a pixel whose footprint holds an edge between two surfaces: the rays
through its centre and through the midpoints of its four sides (half a pixel left, right, up
and down) do not all hit the same surface (cylinder j, a wall, the ground or the ceiling) in
the brute-force caster. Drake samples each pixel at one point of a tessellated scene, so only
there may the two disagree on what a pixel sees. *Far-band pixel*: analytic depth within
``TOL`` of ``max_depth`` (either side may call it beyond the range).

Budget: < 60 s (about 5 s: 4 Drake scenes of 10 images of 50 x 50 in all, brute-force casts,
one numba compile if its cache is cold).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from drake_funnels.scenarios.forest import camera
from drake_funnels.scenarios.forest.field import ForestBatch

drake_render = pytest.importorskip("drake_funnels.scenarios.forest.drake_render")

#: Largest |depth difference| [m] allowed against Drake on non-silhouette pixels.
TOL = 0.01
CONFIG = camera.CameraConfig()
#: Surface labels of :func:`reference`: 0 ground, 1 ceiling, 2 and 3 the walls, 4 + j cylinder j.
GROUND, CEILING = 0, 1


def reference(batch, env, positions, config, offset_u, offset_v):
    """(depth (R, H, W) [m], surface label (R, H, W)) by brute force: every pixel's ray
    through ``(u + offset_u, v + offset_v)`` against every plane and cylinder."""
    cx, cy = config.center
    a = (np.arange(config.width) + offset_u - cx) / config.focal
    b = (np.arange(config.height) + offset_v - cy) / config.focal
    rays_c = np.stack(np.broadcast_arrays(a[None, :], b[:, None], 1.0), -1)
    d = rays_c @ camera.camera_rotation(config).T
    forest = batch.config
    planes = ((0.0, 2), (forest.ceiling_z, 2), (forest.wall_inner_x, 0), (-forest.wall_inner_x, 0))
    depth = np.full((len(env), config.height, config.width), np.inf)
    label = np.full(depth.shape, -1)
    for i, (e, o) in enumerate(zip(env, camera.camera_positions(positions, config), strict=True)):
        candidates = []
        for plane, axis in planes:
            with np.errstate(divide="ignore", invalid="ignore"):
                candidates.append((plane - o[axis]) / d[..., axis])
        h = d[..., :2]
        hh = np.sum(h * h, -1)
        for centre, r in zip(batch.centres[e], batch.radii[e], strict=True):
            w = o[:2] - centre
            bb = h @ w
            disc = bb * bb - hh * (w @ w - r * r)
            root = np.sqrt(np.maximum(disc, 0.0))
            near, far = (-bb - root) / hh, (-bb + root) / hh
            t = np.where(near > 0, near, far)
            candidates.append(np.where(disc >= 0, t, np.inf))
        t = np.stack(candidates)
        t[~(t > 0)] = np.inf
        depth[i], label[i] = t.min(0), np.where(np.isfinite(t.min(0)), t.argmin(0), -1)
    return depth, label


def silhouette(batch, env, positions, config):
    """(R, H, W) True on silhouette pixels (module docstring)."""
    p = camera.PIXEL_OFFSET
    offsets = ((p, p), (p - 0.5, p), (p + 0.5, p), (p, p - 0.5), (p, p + 0.5))
    labels = [reference(batch, env, positions, config, *o)[1] for o in offsets]
    return np.any([lab != labels[0] for lab in labels[1:]], axis=0)


def poses(batch, env_index, count, rng, clearance=0.2):
    """``count`` drone positions inside the corridor whose camera is ``clearance`` [m] clear of
    every cylinder of field ``env_index``."""
    out = []
    while len(out) < count:
        p = rng.uniform((-4.0, -1.0, 0.5), (4.0, 12.0, 3.5))
        c = camera.camera_positions(p[None], CONFIG)[0]
        gap = np.hypot(*(batch.centres[env_index] - c[:2]).T) - batch.radii[env_index]
        if gap.min() > clearance:
            out.append(p)
    return np.array(out)


def compare(analytic, drake, excluded, max_depth):
    """(hit/miss disagreements, |depth diff| on pixels both call hits) away from ``excluded``
    and the far band."""
    far_band = np.abs(analytic - max_depth) <= TOL
    keep = ~excluded & ~far_band
    analytic_hit, drake_hit = analytic < max_depth, np.isfinite(drake)
    both = keep & analytic_hit & drake_hit
    with np.errstate(invalid="ignore"):  # inf - inf where both miss
        diff = np.abs(analytic - drake)[both]
    return np.count_nonzero(keep & (analytic_hit != drake_hit)), diff


@pytest.fixture(scope="module")
def random_scenes():
    """3 random fields x 3 poses: (batch, env, positions, Drake's depth)."""
    batch = ForestBatch.from_seeds([3, 17, 40])
    rng = np.random.default_rng(5)
    positions = np.concatenate([poses(batch, e, 3, rng) for e in range(3)])
    env = np.repeat(np.arange(3), 3)
    drake = np.concatenate(
        [drake_render.drake_depth_images(batch, e, positions[env == e], CONFIG) for e in range(3)]
    )
    return batch, env, positions, drake


def test_matches_drake_on_random_fields(random_scenes):
    batch, env, positions, drake = random_scenes
    analytic = camera.render_depth_metric(batch, env, positions, CONFIG)
    edges = silhouette(batch, env, positions, CONFIG)
    assert 0 < edges.mean() < 0.2  # a few edges, most pixels compared
    mismatches, diff = compare(analytic, drake, edges, CONFIG.max_depth)
    assert mismatches == 0
    assert diff.size > 0.5 * analytic.size
    assert diff.max() <= TOL, diff.max()
    # Drake reports inf beyond max_depth: the far pixels of both agree.
    assert np.count_nonzero(analytic > CONFIG.max_depth + TOL) > 0
    scaled = camera.render_depth(batch, env, positions, CONFIG)
    assert scaled.dtype == np.float32 and scaled.min() >= 0 and scaled.max() == 1
    np.testing.assert_allclose(
        scaled, np.minimum(analytic, CONFIG.max_depth) / CONFIG.max_depth, rtol=1e-6
    )


def test_other_pixel_conventions_disagree_with_drake(random_scenes):
    batch, env, positions, drake = random_scenes
    edges = silhouette(batch, env, positions, CONFIG)
    for offset in (camera.PIXEL_OFFSET - 0.5, camera.PIXEL_OFFSET + 0.5):
        shifted = camera.render_depth_metric(batch, env, positions, CONFIG, pixel_offset=offset)
        mismatches, diff = compare(shifted, drake, edges, CONFIG.max_depth)
        wrong = mismatches + np.count_nonzero(diff > TOL)
        assert wrong > 0.25 * drake.size, (offset, wrong)


def test_kernel_matches_brute_force_everywhere():
    """The culling changes nothing: random poses, inside cylinders and outside the corridor
    included, equal the brute-force caster to float32 rounding."""
    batch = ForestBatch.from_seeds(range(4))
    rng = np.random.default_rng(11)
    count = 120
    env = rng.integers(0, len(batch), count)
    positions = rng.uniform((-6.0, -3.0, -0.5), (6.0, 16.0, 4.5), (count, 3))
    positions[:10, :2] = batch.centres[env[:10], 0] - np.asarray(CONFIG.mount_offset[:2])
    for config in (CONFIG, dataclasses.replace(CONFIG, width=37, height=23, pitch_deg=-20.0)):
        expected, _ = reference(batch, env, positions, config, *(2 * (camera.PIXEL_OFFSET,)))
        got = camera.render_depth_metric(batch, env, positions, config)
        np.testing.assert_array_equal(np.isinf(got), np.isinf(expected))
        hit = np.isfinite(expected)
        np.testing.assert_allclose(got[hit], expected[hit], rtol=2e-7)
        scaled = camera.render_depth(batch, env, positions, config)
        clipped = np.minimum(expected, config.max_depth) / config.max_depth
        np.testing.assert_allclose(scaled, clipped, rtol=2e-7)


def test_one_cylinder_dead_ahead_gives_the_hand_computed_column():
    """Cylinder centre (0, y_c), radius r; drone at (0, y_d, z_d), so the camera is at
    (0, y_o, z_o) = (0, y_d + 0.17, z_d - 0.09). Column 24 of the 50 x 50 image is the optical
    axis' column (d_C = (0, b_v, 1), b_v = (v + 0.5 - 24.5) / f): its world ray
    (0, cos p - b_v sin p, -sin p - b_v cos p) meets the cylinder at its nearest point
    y = y_c - r, at z-depth ``(y_c - r - y_o) / (cos p - b_v sin p)``, the ground at
    ``z_o / (sin p + b_v cos p)`` (where that is positive) and the ceiling at
    ``(z_ceiling - z_o) / -(sin p + b_v cos p)``; the pixel's depth is the least of them. The
    field is mirror-symmetric about x = 0, so the image is symmetric about column 24."""
    y_c, r, drone = 6.0, 0.25, np.array([0.0, 1.0, 2.0])
    batch = ForestBatch.from_obstacles([[0.0, y_c]], [r])
    ceiling = batch.config.ceiling_z
    y_o, z_o = drone[1] + 0.17, drone[2] - 0.09
    p = np.radians(4.4)

    def column(v):
        b = (v + 0.5 - 24.5) / CONFIG.focal
        down = np.sin(p) + b * np.cos(p)
        with np.errstate(divide="ignore"):
            plane = np.where(down > 0, z_o / down, (ceiling - z_o) / -down)
        cylinder = (y_c - r - y_o) / (np.cos(p) - b * np.sin(p))
        return np.minimum(cylinder, plane), cylinder < plane

    v = np.arange(50)
    expected, on_cylinder = column(v)
    assert on_cylinder.sum() >= 5 and (~on_cylinder).sum() >= 5  # both kinds of row
    assert expected[24] == pytest.approx((y_c - r - y_o) / np.cos(p))
    # Rows whose footprint holds the cylinder's foot or top are silhouette rows.
    edge = (column(v - 0.5)[1] != on_cylinder) | (column(v + 0.5)[1] != on_cylinder)

    env, positions = np.array([0]), drone[None]
    analytic = camera.render_depth_metric(batch, env, positions, CONFIG)[0]
    np.testing.assert_allclose(analytic[:, 24], expected, rtol=1e-6)
    np.testing.assert_array_equal(analytic[:, 23::-1], analytic[:, 25:49])
    scaled = camera.render_depth(batch, env, positions, CONFIG)[0]
    np.testing.assert_allclose(scaled[:, 24], np.minimum(expected, 10.0) / 10.0, rtol=1e-6)

    drake = drake_render.drake_depth_images(batch, 0, positions, CONFIG)[0]
    keep = ~edge & (expected < CONFIG.max_depth - TOL)
    assert np.abs(drake[keep, 24] - expected[keep]).max() <= TOL
    # Drake's image is symmetric about column 24, not about 24.5 (the other convention).
    edges = silhouette(batch, env, positions, CONFIG)[0]
    mirrored = edges[:, 23::-1] | edges[:, 25:49]
    _, about_24 = compare(drake[:, 23::-1], drake[:, 25:49], mirrored, CONFIG.max_depth)
    assert about_24.max() <= TOL
    # The ground's and ceiling's depth depends on the row only: compare where a wall or the
    # cylinder is seen.
    _, label = reference(batch, env, positions, CONFIG, *(2 * (camera.PIXEL_OFFSET,)))
    rowwise = (label[0] == GROUND) | (label[0] == CEILING)
    mirrored = rowwise[:, 24::-1] | rowwise[:, 25:]
    _, about_24_5 = compare(drake[:, 24::-1], drake[:, 25:], mirrored, CONFIG.max_depth)
    assert np.count_nonzero(about_24_5 > TOL) > 0.5 * about_24_5.size, about_24_5.size


def test_bad_input_raises():
    batch = ForestBatch.from_seeds([0, 1])
    env, positions = np.array([0, 1]), np.array([[0.0, 1.0, 2.0], [0.5, 2.0, 1.5]])
    with pytest.raises(ValueError, match=r"positions must be \(R, 3\) = \(2, 3\)"):
        camera.render_depth(batch, env, positions[:, :2])
    with pytest.raises(ValueError, match=r"positions must be \(R, 3\)"):
        camera.render_depth(batch, env[:1], positions)
    nan = positions.copy()
    nan[1, 2] = np.nan
    with pytest.raises(ValueError, match=r"positions \[m\] must be finite, got positions\[1, 2\]"):
        camera.render_depth_metric(batch, env, nan)
    with pytest.raises(ValueError, match=r"env\[1\] = 2 is out of range for a batch of 2"):
        camera.render_depth(batch, np.array([0, 2]), positions)
    with pytest.raises(ValueError, match=r"env\[0\] = -1 is out of range"):
        camera.render_depth(batch, np.array([-1, 0]), positions)
    with pytest.raises(TypeError, match="env must hold integer field indices, got 0.5"):
        camera.render_depth(batch, np.array([0.5, 1.0]), positions)
    with pytest.raises(ValueError, match="env must be a 1-d array"):
        camera.render_depth(batch, np.array([[0, 1]]), positions)
    with pytest.raises(TypeError, match="batch must be a ForestBatch"):
        camera.render_depth("forest", env, positions)
    with pytest.raises(TypeError, match="config must be a CameraConfig"):
        camera.render_depth(batch, env, positions, {"width": 50})
    with pytest.raises(ValueError, match=r"env\[0\] = 5 is out of range"):
        drake_render.drake_depth_images(batch, 5, positions[:1])
    with pytest.raises(ValueError, match=r"positions must be \(R, 3\)"):
        drake_render.drake_depth_images(batch, 0, positions[0])
    assert camera.render_depth(batch, env[:0], positions[:0]).shape == (0, 50, 50)


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("width", 0, "CameraConfig.width must be an integer >= 1"),
        ("height", 2.5, "CameraConfig.height must be an integer >= 1"),
        ("fov_deg", 180.0, r"CameraConfig.fov_deg must lie in \(0, 180\)"),
        ("fov_deg", np.nan, "CameraConfig.fov_deg must be a finite number"),
        ("max_depth", 0.0, "CameraConfig.max_depth must be positive"),
        ("pitch_deg", 30.0, "must be < 90: every pixel's ray must head forward"),
        ("mount_offset", (0.0, 0.17), "CameraConfig.mount_offset must be 3 finite numbers"),
        ("mount_offset", (0.0, np.inf, 0.0), "CameraConfig.mount_offset must be 3 finite"),
    ],
)
def test_bad_config_raises(field, value, message):
    with pytest.raises(ValueError, match=message):
        camera.CameraConfig(**{field: value})


def test_camera_frame():
    """Optical axis (Z_C) along +y pitched 4.4 degrees down, X_C = +x (right), Y_C down; the
    camera 0.17 m ahead of and 0.09 m below the drone; Drake's CameraInfo intrinsics."""
    R = camera.camera_rotation(CONFIG)
    p = np.radians(4.4)
    np.testing.assert_allclose(R[:, 2], [0.0, np.cos(p), -np.sin(p)], atol=1e-15)
    np.testing.assert_allclose(R[:, 0], [1.0, 0.0, 0.0])
    assert R[2, 1] < -0.99
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-15)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(
        camera.camera_positions([[1.0, 2.0, 3.0]], CONFIG), [[1, 2.17, 2.91]]
    )
    from pydrake.systems.sensors import CameraInfo

    info = CameraInfo(50, 50, np.radians(130.0))
    assert CONFIG.focal == pytest.approx(info.focal_y()) and info.focal_x() == info.focal_y()
    assert CONFIG.center == (info.center_x(), info.center_y())
    rays = camera.pixel_rays(CONFIG)
    assert rays.shape == (50, 50, 3)
    assert rays[0, 0, 0] < 0 and rays[0, 0, 1] < 0  # row 0 is the top, column 0 the left
    assert rays[24, 24, 0] == 0 and rays[24, 24, 1] == 0
