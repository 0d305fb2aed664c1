"""A written highway page in a real browser: headless Chromium (SwiftShader WebGL) screenshots
a fixed top view of the page's last frame; the picture is not blank, and the funnels' colours,
the traffic and the ego are where the episode puts them (budget: ~30 s).

Under ``CI=true`` a missing browser fails (``.ci/run`` installs Debian's ``chromium``);
elsewhere the test is skipped without one.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from PIL import Image
from test_visualization import HIGHWAY, highway_episode

from drake_funnels.scenarios.highway.footprints import interval_footprints
from drake_funnels.visualization import browser, scenes

#: The top view's window [m] and the screenshot's size [px]: 7.5 px per metre both ways.
X_RANGE, Y_RANGE = (-10.0, 210.0), (-6.0, 22.0)
SIZE = (1650, 210)


def _browser() -> str:
    found = browser.find_browser()
    if found is None:
        if os.environ.get("CI") == "true":
            pytest.fail("no browser: .ci/run must install chromium (apt-get install chromium)")
        pytest.skip("no chromium on this machine (apt-get install chromium)")
    return found


def _pixel(x: float, y: float) -> tuple[int, int]:
    """(row, column) of road-frame point (x, y) in the screenshot."""
    (x0, x1), (y0, y1) = X_RANGE, Y_RANGE
    return int((y1 - y) / (y1 - y0) * SIZE[1]), int((x - x0) / (x1 - x0) * SIZE[0])


def test_highway_page_in_chromium_shows_funnels_traffic_and_ego(tmp_path):
    chromium = _browser()
    ep, batch, *_ = highway_episode()
    page = tmp_path / "ep.html"
    scenes.write_episode_html(
        page, HIGHWAY, batch, ep, view=(X_RANGE, Y_RANGE), autoplay=False, fps=8.0
    )
    png = browser.screenshot(page, tmp_path / "ep.png", size=SIZE, browser=chromium)
    image = np.asarray(Image.open(png).convert("RGB")).astype(int)
    assert image.shape == (SIZE[1], SIZE[0], 3)
    assert image.std() > 20, "blank canvas"
    r, g, b = np.moveaxis(image, -1, 0)

    config = batch.config
    t_end = ep.global_times()[-1]
    vehicles = batch.vehicle_xy(t_end)[ep.environment]  # (V, 2) at the last frame
    ego = ep.path("none")[-1]

    def clear_of_cars(x, y, margin=1.5):
        cars = np.vstack([vehicles, ego[None, :2]])
        return np.all(
            (np.abs(cars[:, 0] - x) > 0.5 * config.vehicle_length + margin)
            | (np.abs(cars[:, 1] - y) > 0.5 * config.vehicle_width + margin)
        )

    # Funnels: a point inside each primitive's footprint slab, off the paths and the cars, is
    # green where C passes the primitive and red where it fails it.
    slabs = [
        interval_footprints(lo, hi, config)
        for lo, hi in zip(ep.funnel_lo, ep.funnel_hi, strict=True)
    ]

    def in_other_slab(m, x, y, margin=0.3):
        return any(
            np.any((xl - margin < x) & (x < xh + margin) & (yl - margin < y) & (y < yh + margin))
            for k, (xl, xh, yl, yh) in enumerate(slabs)
            if k != m
        )

    checked = {True: 0, False: 0}
    for m, (x_lo, x_hi, _, y_hi) in enumerate(slabs):
        for i in range(0, len(x_lo), 64):
            x, y = 0.5 * (x_lo[i] + x_hi[i]), y_hi[i] - 0.4
            if not (X_RANGE[0] < x < X_RANGE[1]) or not clear_of_cars(x, y):
                continue
            if in_other_slab(m, x, y):
                continue
            row, col = _pixel(x, y)
            failed = bool(ep.funnel_failed[m])
            if failed:
                assert r[row, col] > g[row, col] + 30, (m, i, image[row, col])
            else:
                assert g[row, col] > r[row, col] + 30, (m, i, image[row, col])
                assert g[row, col] > b[row, col] + 20, (m, i, image[row, col])
            checked[failed] += 1
    assert checked[True] >= 1 and checked[False] >= 10, checked

    # The traffic (gold) at its last-frame positions, the ego (blue) at the rollout's end.
    seen = 0
    for x, y in vehicles:
        if X_RANGE[0] + 3 < x < X_RANGE[1] - 3:
            row, col = _pixel(x, y)
            assert r[row, col] > b[row, col] + 80 and g[row, col] > b[row, col] + 50, (x, y)
            seen += 1
    assert seen >= 3
    row, col = _pixel(*ego[:2])
    assert b[row, col] > r[row, col] + 60 and b[row, col] > g[row, col] + 30, image[row, col]
    # Road (grey) away from everything.
    row, col = _pixel(100.0, config.road_y_limits[0] + 0.5)
    assert abs(r[row, col] - b[row, col]) < 12 and abs(r[row, col] - g[row, col]) < 12
