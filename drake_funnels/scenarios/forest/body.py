"""The drone's collision body: a disc fixed to the body, and how far it reaches when it tilts.

The disc (the base code's URDF) has radius R (``ForestConfig.body_radius``, 0.3 m) and half
height h (``body_half_height``, 0.05 m) about the drone's centre, its axis the body z axis. Let
``alpha`` be the *tilt*, the angle between the body z axis and the world z axis; for roll phi
and pitch theta (Drake's roll-pitch-yaw, any yaw) ``cos alpha = cos phi cos theta``. Exactly,
over the disc's points:

- the largest horizontal distance from the centre is ``R cos alpha + h sin alpha`` while
  ``tan alpha <= h / R`` and ``sqrt(R^2 + h^2)`` beyond (:func:`horizontal_reach`; R at level
  flight, at most 0.304 m);
- the largest height above (or depth below) the centre is ``R sin alpha + h cos alpha``
  (:func:`vertical_reach`), for tilts up to ``atan(R / h)`` (80 degrees).

Both grow with the tilt on ``[0, atan(R / h)]``, so the reach at an upper bound of the tilt
bounds the reach at every tilt below it (:func:`tilt_bound` turns roll and pitch intervals into
such a bound). A vertical cylinder of radius r with axis at distance d from the drone's centre
meets the disc only if ``d < r + horizontal_reach``: the collision tests use the horizontal
reach in every direction, which is exact as a maximum over directions and an
over-approximation in the others (the disc's projection is an ellipse of semi-axes R and
``R cos alpha`` widened by ``h sin alpha``).
"""

from __future__ import annotations

import numpy as np


def max_tilt(radius: float, half_height: float) -> float:
    """``atan(R / h)`` [rad]: the reach formulas hold (and grow) for tilts up to this."""
    return float(np.arctan2(radius, half_height))


def horizontal_reach(tilt, radius: float, half_height: float) -> np.ndarray:
    """Largest horizontal distance [m] from the centre to a point of the disc tilted by
    ``tilt`` [rad] (module docstring)."""
    a = np.abs(np.asarray(tilt, dtype=float))
    _check_tilt(a, radius, half_height)
    flat = radius * np.cos(a) + half_height * np.sin(a)
    return np.where(np.tan(a) <= half_height / radius, flat, np.hypot(radius, half_height))


def vertical_reach(tilt, radius: float, half_height: float) -> np.ndarray:
    """Largest height [m] of a point of the disc above its centre (the same below) at tilt
    ``tilt`` [rad]."""
    a = np.abs(np.asarray(tilt, dtype=float))
    _check_tilt(a, radius, half_height)
    return radius * np.sin(a) + half_height * np.cos(a)


def tilt_bound(roll_lo, roll_hi, pitch_lo, pitch_hi) -> np.ndarray:
    """An upper bound [rad] of the tilt over every roll in [roll_lo, roll_hi] and pitch in
    [pitch_lo, pitch_hi] [rad] (both within +-pi/2): ``acos(cos|phi|max cos|theta|max)``,
    rounded up by 1e-12 rad."""
    roll = np.maximum(np.abs(np.asarray(roll_lo, float)), np.abs(np.asarray(roll_hi, float)))
    pitch = np.maximum(np.abs(np.asarray(pitch_lo, float)), np.abs(np.asarray(pitch_hi, float)))
    if np.any(roll >= 0.5 * np.pi) or np.any(pitch >= 0.5 * np.pi):
        raise ValueError("roll and pitch must stay within +-pi/2 for the tilt bound")
    cos_tilt = np.cos(roll) * np.cos(pitch)
    return np.arccos(np.clip(cos_tilt, -1.0, 1.0)) + 1e-12


def tilt(roll, pitch) -> np.ndarray:
    """The tilt [rad] of the body z axis at roll ``roll`` and pitch ``pitch`` [rad]."""
    return np.arccos(np.clip(np.cos(roll) * np.cos(pitch), -1.0, 1.0))


def _check_tilt(a: np.ndarray, radius: float, half_height: float) -> None:
    if not np.all(np.isfinite(a)):
        raise ValueError("tilt must be finite")
    limit = max_tilt(radius, half_height)
    if np.any(a > limit):
        raise ValueError(
            f"tilt {float(a.max())!r} rad exceeds atan(R / h) = {limit!r} rad, beyond which the "
            "disc's reach formulas do not hold"
        )
