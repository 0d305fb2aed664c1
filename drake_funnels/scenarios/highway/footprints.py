"""Footprint boxes of funnels on the highway: a funnel's interval boxes grown by the car's
footprint over their heading range, what the funnel-sequence cost tests against the traffic
(``costs``).

Geometry (road frame of ``traffic``, m, rad): the car is a ``vehicle_length x vehicle_width``
rectangle centred on its (x, y) with heading theta; over a heading range its axis-aligned
extent is at most :func:`footprint_half_extents`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drake_funnels.planning.broad_phase import group_bounds, group_boxes
from drake_funnels.scenarios.highway.traffic import HighwayScenarioConfig

#: Outward padding [m] of every funnel footprint box: covers floating-point rounding in the
#: heading-extent evaluation, so a rollout inside the funnel never fails where it does not.
GEOMETRY_PAD = 1e-9


def footprint_half_extents(theta_lo, theta_hi, length: float, width: float):
    """Largest axis-aligned half extents (along x, along y) [m] of a ``length x width``
    rectangle over all headings in [theta_lo, theta_hi] [rad] (arrays broadcast).

    ``e_x(th) = (L/2)|cos th| + (W/2)|sin th|`` and ``e_y(th) = e_x(th - pi/2)``; their only
    interior maxima (the half diagonal) are at ``+-atan2(W, L) + k pi`` (resp. shifted by
    pi/2), kinks are minima, so the maximum is the half diagonal when such a point lies in the
    range, else the larger endpoint value.
    """
    lo = np.asarray(theta_lo, dtype=float)
    hi = np.asarray(theta_hi, dtype=float)
    a, b = 0.5 * length, 0.5 * width
    diag = np.hypot(a, b)
    phi = np.arctan2(b, a)

    def peak_inside(offset):
        hit = np.zeros(np.broadcast(lo, hi).shape, dtype=bool)
        for c in (phi + offset, -phi + offset):
            k = np.ceil((lo - c) / np.pi)
            hit |= c + k * np.pi <= hi
        return hit

    def along(th, first, second):  # first * |cos th| + second * |sin th|
        return first * np.abs(np.cos(th)) + second * np.abs(np.sin(th))

    e_x = np.where(peak_inside(0.0), diag, np.maximum(along(lo, a, b), along(hi, a, b)))
    e_y = np.where(peak_inside(0.5 * np.pi), diag, np.maximum(along(lo, b, a), along(hi, b, a)))
    return e_x, e_y


def interval_footprints(lo, hi, config: HighwayScenarioConfig, pad: float = GEOMETRY_PAD):
    """(x_lo, x_hi, y_lo, y_hi), each ``lo.shape[:-1]``: the (x, y) boxes of interval boxes
    ``lo``, ``hi`` (..., >= 3; states x, y, theta, ...) grown by the footprint's half extents
    over their heading ranges and padded by ``pad`` [m]."""
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    e_x, e_y = footprint_half_extents(
        lo[..., 2], hi[..., 2], config.vehicle_length, config.vehicle_width
    )
    return (
        lo[..., 0] - e_x - pad,
        hi[..., 0] + e_x + pad,
        lo[..., 1] - e_y - pad,
        hi[..., 1] + e_y + pad,
    )


def _interval_product(a_lo, a_hi, b_lo, b_hi):
    """The interval [a] * [b] (arrays broadcast)."""
    products = np.stack([a_lo * b_lo, a_lo * b_hi, a_hi * b_lo, a_hi * b_hi])
    return products.min(axis=0), products.max(axis=0)


def ego_axes_separated(
    pose_lo, pose_hi, box_lo, box_hi, length, width, step_turn, pieces=1, pad=0.0
) -> np.ndarray:
    """Whether an axis-aligned box is apart, along the car's own axes, from every footprint a
    rollout step inside a box of poses can draw.

    ``pose_lo``, ``pose_hi`` (..., 3): a box of poses (x, y, theta) [m, m, rad]; ``box_lo``,
    ``box_hi`` (..., 2): the other box's (x, y) corners [m]; ``length x width``: the car's
    footprint [m]; ``step_turn``: the largest heading change of a rollout step [rad]. The
    heading range is split into ``pieces``; True where, on every piece and for every heading
    theta in it, the projections on ``(cos theta, sin theta)`` or on ``(-sin theta, cos
    theta)`` of the other box and of every footprint centred in the position box, its half
    extents grown to ``L/2 + (W/2) sin(step_turn)`` and ``W/2 + (L/2) sin(step_turn)``, are
    disjoint (bounded over the piece by interval arithmetic, rounded outward; ``pad`` [m]
    grows the half extents).

    Then no footprint of a pose in the box meets the other box (each is apart from it along
    one of its own axes), and the rollout test's own-axes check (``costs.step_hits``: the same
    grown half extents on the axes of a step's samples, the step turning at most
    ``step_turn``) fails for every step whose two samples lie in the pose box. Headings
    beyond +-pi/2 are never separated (False)."""
    p_lo, p_hi = np.asarray(pose_lo, dtype=float), np.asarray(pose_hi, dtype=float)
    b_lo, b_hi = np.asarray(box_lo, dtype=float), np.asarray(box_hi, dtype=float)
    if not (isinstance(pieces, int | np.integer) and pieces >= 1):
        raise ValueError(f"pieces must be an integer >= 1, got {pieces!r}")
    if not 0 <= step_turn < 0.5 * np.pi:
        raise ValueError(f"step_turn must lie in [0, pi/2), got {step_turn!r}")
    th_lo, th_hi = p_lo[..., 2], p_hi[..., 2]
    grow = np.sin(step_turn) + 1e-12
    a, b = 0.5 * length, 0.5 * width
    centre = 0.5 * (b_lo + b_hi)
    hx, hy = 0.5 * (b_hi[..., 0] - b_lo[..., 0]), 0.5 * (b_hi[..., 1] - b_lo[..., 1])
    dx = (p_lo[..., 0] - centre[..., 0], p_hi[..., 0] - centre[..., 0])
    dy = (p_lo[..., 1] - centre[..., 1], p_hi[..., 1] - centre[..., 1])
    separated = (th_lo >= -0.5 * np.pi) & (th_hi <= 0.5 * np.pi)
    for k in range(pieces):
        # piece k of the heading range, its ends rounded outward
        lo = np.nextafter(th_lo + (th_hi - th_lo) * (k / pieces), -np.inf)
        hi = np.nextafter(th_lo + (th_hi - th_lo) * ((k + 1) / pieces), np.inf)
        separated &= _separated_on_piece(lo, hi, dx, dy, hx, hy, a, b, grow, pad)
    return separated


def _separated_on_piece(th_lo, th_hi, dx, dy, hx, hy, a, b, grow, pad) -> np.ndarray:
    """:func:`ego_axes_separated` on one heading piece [th_lo, th_hi] within +-pi/2; ``dx``,
    ``dy``: (lo, hi) of the position box minus the other box's centre."""
    eps = 1e-12  # outward rounding of the trigonometric bounds
    th_lo, th_hi = np.maximum(th_lo, -0.5 * np.pi), np.minimum(th_hi, 0.5 * np.pi)
    c_a, c_b = np.cos(th_lo), np.cos(th_hi)
    cos_lo = np.minimum(c_a, c_b) - eps
    cos_hi = np.where((th_lo <= 0) & (th_hi >= 0), 1.0, np.maximum(c_a, c_b)) + eps
    sin_lo, sin_hi = np.sin(th_lo) - eps, np.sin(th_hi) + eps  # increasing on [-pi/2, pi/2]
    sin_mag = np.maximum(np.abs(sin_lo), np.abs(sin_hi))
    separated = np.zeros(np.broadcast(th_lo, hx).shape, dtype=bool)
    for (u_lo, u_hi), (v_lo, v_hi), half, radius in (
        ((cos_lo, cos_hi), (sin_lo, sin_hi), a + b * grow + pad, hx * cos_hi + hy * sin_mag),
        ((-sin_hi, -sin_lo), (cos_lo, cos_hi), b + a * grow + pad, hx * sin_mag + hy * cos_hi),
    ):
        x_lo, x_hi = _interval_product(*dx, u_lo, u_hi)
        y_lo, y_hi = _interval_product(*dy, v_lo, v_hi)
        reach = half + radius
        separated |= (x_hi + y_hi + reach < 0) | (x_lo + y_lo - reach > 0)
    return separated


@dataclass(frozen=True, eq=False)
class FunnelFootprints:
    """Footprint boxes of a funnel library, local frame (add the anchor's x, y).

    Attributes:
        names: primitives, in decision-index order.
        times: (I+1,) the funnels' shared time grid [s].
        x_lo, x_hi, y_lo, y_hi: (J, I) per interval, the funnel box grown by the footprint's
            half extents over its heading range, padded by ``GEOMETRY_PAD``.
        bounds: (G+1,) interval indices where the groups start (and the last one ends).
        gx_lo, gx_hi, gy_lo, gy_hi: (J, G) hulls of the interval boxes of each group.
        pose_lo, pose_hi: (J, I, 3) the funnels' own (x, y, theta) interval boxes (for
            :func:`ego_axes_separated`).
        config: the scenario the footprints are for (the car's size, its own-axes test).
    """

    names: tuple[str, ...]
    times: np.ndarray
    x_lo: np.ndarray
    x_hi: np.ndarray
    y_lo: np.ndarray
    y_hi: np.ndarray
    bounds: np.ndarray
    gx_lo: np.ndarray
    gx_hi: np.ndarray
    gy_lo: np.ndarray
    gy_hi: np.ndarray
    pose_lo: np.ndarray
    pose_hi: np.ndarray
    config: HighwayScenarioConfig

    @classmethod
    def from_library(
        cls,
        funnels,
        names,
        config: HighwayScenarioConfig,
        group_size: int = 32,
        pad: float = GEOMETRY_PAD,
    ) -> FunnelFootprints:
        """From ``funnels[name]`` (``Funnel`` with states (x, y, theta, ...)) for each name."""
        if not (isinstance(group_size, int) and group_size >= 1):
            raise ValueError(f"group_size must be an integer >= 1, got {group_size!r}")
        fs = [funnels[name] for name in names]
        times = np.asarray(fs[0].times, dtype=float)
        for name, f in zip(names, fs, strict=True):
            if f.num_states < 3:
                raise ValueError(f"funnel {name!r} has {f.num_states} states, need (x, y, theta)")
            if f.times.shape != times.shape or np.any(f.times != times):
                raise ValueError(
                    f"funnel {name!r} has another time grid than {names[0]!r}: the funnel "
                    "cost needs one grid for the whole library"
                )
            if abs(f.duration - config.primitive_duration) > 1e-12:
                raise ValueError(
                    f"funnel {name!r} lasts {f.duration!r} s, the scenario's primitives "
                    f"{config.primitive_duration!r} s"
                )
            for what, arr in (("interval_lo", f.interval_lo), ("interval_hi", f.interval_hi)):
                if not np.all(np.isfinite(arr[:, :3])):
                    raise ValueError(f"funnel {name!r} {what} is not finite")
        lo = np.stack([f.interval_lo[:, :3] for f in fs])  # (J, I, 3)
        hi = np.stack([f.interval_hi[:, :3] for f in fs])
        x_lo, x_hi, y_lo, y_hi = interval_footprints(lo, hi, config, pad)
        bounds = group_bounds(lo.shape[1], group_size)
        gx_lo, gx_hi, gy_lo, gy_hi = group_boxes(x_lo, x_hi, y_lo, y_hi, bounds)
        return cls(
            names=tuple(names),
            times=times,
            x_lo=x_lo,
            x_hi=x_hi,
            y_lo=y_lo,
            y_hi=y_hi,
            bounds=bounds,
            gx_lo=gx_lo,
            gx_hi=gx_hi,
            gy_lo=gy_lo,
            gy_hi=gy_hi,
            pose_lo=lo,
            pose_hi=hi,
            config=config,
        )
