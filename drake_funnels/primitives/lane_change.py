"""Lane-change primitives for the car: quintic-smoothstep paths recovered by flatness.

The flat outputs are the centre position ``p(t) = (x(t), y(t))`` in the primitive-local frame:

    x(t) = forward_speed * t,    y(t) = lateral_offset * s(t / duration),
    s(u) = 10 u^3 - 15 u^4 + 6 u^5   (quintic smoothstep: s, s', s'' vanish at u = 0 and 1),

so every primitive starts at the origin and ends at ``(forward_speed * duration,
lateral_offset)`` with zero heading and zero curvature, and chained primitives join with
continuous state and feed-forward input. The forward velocity component is constant (the
paper's setting); the speed along the path is ``|p'|``. States ``(x, y, theta)`` and inputs
``(v, zeta)`` follow from flatness:

    theta = atan2(y', x'),  v = |p'|,  zeta = atan(L kappa),  kappa = (x' y'' - y' x'') / v^3.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.polynomial import Polynomial
from pydrake.trajectories import PiecewisePolynomial

from drake_funnels.checks import check_int, check_positive, check_real_values
from drake_funnels.primitives.base import MotionPrimitive, PrimitiveLibrary

LANE_WIDTH = 4.0  # [m], highway-env's StraightLane.DEFAULT_WIDTH


@dataclass(frozen=True)
class LaneChangeConfig:
    """Shape of the car's primitive library.

    Attributes:
        duration: duration of every primitive [s].
        forward_speed: constant forward velocity component [m/s] (the paper's 10 m/s).
        lateral_offsets: name -> lateral end offset [m] (+y is left).
        samples: knots used to store the nominal state/input trajectories (cubic splines with
            continuous second derivatives; the reference itself is the exact polynomial).
    """

    duration: float = 2.0
    forward_speed: float = 10.0
    lateral_offsets: tuple[tuple[str, float], ...] = (
        ("left", LANE_WIDTH),
        ("keep", 0.0),
        ("right", -LANE_WIDTH),
    )
    samples: int = 401

    def __post_init__(self):
        for name in ("duration", "forward_speed"):
            check_positive(f"LaneChangeConfig.{name}", getattr(self, name))
        check_int("LaneChangeConfig.samples", self.samples, 4)
        offsets = self.lateral_offsets
        pairs = isinstance(offsets, tuple | list) and all(
            isinstance(o, tuple | list) and len(o) == 2 and isinstance(o[0], str) and o[0]
            for o in offsets
        )
        if not (pairs and offsets):
            raise ValueError(
                "LaneChangeConfig.lateral_offsets must be a non-empty tuple of (name, offset) "
                f"pairs with non-empty string names, got {offsets!r}"
            )
        names = [name for name, _ in offsets]
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ValueError(f"LaneChangeConfig.lateral_offsets has duplicate names {dup}")
        values = [v for _, v in offsets]
        labels = [repr(n) for n in names]
        check_real_values("LaneChangeConfig.lateral_offsets", values, labels, " [m]")


def _smoothstep_polynomial(duration: float, offset: float) -> np.ndarray:
    """Coefficients (ascending powers of t) of offset * s(t / duration)."""
    coeffs = np.zeros(6)
    coeffs[3], coeffs[4], coeffs[5] = 10.0, -15.0, 6.0
    return offset * coeffs / duration ** np.arange(6)


def lane_change_primitive(
    name: str, lateral_offset: float, config: LaneChangeConfig, wheelbase: float
) -> MotionPrimitive:
    """One primitive from (0, 0) to (forward_speed * duration, lateral_offset)."""
    T, vx = config.duration, config.forward_speed
    y_coeffs = _smoothstep_polynomial(T, lateral_offset)
    x_poly = Polynomial([0.0, vx])
    y_poly = Polynomial(list(y_coeffs))
    reference = PiecewisePolynomial([np.array([[x_poly], [y_poly]])], [0.0, T])

    t = np.linspace(0.0, T, config.samples)
    dy = np.polynomial.polynomial.polyval(t, np.polynomial.polynomial.polyder(y_coeffs))
    ddy = np.polynomial.polynomial.polyval(t, np.polynomial.polynomial.polyder(y_coeffs, 2))
    y = np.polynomial.polynomial.polyval(t, y_coeffs)
    speed = np.hypot(vx, dy)
    theta = np.arctan2(dy, vx)
    curvature = vx * ddy / speed**3
    zeta = np.arctan(wheelbase * curvature)
    states = np.vstack([vx * t, y, theta])
    inputs = np.vstack([speed, zeta])
    state_traj = PiecewisePolynomial.CubicWithContinuousSecondDerivatives(t, states, True)
    input_traj = PiecewisePolynomial.CubicWithContinuousSecondDerivatives(t, inputs, True)
    return MotionPrimitive(
        name=name,
        duration=T,
        state_trajectory=state_traj,
        input_trajectory=input_traj,
        reference_trajectory=reference,
        reference_derivative_order=2,
        end_displacement=np.array([vx * T, lateral_offset, 0.0]),
    )


def lane_change_library(
    config: LaneChangeConfig | None = None, wheelbase: float = 5.0
) -> PrimitiveLibrary:
    """The car's library: left, keep and right lane changes of one lane each (by default)."""
    config = config if config is not None else LaneChangeConfig()
    return PrimitiveLibrary(
        [lane_change_primitive(n, dy, config, wheelbase) for n, dy in config.lateral_offsets]
    )
