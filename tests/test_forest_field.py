"""The forest's fields: deterministic from the seed, redrawn while the start is unsafe, and bad
input refused by name; the collision disc's reach (budget: 5 s)."""

import numpy as np
import pytest

from drake_funnels.scenarios.forest import body
from drake_funnels.scenarios.forest.field import ForestBatch, ForestConfig, start_clearance


def test_fields_are_deterministic_and_inside_their_ranges():
    config = ForestConfig()
    a = ForestBatch.from_seeds(range(50), config)
    b = ForestBatch.from_seeds([7, 3, 7], config)
    np.testing.assert_array_equal(b.centres[0], a.centres[7])
    np.testing.assert_array_equal(b.centres[2], a.centres[7])
    np.testing.assert_array_equal(b.radii[1], a.radii[3])
    assert a.centres.shape == (50, 50, 2) and a.radii.shape == (50, 50)
    assert np.all((a.radii >= 0.05) & (a.radii <= 0.30))
    assert np.all(np.abs(a.centres[..., 0]) <= 5.0)
    assert np.all((a.centres[..., 1] >= 0.0) & (a.centres[..., 1] <= 14.0))
    # Different seeds, different fields.
    assert not np.array_equal(a.centres[0], a.centres[1])


def test_a_field_is_redrawn_while_a_cylinder_is_near_the_start():
    config = ForestConfig()
    batch = ForestBatch.from_seeds(range(300), config)
    clearance = start_clearance(batch.centres, batch.radii, config)
    assert clearance.min() >= config.safe_distance
    # The rule binds: most seeds needed a redraw (about 4.7 on average), so the redraw is part
    # of the distribution, not a corner case.
    assert np.mean(batch.redraws > 0) > 0.5
    # Without the rule the first draw would often be unsafe.
    loose = ForestBatch.from_seeds(range(300), ForestConfig(safe_distance=0.0))
    assert np.mean(start_clearance(loose.centres, loose.radii, config) < 1.25) > 0.0


def test_bad_fields_are_refused_by_name():
    with pytest.raises(ValueError, match=r"radii\[0, 1\] = -0\.1"):
        ForestBatch.from_obstacles([[0.0, 5.0], [1.0, 6.0]], [0.2, -0.1])
    with pytest.raises(ValueError, match="centres must be finite"):
        ForestBatch.from_obstacles([[np.nan, 5.0]], [0.2])
    with pytest.raises(ValueError, match=r"radii must be \(N, M\)"):
        ForestBatch.from_obstacles([[0.0, 5.0]], [0.2, 0.3])
    with pytest.raises(ValueError, match="non-negative integers"):
        ForestBatch.from_seeds([-1, 2])
    with pytest.raises(ValueError, match="radius_range must be >= 0"):
        ForestConfig(radius_range=(-0.1, 0.3))
    with pytest.raises(ValueError, match="wall_thickness must be positive"):
        ForestConfig(wall_thickness=0.0)
    with pytest.raises(ValueError, match="start z"):
        ForestConfig(start=(0.0, 0.0, 5.0))


def _disc_points(tilt, radius, half_height, n=400):
    """Points on the rim of the disc's two faces, tilted by ``tilt`` about the body y axis."""
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    pts = []
    for s in (-half_height, half_height):
        pts.append(np.stack([radius * np.cos(phi), radius * np.sin(phi), np.full(n, s)], -1))
    p = np.concatenate(pts)
    c, sn = np.cos(tilt), np.sin(tilt)
    rot = np.array([[c, 0, sn], [0, 1, 0], [-sn, 0, c]])
    return p @ rot.T


@pytest.mark.parametrize("tilt", [0.0, 0.05, 0.1, 0.166, 0.3, 0.6, 1.2])
def test_reach_formulas_match_the_disc(tilt):
    R, h = 0.3, 0.05
    pts = _disc_points(tilt, R, h, 20000)
    horizontal = np.hypot(pts[:, 0], pts[:, 1]).max()
    vertical = np.abs(pts[:, 2]).max()
    # Upper bounds (the formulas are the exact maxima; the sampled rim approaches them).
    assert horizontal <= body.horizontal_reach(tilt, R, h) + 1e-12
    assert vertical <= body.vertical_reach(tilt, R, h) + 1e-12
    assert horizontal >= body.horizontal_reach(tilt, R, h) - 1e-6
    assert vertical >= body.vertical_reach(tilt, R, h) - 1e-6


def test_tilt_bound_holds_over_its_box():
    rng = np.random.default_rng(0)
    roll = rng.uniform(-0.4, 0.4, (200, 2))
    pitch = rng.uniform(-0.4, 0.4, (200, 2))
    lo_r, hi_r = roll.min(1), roll.max(1)
    lo_p, hi_p = pitch.min(1), pitch.max(1)
    bound = body.tilt_bound(lo_r, hi_r, lo_p, hi_p)
    u = rng.uniform(size=(200, 2))
    inside = body.tilt(lo_r + u[:, 0] * (hi_r - lo_r), lo_p + u[:, 1] * (hi_p - lo_p))
    assert np.all(inside <= bound)
    with pytest.raises(ValueError, match="exceeds atan"):
        body.horizontal_reach(1.5, 0.3, 0.05)
