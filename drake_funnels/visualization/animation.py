"""A highway episode in matplotlib, for people who will not open a browser: a road window
following the ego with the traffic, the funnels' footprints (green safe, red failed by C),
the nominal path and the ego along a rollout; as still frames (:class:`HighwayFrames`, the
notebook's road plot) or a GIF (:func:`write_highway_gif`, Pillow's writer).

    frames = HighwayFrames(ax, episode, batch, rollout="uniform")
    frames.draw(t=6.0)
    write_highway_gif("out/episode.gif", episode, batch, rollout="uniform")
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib import animation
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PolyCollection
from matplotlib.figure import Figure
from matplotlib.patches import Polygon, Rectangle

from drake_funnels.scenarios.highway.traffic import HighwayBatch, footprint_corners
from drake_funnels.visualization.episode import Episode
from drake_funnels.visualization.highway import footprint_boxes

#: Road window [m] behind and ahead of the ego.
BEHIND, AHEAD = 15.0, 45.0


def _box_polygons(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(B, 4, 2) the (x, y) rectangles of boxes (B, >= 2)."""
    return np.stack(
        [
            lo[:, :2],
            np.stack([hi[:, 0], lo[:, 1]], -1),
            hi[:, :2],
            np.stack([lo[:, 0], hi[:, 1]], -1),
        ],
        1,
    )


class HighwayFrames:
    """The road window of ``episode`` (a highway episode of ``batch``) on ``ax``; ``draw(t)``
    moves the traffic and the ego (along ``rollout``, default the first rollout, else the
    nominal) to time t [s] and the window to the ego. Funnel footprints are drawn from every
    ``every``-th interval (each a superset of the car's footprint over its interval)."""

    def __init__(self, ax, episode: Episode, batch: HighwayBatch, *, rollout=None, every=4):
        rollout = episode.drawing_rollout("highway", batch, rollout)
        self.ax, self.episode, self.batch, self.rollout = ax, episode, batch, rollout
        config = self.config = batch.config
        self.times = episode.global_times()
        self.states = episode.path(rollout)
        y_lo, y_hi = config.road_y_limits
        ax.set_facecolor("0.55")
        for k in range(config.num_lanes + 1):
            edge = k in (0, config.num_lanes)
            ax.axhline(y_lo + k * config.lane_width, color="w", lw=1.5 if edge else 0.8,
                       ls="-" if edge else (0, (6, 6)))  # fmt: skip
        for m in range(episode.num_primitives):
            lo, hi = footprint_boxes(
                episode.funnel_lo[m, ::every], episode.funnel_hi[m, ::every], config
            )
            colour = "tab:red" if episode.funnel_failed[m] else "tab:green"
            ax.add_collection(
                PolyCollection(
                    _box_polygons(lo, hi), facecolor=colour, edgecolor="none", alpha=0.35
                )
            )
        ax.plot(*episode.path()[:, :2].T, color="k", lw=0.8, ls="--", label="nominal")
        if rollout is not None:
            ax.plot(*self.states[:, :2].T, color="tab:blue", lw=0.9, label=rollout)
        self.half = 0.5 * np.array([config.vehicle_length, config.vehicle_width])
        self.traffic = [
            ax.add_patch(Rectangle((0, 0), *(2 * self.half), color="gold", zorder=4))
            for _ in range(batch.vehicle_y.shape[1])
        ]
        self.ego = ax.add_patch(Polygon(np.zeros((4, 2)), closed=True, color="tab:blue", zorder=5))
        ax.set_ylim(y_lo - 1.0, y_hi + 1.0)
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.legend(loc="upper right", fontsize=6, ncols=2)
        self.title = ax.set_title("", fontsize=8)
        self.cost = f"C = {episode.funnel_cost:.2f}" + (
            f", c({rollout}) = {episode.rollout_cost(rollout):.2f}" if rollout else ""
        )

    def draw(self, t: float) -> list:
        """The scene at time ``t`` [s] (clipped to the episode); returns the moved artists."""
        t = float(np.clip(t, 0.0, self.times[-1]))
        s = self.states[min(int(np.searchsorted(self.times, t)), len(self.times) - 1)]
        xy = self.batch.vehicle_xy(t)[self.episode.environment]
        for rect, p in zip(self.traffic, xy, strict=True):
            rect.set_xy(p - self.half)
        self.ego.set_xy(footprint_corners(s[:2], s[2], self.config))
        self.ax.set_xlim(s[0] - BEHIND, s[0] + AHEAD)
        self.title.set_text(f"seed {self.episode.seed}, t = {t:4.1f} s, {self.cost}")
        return [*self.traffic, self.ego, self.title]


def write_highway_gif(
    path: str | Path,
    episode: Episode,
    batch: HighwayBatch,
    *,
    rollout: str | None = None,
    fps: float = 5.0,
    every: int = 4,
    dpi: int = 72,
) -> dict:
    """Writes the GIF of ``episode`` (:class:`HighwayFrames`) to ``path``, one frame per
    ``1 / fps`` s of the episode. Returns ``{"frames": n, "bytes": size}``."""
    fig = Figure(figsize=(6.4, 2.4), layout="constrained")
    FigureCanvasAgg(fig)
    frames = HighwayFrames(fig.add_subplot(), episode, batch, rollout=rollout, every=every)
    frame_times = np.arange(0.0, frames.times[-1] + 1e-9, 1.0 / fps)
    movie = animation.FuncAnimation(
        fig, lambda f: frames.draw(frame_times[f]), frames=len(frame_times), blit=False
    )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    movie.save(path, writer=animation.PillowWriter(fps=fps), dpi=dpi)
    return {"frames": len(frame_times), "bytes": path.stat().st_size}
