"""What a verification found: its worst rollouts (``WorstCase``, with the Simulator reruns'
verdict) and the whole report (``VerificationReport``)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from drake_funnels.rollouts.disturbances import PiecewiseConstantDisturbance

#: Agreement the twin must reach with the fixed-step Simulator (same scheme and step).
FIXED_STEP_AGREEMENT = 1e-9
#: Agreement with Drake's error-controlled RK3 (ERROR_CONTROLLED: accuracy 1e-6, max step
#: 0.01 s, each disturbance segment integrated on its own): the car's reruns agree to 2.4e-7,
#: the drone's to 1.7e-5 (tests/test_car_closed_loop.py, tools/drone_funnels.py); 1e-4 leaves
#: a factor of 6 over the drone's (docs/soundness.md, 'The twin's step').
ERROR_CONTROLLED_AGREEMENT = 1e-4


@dataclass
class WorstCase:
    """One rollout with a small margin, and what Simulator said about it.

    Attributes:
        family: disturbance family that produced it.
        margin: smallest margin over the rollout (any dimension) [m or rad].
        dimension: state dimension of that margin.
        time: when it happened [s].
        initial_state: (n,) primitive-local frame.
        breaks, values: the disturbance, zero-order hold: ``values[s]`` (d,) on
            ``[breaks[s], breaks[s+1])``.
        simulator_margin, simulator_difference: fixed-step Simulator margin and its largest
            |Simulator - twin| state difference (None until confirmed).
        error_controlled_margin, error_controlled_difference: the same with Drake's
            error-controlled RK3.
    """

    family: str
    margin: float
    dimension: int
    time: float
    initial_state: np.ndarray
    breaks: np.ndarray
    values: np.ndarray
    simulator_margin: float | None = None
    simulator_difference: float | None = None
    error_controlled_margin: float | None = None
    error_controlled_difference: float | None = None
    key: tuple = field(default=(), repr=False)

    def signal(self) -> PiecewiseConstantDisturbance:
        return PiecewiseConstantDisturbance(self.breaks, self.values[None])

    @property
    def agrees(self) -> bool:
        """Simulator reproduces the twin: same sign of margin (fixed step), within the stated
        accuracies, and the error-controlled run stays inside up to its accuracy when the twin
        does."""
        if self.simulator_difference is None or self.error_controlled_difference is None:
            return False
        ok = self.simulator_difference <= FIXED_STEP_AGREEMENT
        ok &= self.error_controlled_difference <= ERROR_CONTROLLED_AGREEMENT
        ok &= (self.simulator_margin >= 0) == (self.margin >= 0)
        if self.margin >= 0:
            ok &= self.error_controlled_margin >= -ERROR_CONTROLLED_AGREEMENT
        return bool(ok)


@dataclass
class VerificationReport:
    """What ``verify_funnel`` found.

    Attributes:
        primitive: primitive name.
        rollouts, escapes: per family, number of rollouts and of rollouts leaving the funnel.
        smallest_margin: (n,) smallest margin per state dimension over all rollouts [m, rad].
        smallest_margin_by_family: the same per family.
        deviation_bound: (n,) the funnel's largest deviation from the nominal,
            ``funnel.deviation_bounds().max(axis=0)``.
        widest_deviation: (n,) largest deviation any rollout reached, measured like
            ``deviation_bounds`` (per interval, the smaller over its two ends of the largest
            |x - nominal(end)| over the samples in it; max over intervals).
        interval_deviation: (K, n) the same per funnel interval (before the max).
        pointwise_deviation: (n,) largest |x(t) - primitive.nominal_state(t)| reached.
        tightness: deviation_bound / widest_deviation: >= 1 unless a state escaped (1 means
            the funnel is as small as what was reached). A whole-funnel ratio: where the
            widest deviation is the inlet's (t = 0), it says nothing about the growth after;
            see :attr:`tightness_over_time`.
        worst_cases: smallest-margin rollouts, rerun in Simulator.
        wall_time: seconds spent.
        interval_deviation_bound: (K, n) the funnel's deviation bound per interval,
            ``funnel.deviation_bounds()``.
    """

    primitive: str
    rollouts: dict[str, int]
    escapes: dict[str, int]
    smallest_margin: np.ndarray
    smallest_margin_by_family: dict[str, np.ndarray]
    deviation_bound: np.ndarray
    widest_deviation: np.ndarray
    interval_deviation: np.ndarray
    pointwise_deviation: np.ndarray
    tightness: np.ndarray
    worst_cases: list[WorstCase] = field(default_factory=list)
    wall_time: float = 0.0
    interval_deviation_bound: np.ndarray | None = None

    @property
    def tightness_over_time(self) -> np.ndarray:
        """(K, n): per funnel interval, the funnel's deviation bound over the widest deviation
        a rollout reached in that interval (inf where none deviated). The reach is sampled,
        so this bounds the funnel's true looseness at each time from above."""
        if self.interval_deviation_bound is None:
            raise ValueError("this report was made without the funnel's per-interval bounds")
        with np.errstate(divide="ignore", invalid="ignore"):
            return self.interval_deviation_bound / self.interval_deviation

    @property
    def worst_time_tightness(self) -> np.ndarray:
        """(n,): the largest :attr:`tightness_over_time` per dimension: the funnel is at most
        this many times the widest deviation reached, at every time."""
        return self.tightness_over_time.max(axis=0)

    @property
    def total_rollouts(self) -> int:
        return int(sum(self.rollouts.values()))

    @property
    def total_escapes(self) -> int:
        return int(sum(self.escapes.values()))

    @property
    def confirmed(self) -> bool:
        """Every worst case was rerun in Simulator and agrees with the twin."""
        return bool(self.worst_cases) and all(w.agrees for w in self.worst_cases)

    def summary(self) -> str:
        fmt = np.array2string
        lines = [
            f"funnel {self.primitive!r}: {self.total_rollouts} rollouts, "
            f"{self.total_escapes} escapes, {self.wall_time:.1f} s",
            "  by family: "
            + ", ".join(
                f"{k} {self.rollouts[k]} ({self.escapes[k]} esc, "
                f"min margin {self.smallest_margin_by_family[k].min():+.4f})"
                for k in self.rollouts
            ),
            f"  smallest margin per dim:   {fmt(self.smallest_margin, precision=4)}",
            f"  deviation bound per dim:   {fmt(self.deviation_bound, precision=4)}",
            f"  widest deviation reached:  {fmt(self.widest_deviation, precision=4)}",
            f"  tightness per dim:         {fmt(self.tightness, precision=3)}",
        ]
        if self.interval_deviation_bound is not None:
            lines.append(
                f"  at the worst time:         {fmt(self.worst_time_tightness, precision=3)}"
            )
        for w in self.worst_cases:
            sim = "not rerun"
            if w.simulator_margin is not None:
                sim = (
                    f"Simulator fixed-step {w.simulator_margin:+.4f} (|diff| "
                    f"{w.simulator_difference:.1e}), error-controlled "
                    f"{w.error_controlled_margin:+.4f} (|diff| {w.error_controlled_difference:.1e})"
                    f"{'' if w.agrees else '  DISAGREES'}"
                )
            lines.append(
                f"  worst {w.family:<16} margin {w.margin:+.4f} in dim {w.dimension} at "
                f"t={w.time:.4f} s; {sim}"
            )
        return "\n".join(lines)
