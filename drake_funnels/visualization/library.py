"""A primitive library with its funnels in 3-D (the paper's Figs. 4a and 4b): each primitive's
interval boxes over the first three state components, in the primitives' common local frame
(the car: x, y [m] and its heading [rad] as height, scaled by ``z_scale``; the drone: x, y,
z [m]), its nominal path, and any simulated paths.

    draw_library(meshcat, car.primitive_library(), car.funnel_library(), z_scale=10.0)
"""

from __future__ import annotations

import numpy as np
from pydrake.geometry import Meshcat, Rgba

from drake_funnels.visualization.meshcat_scene import (
    NOMINAL,
    set_boxes,
    set_path,
    start_meshcat,
    write_html,
)

#: One translucent colour per primitive, in library order (cycled).
PALETTE = (
    (0.12, 0.47, 0.71),
    (1.0, 0.5, 0.05),
    (0.17, 0.63, 0.17),
    (0.84, 0.15, 0.16),
    (0.58, 0.4, 0.74),
    (0.55, 0.34, 0.29),
    (0.89, 0.47, 0.76),
)


def draw_library(
    meshcat: Meshcat,
    library,
    funnels,
    *,
    paths: dict | None = None,
    every: int = 4,
    z_scale: float = 1.0,
) -> int:
    """Draws every primitive of ``library`` with ``funnels[name]`` (every ``every``-th interval
    box; each holds its interval's reachable states), its nominal, and ``paths[name]`` (a list
    of (S, >= 3) state arrays, local frame); returns the boxes drawn."""
    if not (isinstance(every, int) and every >= 1):
        raise ValueError(f"every must be an integer >= 1, got {every!r}")
    if not (np.isfinite(z_scale) and z_scale > 0):
        raise ValueError(f"z_scale must be positive, got {z_scale!r}")
    scale = np.array([1.0, 1.0, z_scale])
    drawn = 0
    low, high = np.full(3, np.inf), np.full(3, -np.inf)
    for k, primitive in enumerate(library):
        name = primitive.name
        funnel = funnels[name]
        r, g, b = PALETTE[k % len(PALETTE)]
        lo = funnel.interval_lo[::every, :3] * scale
        hi = funnel.interval_hi[::every, :3] * scale
        set_boxes(meshcat, f"library/{name}/funnel", lo, hi, Rgba(r, g, b, 0.3))
        drawn += len(lo)
        low, high = np.minimum(low, lo.min(axis=0)), np.maximum(high, hi.max(axis=0))
        nominal = np.asarray(funnel.nominal, dtype=float)[:, :3] * scale
        set_path(meshcat, f"library/{name}/nominal", nominal, NOMINAL)
        for i, states in enumerate((paths or {}).get(name, [])):
            points = np.asarray(states, dtype=float)[:, :3] * scale
            set_path(meshcat, f"library/{name}/paths/{i:02d}", points, Rgba(r, g, b, 1.0), 1.0)
    # The whole library in view: from behind the start, to the side and above.
    centre, span = 0.5 * (low + high), float(np.max(high - low))
    meshcat.SetCameraPose(centre + span * np.array([-0.4, -0.6, 0.45]), centre)
    return drawn


def write_library_html(
    path, library, funnels, *, paths=None, every: int = 4, z_scale: float = 1.0, meshcat=None
) -> tuple[int, float]:
    """:func:`draw_library` in ``meshcat`` (default: a new server) written as a self-contained
    page to ``path``; returns (bytes, seconds to write)."""
    meshcat = meshcat if meshcat is not None else start_meshcat()
    draw_library(meshcat, library, funnels, paths=paths, every=every, z_scale=z_scale)
    return write_html(meshcat, path)
