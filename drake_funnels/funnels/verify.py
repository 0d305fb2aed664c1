"""Containment verification: try hard to push a closed loop out of its funnel.

A funnel claims that every state reachable from its inlet under every admissible disturbance
lies in its interval boxes. ``verify_funnel`` attacks that claim on the batched twin with
initial states at the inlet's corners, face centres and interior, and with uniform-random,
bang-bang, constant-corner and *adversarial* disturbances. The adversarial search aims at one
funnel face (state dimension i, side +/-) and target time at a time. Targets: the time where
the face is farthest from the nominal (what tightness measures), the funnel's end (the outlet,
which composition relies on), then the times with the smallest slack that the linearisation
predicts. Each start is the bang-bang signal that is
worst for the closed loop linearised along the nominal (the sign of B' lambda with lambda the
adjoint of the state transition to the target time, and the inlet corner lambda(0) points to),
refined by batched greedy sign flips on the twin (every single flip of one disturbance
component on one switch period, and of each initial coordinate, evaluated in one twin call per
round) to minimise the face's margin in a window around the target.

Every twin sample (step 1/256 s by default) is checked against the interval box holding its
time (at a funnel grid time against both adjacent boxes). The margin of a state in dimension i
is ``min(x_i - lo_i, hi_i - x_i)`` in that dimension's unit (m or rad): negative means escape.
The worst cases are rerun on the real Drake Diagram with ``Simulator`` (fixed-step RK3 at the
twin's step, which must agree to 1e-9, and Drake's error-controlled RK3, which must agree to
``ERROR_CONTROLLED_AGREEMENT``, 1e-4).

Passing is evidence, not proof: the search samples signals on a switch grid and checks states
on the twin's step grid.
"""

from __future__ import annotations

import numbers
import time as _time
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from drake_funnels.checks import check_int, is_positive, is_real
from drake_funnels.funnels.funnel import Funnel
from drake_funnels.funnels.sets import Box, Ellipsoid, Parallelotope
from drake_funnels.primitives.base import MotionPrimitive
from drake_funnels.rollouts import disturbances
from drake_funnels.rollouts.disturbances import PiecewiseConstantDisturbance
from drake_funnels.rollouts.simulator import (
    ERROR_CONTROLLED,
    ClosedLoopSimulator,
    IntegratorSettings,
)
from drake_funnels.rollouts.twin import DEFAULT_STEP, simulate_batch
from drake_funnels.systems.symbolic_dynamics import ClosedLoopDynamics

FAMILIES = ("zero", "constant_corners", "uniform", "bang_bang", "adversarial")

#: Agreement the twin must reach with the fixed-step Simulator (same scheme and step).
FIXED_STEP_AGREEMENT = 1e-9
#: Agreement with Drake's error-controlled RK3 (ERROR_CONTROLLED: accuracy 1e-6, max step
#: 0.01 s, each disturbance segment integrated on its own): the car's reruns agree to 2.4e-7,
#: the drone's to 1.7e-5 (tests/test_car_closed_loop.py, tools/drone_funnels.py); 1e-4 leaves
#: a factor of 6 over the drone's (docs/soundness.md, 'The twin's step').
ERROR_CONTROLLED_AGREEMENT = 1e-4


@dataclass
class VerificationConfig:
    """Budget of one verification.

    Attributes:
        max_corners: largest number of inlet corners used as initial states (a random subset
            when the inlet has more: a 12-state inlet has 4096); None uses them all.
        num_random_initial: random interior initial states (box inlet), or boundary and
            interior samples each (ellipsoid inlet).
        num_uniform: uniform-random signals (re-drawn every ``switch_period``).
        num_bang_bang: bang-bang signals (box corners, random switching times on the
            ``switch_period`` grid, each component flipping with ``switch_probability``).
        switch_period: disturbance switch grid [s]; a multiple of ``step``.
        switch_probability: per-period flip probability of the bang-bang family.
        num_targets: adversarial target times per funnel face (0 turns the search off).
        target_separation: smallest gap between two target times of one face [s]; each start
            minimises its face's margin over a window this wide around its target.
        adversarial_rounds: greedy sign-flip rounds per start (each one twin call).
        num_confirm: worst rollouts (smallest margins) rerun in Simulator, besides the worst
            of each family.
        step: twin and fixed-step Simulator step [s].
        batch_size: largest twin batch.
        seed: random seed.
    """

    num_random_initial: int = 16
    max_corners: int | None = None
    num_uniform: int = 256
    num_bang_bang: int = 256
    switch_period: float = 1.0 / 32.0
    switch_probability: float = 0.2
    num_targets: int = 4
    target_separation: float = 0.1
    adversarial_rounds: int = 6
    num_confirm: int = 3
    step: float = DEFAULT_STEP
    batch_size: int = 4096
    seed: int = 0

    @classmethod
    def full(cls, seed: int = 0) -> VerificationConfig:
        """The paper-size budget (tens of thousands of rollouts per funnel)."""
        return cls(
            num_random_initial=64,
            num_uniform=4096,
            num_bang_bang=4096,
            num_targets=8,
            target_separation=0.05,
            adversarial_rounds=16,
            num_confirm=6,
            seed=seed,
        )

    def __post_init__(self):
        for name in ("step", "switch_period"):
            if not is_positive(getattr(self, name)):
                raise ValueError(
                    f"VerificationConfig.{name} must be positive and finite, got "
                    f"{getattr(self, name)!r}"
                )
        ratio = self.switch_period / self.step
        if not (self.step > 0 and ratio >= 1 and abs(ratio - round(ratio)) < 1e-9):
            raise ValueError(
                f"switch_period {self.switch_period} must be a positive multiple of the step "
                f"{self.step} (switches on the twin's step grid)"
            )
        for name in (
            "num_random_initial",
            "num_uniform",
            "num_bang_bang",
            "num_targets",
            "adversarial_rounds",
            "num_confirm",
            "seed",
        ):
            check_int(f"VerificationConfig.{name}", getattr(self, name), 0)
        check_int("VerificationConfig.batch_size", self.batch_size, 1)
        if self.max_corners is not None:
            check_int("VerificationConfig.max_corners", self.max_corners, 0)
        p = self.switch_probability
        if not (is_real(p) and 0.0 <= p <= 1.0):
            raise ValueError(f"VerificationConfig.switch_probability must lie in [0, 1], got {p!r}")
        sep = self.target_separation
        if not (is_real(sep) and np.isfinite(sep) and sep >= 0):
            raise ValueError(
                f"VerificationConfig.target_separation must be finite and >= 0, got {sep!r}"
            )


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


# -- initial states -------------------------------------------------------------------------
def initial_states(
    inlet: Box | Ellipsoid,
    num_random: int,
    rng: np.random.Generator,
    max_corners: int | None = None,
):
    """Initial states (M, n): box corners, face centres, centre and random interior points; or,
    for an ellipsoid, its centre, its axis ends, and random boundary and interior points.
    ``max_corners`` caps the corners of a box or parallelotope at a random subset."""
    check_int("num_random", num_random, 0)
    if max_corners is not None:
        check_int("max_corners", max_corners, 0)
    if isinstance(inlet, Box):
        c, h = inlet.center, inlet.half_width
        n = inlet.dim
        faces = np.concatenate([c + np.diag(h), c - np.diag(h)])
        interior = c + rng.uniform(-1.0, 1.0, (num_random, n)) * h
        corners = _subset(inlet.corners(), max_corners, rng)
        pts = np.concatenate([corners, faces, c[None], interior])
        return np.clip(pts, inlet.lo, inlet.hi)  # c +- h may round past the faces
    if isinstance(inlet, Ellipsoid):
        n = inlet.dim
        # (x - c)' S (x - c) = rho  for  x = c + sqrt(rho) L^-T u, |u| = 1, S = L L'.
        chol = np.linalg.cholesky(inlet.S)
        to_x = np.sqrt(inlet.rho) * np.linalg.inv(chol).T
        u = rng.standard_normal((2 * num_random, n))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        u[num_random:] *= rng.random((num_random, 1)) ** (1.0 / n)
        axes = np.concatenate([np.eye(n), -np.eye(n)])
        pts = np.concatenate([np.zeros((1, n)), axes, u]) @ to_x.T
        return inlet.center + pts * (1.0 - 1e-12)
    if isinstance(inlet, Parallelotope):
        # Sample the box in the coordinates y = M x, map back, pull in by a relative 1e-9
        # towards the centre so that rounding of the inverse cannot place a point outside.
        n = inlet.dim
        c, h = 0.5 * (inlet.lo + inlet.hi), 0.5 * (inlet.hi - inlet.lo)
        grids = np.meshgrid(*[[-1.0, 1.0]] * n, indexing="ij")
        corners = _subset(np.stack([g.ravel() for g in grids], axis=-1), max_corners, rng)
        ys = np.concatenate(
            [
                corners,
                np.eye(n),
                -np.eye(n),
                np.zeros((1, n)),
                rng.uniform(-1.0, 1.0, (num_random, n)),
            ]
        )
        Minv = np.linalg.inv(inlet.M)
        centre = Minv @ c
        pts = (c + ys * h) @ Minv.T
        pts = centre + (pts - centre) * (1.0 - 1e-9)
        if not np.all(inlet.contains(pts)):
            raise RuntimeError("sampled initial states fell outside the parallelotope inlet")
        return pts
    raise TypeError(f"unsupported inlet type {type(inlet).__name__}")


def _subset(corners: np.ndarray, max_corners: int | None, rng: np.random.Generator):
    if max_corners is None or len(corners) <= max_corners:
        return corners
    return corners[np.sort(rng.choice(len(corners), size=max_corners, replace=False))]


def _inlet_center(inlet: Box | Ellipsoid | Parallelotope) -> np.ndarray:
    if isinstance(inlet, Parallelotope):
        return np.linalg.solve(inlet.M, 0.5 * (inlet.lo + inlet.hi))
    return inlet.center.copy()


def _inlet_extreme(inlet: Box | Ellipsoid, direction: np.ndarray) -> np.ndarray:
    """The inlet point maximising direction' x (rows of direction (M, n)) -> (M, n)."""
    direction = np.atleast_2d(direction)
    if isinstance(inlet, Box):
        return np.where(direction >= 0, inlet.hi, inlet.lo)
    if isinstance(inlet, Parallelotope):
        Minv = np.linalg.inv(inlet.M)
        coef = direction @ Minv
        y = np.where(coef >= 0, inlet.hi, inlet.lo)
        centre = _inlet_center(inlet)
        return centre + (y @ Minv.T - centre) * (1.0 - 1e-9)
    s_inv = np.linalg.inv(inlet.S)
    v = direction @ s_inv
    norm = np.sqrt(np.maximum(np.einsum("mi,mi->m", v, direction), 1e-300))
    return inlet.center + np.sqrt(inlet.rho) * v / norm[:, None] * (1.0 - 1e-12)


def _inlet_support(inlet: Box | Ellipsoid, direction: np.ndarray) -> np.ndarray:
    """max over the inlet of direction' (x - centre), rows of direction (..., n)."""
    if isinstance(inlet, Box):
        return np.abs(direction) @ inlet.half_width
    if isinstance(inlet, Parallelotope):
        coef = direction @ np.linalg.inv(inlet.M)
        return np.abs(coef) @ (0.5 * (inlet.hi - inlet.lo))
    s_inv = np.linalg.inv(inlet.S)
    return np.sqrt(inlet.rho * np.einsum("...i,ij,...j->...", direction, s_inv, direction))


# -- statistics -----------------------------------------------------------------------------
class _Tally:
    """Accumulates containment statistics over twin batches and keeps the worst rollouts."""

    def __init__(self, funnel: Funnel, times: np.ndarray, nominal: np.ndarray, keep: int):
        self.lo, self.hi = funnel.bounding_box(times)
        self.times = times
        self.nominal = nominal
        self.n = funnel.num_states
        self.keep = keep
        # Sample j lies in interval k[j], and also in k[j] - 1 when on an inner grid time.
        self.k = funnel.interval_index(times)
        self.on_grid = np.isin(times, funnel.times[1:-1]) & (self.k > 0)
        self.ends = (funnel.nominal[self.k], funnel.nominal[self.k + 1])
        self.prev_left = funnel.nominal[np.maximum(self.k - 1, 0)]  # left end of interval k-1
        self.num_intervals = len(funnel.times) - 1
        self.reach_a = np.zeros((self.num_intervals, self.n))  # max |x - nominal(t_k)|
        self.reach_b = np.zeros((self.num_intervals, self.n))  # max |x - nominal(t_k+1)|
        self.rollouts = dict.fromkeys(FAMILIES, 0)
        self.escapes = dict.fromkeys(FAMILIES, 0)
        self.margin = {k: np.full(self.n, np.inf) for k in FAMILIES}
        self.pointwise = np.zeros(self.n)
        self.worst: list[WorstCase] = []
        self.worst_by_family: dict[str, WorstCase] = {}

    def widest_deviation(self) -> np.ndarray:
        """(n,) the largest deviation reached, measured like ``Funnel.deviation_bounds``: per
        interval the smaller of the largest |x - nominal| at either end, then the max over
        intervals. Never above the funnel's deviation bound unless a state escaped."""
        return self.interval_deviation().max(axis=0)

    def interval_deviation(self) -> np.ndarray:
        return np.minimum(self.reach_a, self.reach_b)

    def _add_reach(self, states: np.ndarray) -> None:
        a = np.abs(states - self.ends[0]).max(axis=0)  # (T+1, n)
        b = np.abs(states - self.ends[1]).max(axis=0)
        np.maximum.at(self.reach_a, self.k, a)
        np.maximum.at(self.reach_b, self.k, b)
        g = self.on_grid
        if np.any(g):  # on a grid time t_k the state also belongs to interval k - 1
            prev_a = np.abs(states[:, g] - self.prev_left[g]).max(axis=0)
            np.maximum.at(self.reach_a, self.k[g] - 1, prev_a)
            np.maximum.at(self.reach_b, self.k[g] - 1, a[g])

    def face_margins(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, T+1, n) margins to the upper and to the lower faces."""
        return self.hi - states, states - self.lo

    def add(self, family: str, x0, signal: PiecewiseConstantDisturbance, states) -> None:
        upper, lower = self.face_margins(states)
        margins = np.minimum(upper, lower)  # (N, T+1, n)
        per_dim = margins.min(axis=1)  # (N, n)
        per_roll = per_dim.min(axis=1)  # (N,)
        self.rollouts[family] += len(states)
        self.escapes[family] += int(np.count_nonzero(per_roll < 0))
        self.margin[family] = np.minimum(self.margin[family], per_dim.min(axis=0))
        dev = np.abs(states - self.nominal).max(axis=1).max(axis=0)
        self.pointwise = np.maximum(self.pointwise, dev)
        self._add_reach(states)
        # Candidates for the worst list: the smallest margins of this batch, one per face and
        # time (greedy search candidates differ by one sign and hit the same spot).
        order = np.argsort(per_roll)[: 4 * self.keep + 1]
        for rank, j in enumerate(order):
            flat = int(np.argmin(margins[j]))
            t_index, dim = divmod(flat, self.n)
            side = 1 if upper[j, t_index, dim] <= lower[j, t_index, dim] else -1
            key = (dim, side, t_index)
            family_worst = self.worst_by_family.get(family)
            better_family = rank == 0 and (
                family_worst is None or per_roll[j] < family_worst.margin
            )
            same = [w for w in self.worst if w.key == key]
            enters = len(self.worst) < self.keep or per_roll[j] < self.worst[-1].margin
            improves = not same or per_roll[j] < same[0].margin
            if not (better_family or (enters and improves)):
                continue
            values = signal.values[j if signal.num_rollouts > 1 else 0]
            case = WorstCase(
                family=family,
                margin=float(per_roll[j]),
                dimension=int(dim),
                time=float(self.times[t_index]),
                initial_state=np.array(x0[j]),
                breaks=signal.breaks.copy(),
                values=np.array(values),
                key=key,
            )
            if better_family:
                self.worst_by_family[family] = case
            if enters and improves:
                self.worst = [w for w in self.worst if w.key != key] + [case]
                self.worst.sort(key=lambda w: w.margin)
                del self.worst[self.keep :]

    def worst_cases(self) -> list[WorstCase]:
        cases = list(self.worst)
        for case in self.worst_by_family.values():
            if all(case is not c for c in cases):
                cases.append(case)
        return sorted(cases, key=lambda w: w.margin)


# -- the adversarial search -----------------------------------------------------------------
@dataclass
class _Linearisation:
    """The closed loop linearised along a nominal rollout, discretised on the twin's steps:
    dx_{k+1} = Phi_k dx_k + Gamma_k dw_k."""

    states: np.ndarray  # (T+1, n) nominal rollout (from the inlet centre, w = 0)
    phi: np.ndarray  # (T, n, n)
    gamma: np.ndarray  # (T, n, d)


def linearise(
    dynamics: ClosedLoopDynamics,
    primitive: MotionPrimitive,
    x0: np.ndarray,
    duration: float,
    step: float,
    eps: float = 1e-6,
) -> _Linearisation:
    """Central finite differences of the twin's vector field along the rollout from x0 with
    w = 0, at every step's start time; Phi = expm(A h), Gamma = h (I + A h/2 + A^2 h^2/6) B."""
    n, d = dynamics.num_states, dynamics.num_disturbances
    nominal = simulate_batch(
        dynamics,
        primitive.reference,
        x0[None],
        disturbances.zero(1, d, duration),
        duration,
        step=step,
    )
    xs = nominal.states[0]
    t = nominal.times[:-1]
    num = len(t)
    refs = primitive.reference(t) if dynamics.num_reference else None
    f = dynamics.numpy_function()

    def jac(perturb_x: bool, m: int) -> np.ndarray:
        e = eps * np.eye(m)
        pert = np.concatenate([e, -e])  # (2m, m)
        x = np.repeat(xs[:-1, None, :], 2 * m, axis=1)
        w = np.zeros((num, 2 * m, d))
        if perturb_x:
            x = x + pert[None]
        else:
            w = w + pert[None]
        r = None if refs is None else np.repeat(refs[:, None, :], 2 * m, axis=1)
        out = f(
            x.reshape(-1, n), w.reshape(-1, d), None if r is None else r.reshape(num * 2 * m, -1)
        )
        out = out.reshape(num, 2 * m, n)
        return np.transpose((out[:, :m] - out[:, m:]) / (2 * eps), (0, 2, 1))  # (T, n, m)

    a = jac(True, n)
    b = jac(False, d)
    ah = a * step
    phi = scipy.linalg.expm(ah)
    eye = np.eye(n)
    series = eye + ah / 2 + ah @ ah / 6
    gamma = step * series @ b
    return _Linearisation(states=xs, phi=phi, gamma=gamma)


def _sensitivities(lin: _Linearisation, targets: np.ndarray, steps_per_segment: int):
    """For every target step j: G (J, S, n, d) = d x_j / d w_s (w_s the disturbance held on
    switch segment s) and P (J, n, n) = d x_j / d x_0, of the discretised linearisation."""
    num, n, d = lin.gamma.shape
    num_seg = int(np.ceil(num / steps_per_segment))
    m = np.broadcast_to(np.eye(n), (len(targets), n, n)).copy()
    g = np.zeros((len(targets), num_seg, n, d))
    for k in range(num - 1, -1, -1):
        active = targets > k
        if not np.any(active):
            continue
        s = k // steps_per_segment
        g[active, s] += m[active] @ lin.gamma[k]
        m[active] = m[active] @ lin.phi[k]
    return g, m


def _pick_targets(
    margins: np.ndarray, times: np.ndarray, count: int, separation: float, chosen=()
) -> list[int]:
    """Indices of the ``count`` smallest margins at least ``separation`` apart in time,
    after the ones already ``chosen``."""
    chosen = [int(c) for c in chosen][:count]
    for j in np.argsort(margins):
        if len(chosen) >= count:
            break
        if all(abs(times[j] - times[c]) >= separation - 1e-12 for c in chosen):
            chosen.append(int(j))
    return chosen


def _adversarial(
    funnel: Funnel,
    primitive: MotionPrimitive,
    dynamics: ClosedLoopDynamics,
    bound: np.ndarray,
    config: VerificationConfig,
    tally: _Tally,
    simulate,
) -> None:
    """Linear adjoint starts per face and target time, then batched greedy sign flips."""
    if config.num_targets == 0:
        return
    step, duration = config.step, funnel.duration
    per_seg = int(round(config.switch_period / step))
    lin = linearise(dynamics, primitive, _inlet_center(funnel.inlet), duration, step)
    n = funnel.num_states
    targets = np.arange(1, len(lin.states))
    g, p0 = _sensitivities(lin, targets, per_seg)
    num_seg = g.shape[1]
    # Linear prediction of the largest excursion along +-e_i at each target.
    spread = np.einsum("jsid,d->ji", np.abs(g), bound) + _inlet_support(funnel.inlet, p0)
    centre = lin.states[targets]
    pred_margin_hi = tally.hi[targets] - (centre + spread)
    pred_margin_lo = (centre - spread) - tally.lo[targets]
    t_targets = tally.times[targets]

    # Targets per face: where the face is farthest from the nominal (what tightness measures),
    # the funnel's end (its outlet), then the smallest predicted slack relative to that distance.
    starts_x0, starts_signs, starts_face, starts_target = [], [], [], []
    for i in range(n):
        for side, pred in ((1.0, pred_margin_hi[:, i]), (-1.0, pred_margin_lo[:, i])):
            face = side * ((tally.hi if side > 0 else tally.lo)[targets, i] - centre[:, i])
            relative = pred / np.maximum(face, 1e-12)
            chosen = _pick_targets(
                relative,
                t_targets,
                config.num_targets,
                config.target_separation,
                chosen=list(dict.fromkeys([int(np.argmax(face)), len(targets) - 1])),
            )
            for j in chosen:
                lam_w = side * g[j, :, i, :]  # (S, d): worst sign = sign(B' lambda) per segment
                signs = np.where(lam_w >= 0, 1.0, -1.0)
                last = np.flatnonzero(np.any(lam_w != 0, axis=1))
                if len(last):  # after the target time keep pushing the same way
                    signs[last[-1] + 1 :] = signs[last[-1]]
                starts_signs.append(signs)
                starts_x0.append(_inlet_extreme(funnel.inlet, side * p0[j, i])[0])
                starts_face.append((i, side))
                starts_target.append(targets[j])
    x0 = np.array(starts_x0)
    signs = np.array(starts_signs)
    faces = starts_face
    num_starts = len(x0)
    is_box = isinstance(funnel.inlet, Box)
    current = np.full(num_starts, np.inf)
    active = np.ones(num_starts, dtype=bool)
    breaks = config.switch_period * np.arange(num_seg + 1)

    # Each start minimises its face's margin over a window around its target time.
    half = int(round(0.5 * config.target_separation / step))
    windows = [(max(j - half, 0), j + half + 1) for j in starts_target]
    # Only segments that can act before the window closes are worth flipping.
    live = [
        np.flatnonzero(breaks[:-1] < tally.times[min(b, len(tally.times)) - 1]) for _, b in windows
    ]

    def face_objective(states, owners):
        upper, lower = tally.face_margins(states)
        out = np.empty(len(states))
        for r, o in enumerate(owners):
            i, side = faces[o]
            a, b = windows[o]
            out[r] = (upper if side > 0 else lower)[r, a:b, i].min()
        return out

    for round_ in range(config.adversarial_rounds + 1):
        rows = np.flatnonzero(active)
        if len(rows) == 0:
            break
        cand_x0, cand_signs, owner = [], [], []
        for r in rows:
            if round_ == 0:
                rx0, rsg = x0[r][None], signs[r][None]
            else:
                d = signs.shape[2]
                which = (live[r][:, None] * d + np.arange(d)).ravel()  # flat (segment, comp)
                flips = np.repeat(signs[r][None], len(which), axis=0)
                flat = flips.reshape(len(flips), -1)
                flat[np.arange(len(flips)), which] *= -1
                rx0, rsg = np.repeat(x0[r][None], len(flips), axis=0), flips
                if is_box:  # move one initial coordinate to the opposite face of the inlet
                    mirrored = np.repeat(x0[r][None], n, axis=0)
                    idx = np.arange(n)
                    lo, hi = funnel.inlet.lo, funnel.inlet.hi
                    at_hi = np.abs(mirrored[idx, idx] - hi) < np.abs(mirrored[idx, idx] - lo)
                    mirrored[idx, idx] = np.where(at_hi, lo, hi)
                    rx0 = np.concatenate([rx0, mirrored])
                    rsg = np.concatenate([rsg, np.repeat(signs[r][None], n, axis=0)])
            cand_x0.append(rx0)
            cand_signs.append(rsg)
            owner.append(np.full(len(rx0), r))
        cx0 = np.concatenate(cand_x0)
        csg = np.concatenate(cand_signs)
        own = np.concatenate(owner)
        signal = PiecewiseConstantDisturbance(breaks, csg * bound)
        states = simulate(cx0, signal)
        tally.add("adversarial", cx0, signal, states)
        obj = face_objective(states, own)
        for r in rows:
            mine = np.flatnonzero(own == r)
            best = mine[np.argmin(obj[mine])]
            if obj[best] < current[r] - 1e-12:
                current[r] = obj[best]
                x0[r] = cx0[best]
                signs[r] = csg[best]
            elif round_ > 0:
                active[r] = False


# -- the verification -----------------------------------------------------------------------
def verify_funnel(
    funnel: Funnel,
    primitive: MotionPrimitive,
    dynamics: ClosedLoopDynamics,
    closed_loop_diagram,
    disturbance_bound,
    config: VerificationConfig | None = None,
) -> VerificationReport:
    """Searches for rollouts leaving ``funnel`` and reports margins, tightness and worst cases.

    Args:
        funnel: the funnel to attack (primitive-local frame).
        primitive: its primitive (reference and nominal).
        dynamics: the twin's dynamics, from ``car.closed_loop(primitive,
            reference_as_input=True)``.
        closed_loop_diagram: the Diagram with port "w" that Simulator reruns the worst cases
            on (``car.closed_loop(primitive)``; built into one Simulator, reused by later
            calls with the same Diagram), a ``ClosedLoopSimulator``, or None to skip the
            reruns.
        disturbance_bound: (d,) half widths of the admissible disturbance box.
    """
    config = config if config is not None else VerificationConfig()
    if not isinstance(config, VerificationConfig):
        raise TypeError(f"config must be a VerificationConfig, got {type(config).__name__}")
    if not isinstance(funnel, Funnel):
        raise TypeError(f"funnel must be a Funnel, got {type(funnel).__name__}")
    start = _time.perf_counter()
    bound = disturbances.check_bound(disturbance_bound)
    if len(bound) != dynamics.num_disturbances:
        raise ValueError(
            f"disturbance bound has {len(bound)} components, the closed loop has "
            f"{dynamics.num_disturbances}"
        )
    if funnel.num_states != dynamics.num_states:
        raise ValueError(
            f"funnel has {funnel.num_states} states, the closed loop {dynamics.num_states}"
        )
    if abs(funnel.duration - primitive.duration) > 1e-9:
        raise ValueError(
            f"funnel horizon {funnel.duration} s differs from the primitive's "
            f"{primitive.duration} s"
        )
    rng = np.random.default_rng(config.seed)
    duration, step = funnel.duration, config.step

    def simulate(x0, signal):
        out = []
        for lo in range(0, len(x0), config.batch_size):
            hi = min(lo + config.batch_size, len(x0))
            part = signal if signal.num_rollouts == 1 else signal.select(slice(lo, hi))
            out.append(
                simulate_batch(
                    dynamics, primitive.reference, x0[lo:hi], part, duration, step=step
                ).states
            )
        return np.concatenate(out)

    num_steps = int(round(duration / step))
    times = step * np.arange(num_steps + 1)
    tally = _Tally(funnel, times, primitive.nominal_state(times), keep=config.num_confirm)
    x_init = initial_states(funnel.inlet, config.num_random_initial, rng, config.max_corners)
    m = len(x_init)
    d = len(bound)

    still = disturbances.zero(1, d, duration)
    tally.add("zero", x_init, still, simulate(x_init, still))
    corners = disturbances.constant_corners(bound, duration)
    c = corners.num_rollouts
    signal = PiecewiseConstantDisturbance(corners.breaks, np.tile(corners.values, (m, 1, 1)))
    x_rep = np.repeat(x_init, c, axis=0)
    tally.add("constant_corners", x_rep, signal, simulate(x_rep, signal))
    period = config.switch_period
    for family, count in (("uniform", config.num_uniform), ("bang_bang", config.num_bang_bang)):
        if count == 0:
            continue
        x0 = x_init[rng.permutation(np.arange(count) % m)]
        if family == "uniform":
            signal = disturbances.uniform_random(count, bound, duration, period, rng)
        else:
            signal = disturbances.bang_bang(
                count, bound, duration, period, rng, config.switch_probability
            )
        tally.add(family, x0, signal, simulate(x0, signal))
    _adversarial(funnel, primitive, dynamics, bound, config, tally, simulate)

    worst = tally.worst_cases()
    if closed_loop_diagram is not None:
        _confirm(worst, closed_loop_diagram, tally, step, simulate)
    rollouts = {k: v for k, v in tally.rollouts.items() if v}
    deviation_bound = funnel.deviation_bounds().max(axis=0)
    with np.errstate(divide="ignore"):
        widest = tally.widest_deviation()
        tightness = deviation_bound / widest
    return VerificationReport(
        primitive=funnel.primitive,
        rollouts=rollouts,
        escapes={k: tally.escapes[k] for k in rollouts},
        smallest_margin=np.min([tally.margin[k] for k in rollouts], axis=0),
        smallest_margin_by_family={k: tally.margin[k] for k in rollouts},
        deviation_bound=deviation_bound,
        widest_deviation=widest,
        interval_deviation=tally.interval_deviation(),
        pointwise_deviation=tally.pointwise,
        tightness=tightness,
        worst_cases=worst,
        wall_time=_time.perf_counter() - start,
        interval_deviation_bound=funnel.deviation_bounds(),
    )


#: Simulators built from Diagrams passed in (a Diagram can be built into one Simulator only).
_SIMULATORS: dict[int, tuple[object, ClosedLoopSimulator]] = {}


def _simulator_for(closed_loop) -> ClosedLoopSimulator:
    """A ClosedLoopSimulator for a Diagram (built once per Diagram and reused), a
    ClosedLoopSimulator itself, or a zero-argument callable returning a fresh Diagram."""
    if isinstance(closed_loop, ClosedLoopSimulator):
        return closed_loop
    if callable(closed_loop) and not hasattr(closed_loop, "GetInputPort"):
        return ClosedLoopSimulator(closed_loop())
    held = _SIMULATORS.get(id(closed_loop))
    if held is None or held[0] is not closed_loop:
        held = (closed_loop, ClosedLoopSimulator(closed_loop))
        _SIMULATORS[id(closed_loop)] = held
    return held[1]


def _confirm(worst: list[WorstCase], diagram, tally: _Tally, step: float, simulate) -> None:
    """Reruns each worst case on the Diagram with the fixed-step Simulator (the twin's scheme and
    step) and with Drake's error-controlled RK3; fills in their margins and their largest state
    difference from the twin."""
    if not worst:
        return
    x0 = np.array([w.initial_state for w in worst])
    twin = np.concatenate([simulate(x0[i : i + 1], w.signal()) for i, w in enumerate(worst)])
    sim = _simulator_for(diagram)
    for settings, name in (
        (IntegratorSettings("runge_kutta3", step), "simulator"),
        (ERROR_CONTROLLED, "error_controlled"),
    ):
        sim.settings = settings
        for i, case in enumerate(worst):
            states = sim.rollout(case.initial_state, case.signal(), tally.times)
            upper, lower = tally.face_margins(states)
            setattr(case, f"{name}_margin", float(np.minimum(upper, lower).min()))
            setattr(case, f"{name}_difference", float(np.abs(states - twin[i]).max()))


def shrink_funnel(funnel: Funnel, dimension: int, factor: float, start_time: float = 0.0) -> Funnel:
    """A copy of ``funnel`` shrunk about the nominal in one state dimension: on every interval
    from ``start_time`` [s] on, both faces move inward by ``(1 - factor)`` times the interval's
    deviation bound (``Funnel.deviation_bounds``), which scales that bound by ``factor``.

    For testing that verification catches a funnel that is too small. Near t = 0 a funnel is
    pinned to its inlet, where any rollout from an inlet corner catches a shrink, hence
    ``start_time``.
    """
    if not 0 < factor <= 1:
        raise ValueError(f"shrink factor must lie in (0, 1], got {factor}")
    n = funnel.num_states
    if isinstance(dimension, bool) or not isinstance(dimension, numbers.Integral):
        raise ValueError(f"dimension must be an integer in [0, {n}), got {dimension!r}")
    if not 0 <= dimension < n:
        raise ValueError(f"dimension must lie in [0, {n}) (the funnel's states), got {dimension}")
    if not (is_real(start_time) and np.isfinite(start_time)):
        raise ValueError(f"start_time must be a finite number [s], got {start_time!r}")
    lo, hi = funnel.interval_lo.copy(), funnel.interval_hi.copy()
    rows = funnel.times[:-1] >= start_time
    cut = (1.0 - factor) * funnel.deviation_bounds()[rows, dimension]
    lo[rows, dimension] += cut
    hi[rows, dimension] -= cut
    if np.any(lo > hi):
        raise ValueError(f"shrinking by {1 - factor:.1%} inverts an interval box")
    return Funnel(
        primitive=funnel.primitive,
        times=funnel.times,
        interval_lo=lo,
        interval_hi=hi,
        nominal=funnel.nominal,
        inlet=funnel.inlet,
        outlet=funnel.outlet,
        method=f"{funnel.method}+shrunk",
        soundness=f"shrunk by {1 - factor:.1%} in dimension {dimension} from t = {start_time} s: "
        "NOT sound",
        disturbance_bound=funnel.disturbance_bound,
        metadata={
            **funnel.metadata,
            "shrunk": {"dimension": dimension, "factor": factor, "start_time": start_time},
        },
    )
