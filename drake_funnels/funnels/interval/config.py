"""Settings, errors and the soundness statement of the interval method."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drake_funnels.funnels.error_dynamics.base import SaturationError

__all__ = [
    "SOUNDNESS",
    "UNIT_ROUNDOFF",
    "FunnelBlowUpError",
    "IntervalFunnelConfig",
    "SaturationError",
]

SOUNDNESS = (
    "interval (rigorous): validated conservative linearisation with zonotopes; the reference "
    "is enclosed over each step; Lagrange remainder, exponential truncation and matrix "
    "rounding bounded; IEEE outward rounding for + - * / sqrt and a 4-ulp inflation for libm "
    "transcendental functions; min/max branches proved inactive. Encloses every solution of "
    "the Diagram's symbolic ODE for every disturbance in the box over every whole time step."
)

#: Unit round-off of IEEE-754 double precision (half the machine epsilon).
UNIT_ROUNDOFF = np.finfo(float).eps / 2


class FunnelBlowUpError(RuntimeError):
    """The a-priori enclosure could not be validated: the reachable set grows too fast."""


@dataclass(frozen=True)
class IntervalFunnelConfig:
    """Settings of the interval method.

    Attributes:
        step: time step h [s] (dyadic by default, so grid times are exact).
        taylor_order: order of the truncated exponential series (remainder bounded).
        max_passes: tube-refinement passes before giving up.
        tube_margin: relative growth of a tube around the Picard box it must hold.
        prediction_passes: vectorised passes that predict the tubes before the rigorous pass
            (0: grow every tube step by step, slower, same guarantee).
        lookahead: when growing tubes step by step, how many steps' tubes are guessed (the
            last box extrapolated by its last change) and evaluated at once; a step whose
            guess falls short is grown around its Picard box, and the rest of its window by
            the same amounts, all re-evaluated in one call (same guarantee, fewer
            evaluations; the drone's counts: docs/performance.md).
        time_varying: linearise ``A + (t - t_mid) A1`` over each step instead of the frozen
            ``A`` at its midpoint (``A1`` the Jacobian's change along the reference), so that
            the reference's first-order variation over a step, whose effect integrates to
            nearly zero, no longer enters the remainder box. Needs error dynamics whose
            remainder model is made in time (``ErrorDynamics.remainder_in_time``, the
            drone's); None: wherever the error dynamics allow it.
        remainder_lookahead: where the remainder model can bound several steps at once
            (its ``steps``, the drone's), bound this many steps in one vectorised call, each
            over its set's box predicted from the first step's (grown by
            ``remainder.REMAINDER_MARGIN``) in the first step's shape coordinates; a step
            whose set falls outside its prediction starts a new batch (same guarantee; 1: one
            step at a time, the default).
        input_pieces: the disturbance and the remainder over a step enter the next error
            set as generators of this many equal pieces of the step (``linear.input_maps``),
            each with its own ``e^{A (h - s)}``; the box for that map's variation within a
            piece halves with each doubling, the generators grow by ``d + n`` per piece and
            step. 1 is the default: on the drone, 2 pieces narrow the outlet by 1 % for 11 %
            more time (docs/results.md, 'What limits the drone').
    """

    step: float = 1.0 / 256.0
    taylor_order: int = 10
    max_passes: int = 40
    tube_margin: float = 0.05
    prediction_passes: int = 3
    lookahead: int = 8
    time_varying: bool | None = None
    remainder_lookahead: int = 1
    input_pieces: int = 1

    def __post_init__(self):
        if not (np.isfinite(self.step) and self.step > 0):
            raise ValueError(f"IntervalFunnelConfig.step must be positive, got {self.step!r}")
        if not (np.isfinite(self.tube_margin) and self.tube_margin > 0):
            raise ValueError(
                f"IntervalFunnelConfig.tube_margin must be positive, got {self.tube_margin!r}"
            )
        for name, least in (("taylor_order", 2), ("max_passes", 1), ("prediction_passes", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not (
                isinstance(value, int | np.integer) and value >= least
            ):
                raise ValueError(f"{name} must be an integer >= {least}, got {value!r}")
        lookahead = self.lookahead
        if isinstance(lookahead, bool) or not (
            isinstance(lookahead, int | np.integer) and lookahead >= 1
        ):
            raise ValueError(f"lookahead must be an integer >= 1, got {self.lookahead!r}")
        value = self.remainder_lookahead
        if isinstance(value, bool) or not (isinstance(value, int | np.integer) and value >= 1):
            raise ValueError(f"remainder_lookahead must be an integer >= 1, got {value!r}")
        value = self.input_pieces
        if isinstance(value, bool) or not (isinstance(value, int | np.integer) and value >= 1):
            raise ValueError(f"input_pieces must be an integer >= 1, got {value!r}")
        if self.time_varying not in (None, True, False):
            raise ValueError(f"time_varying must be True, False or None, got {self.time_varying!r}")
