"""One pass of the method over the steps: each step's tube validated (``tube``), its
remainder bounded (``remainder``), its guards proved (``guards``), and the error zonotope
propagated to the next grid time,

    e_{k+1} = e^{A h} e_k + int_0^h e^{A (h - s)} (B w + l) ds,

the disturbance as exact generators ``h e^{A h/2} B diag(gamma)`` (or one set per piece of the
step), the remainder as generators of its box's radius, and as a box: the variation of
``e^{A s}`` over the step, the exponential's truncation and every product's rounding. No
generator is ever dropped (naive reduction diverges on the car)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drake_funnels.funnels.arithmetic.interval_arithmetic import Interval
from drake_funnels.funnels.interval.config import UNIT_ROUNDOFF as _U
from drake_funnels.funnels.interval.guards import guard_forms, prove_guards_on_step
from drake_funnels.funnels.interval.linearisation import LinearisedSteps
from drake_funnels.funnels.interval.remainder import RemainderBounds, StepRemainder
from drake_funnels.funnels.interval.tube import TubeGrower, sweep

_SKIP_GUARDS = False  # debugging only


class StepError(ValueError):
    """A step's enclosure became undefined (NaN, an operation outside its domain): where.

    Attributes:
        step: the step's index.
        stage: the part of the method that failed: "tube" (validating the step's a-priori
            enclosure), "remainder" (bounding the linearisation's remainder), "guards" (proving
            a branch of the dynamics, e.g. a clip, inactive) or "propagation".
        coordinate: the error coordinate whose box was widest entering the step.
        radius: that coordinate's half width there.
    """

    def __init__(self, step: int, stage: str, coordinate: int, radius: float, cause: Exception):
        super().__init__(f"step {step}, {stage}: {cause}")
        self.step, self.stage, self.coordinate, self.radius = step, stage, coordinate, radius


@dataclass
class PassResult:
    """What one pass over the K steps gives.

    Attributes:
        interval: the error box over each step, (K, n).
        points: the error set's box at each grid time, (K + 1, n).
        picard: the Picard box of each step, (K, n).
        tube: each step's tube, (K, n).
        final_center, final_generators: the error zonotope at the last grid time.
        failed: the steps whose tube could not be validated, (K,) bool; a rigorous pass stops
            at the first.
        refined: how often each step's tube was grown, (K,).
        guard_slack: each step's smallest slack of a guard against its limit, (K,).
        num_generators: the generators of the final zonotope.
        tube_evaluations: evaluations of the bounds over tubes (each vectorised over the
            steps it covers).
    """

    interval: Interval
    points: Interval
    picard: Interval
    tube: Interval
    final_center: np.ndarray
    final_generators: np.ndarray
    failed: np.ndarray
    refined: np.ndarray
    guard_slack: np.ndarray
    num_generators: int
    tube_evaluations: int


def propagate(
    steps: LinearisedSteps,
    tube: Interval,
    *,
    tube_given: bool,
    predict: bool,
    tube_margin: float,
    lookahead: int = 1,
    remainder_lookahead: int = 1,
    max_refinements: int = 40,
) -> PassResult:
    """One pass over ``steps`` from the tubes ``tube`` (K, n): all of them (``tube_given``)
    or step 0's, the others guessed ``lookahead`` steps at a time. A prediction pass
    (``predict``) records the steps that fail their Picard test and carries on unvalidated;
    a rigorous one grows their tubes (``tube_margin``: the relative growth around the Picard
    box; at most ``max_refinements`` times) and stops at a step that does not validate."""
    ed = steps.error_dynamics
    num_steps = steps.num_steps
    AB = np.concatenate([steps.A, steps.B], axis=2)
    remainders = RemainderBounds(
        steps, AB, rigorous=not predict, remainder_lookahead=remainder_lookahead
    )
    tubes = TubeGrower(
        steps,
        tube,
        AB,
        tube_given=tube_given,
        tube_margin=tube_margin,
        lookahead=lookahead,
        max_refinements=max_refinements,
    )
    forms = guard_forms(ed, steps.r_cols, steps.rdot_cols, num_steps)
    error_set = _ErrorSet(steps, timed=steps.in_time is not None and not predict)
    failed = np.zeros(num_steps, dtype=bool)
    refined = np.zeros(num_steps, dtype=int)
    guard_slack = np.full(num_steps, np.inf)
    shape = (num_steps, ed.n)
    picard_lo, picard_hi = np.empty(shape), np.empty(shape)
    interval_lo, interval_hi = np.empty(shape), np.empty(shape)
    for i in range(num_steps):
        stage = "tube"
        try:
            zbox = Interval(error_set.points_lo[i], error_set.points_hi[i])
            tubes.guess(i, error_set.points_lo, error_set.points_hi)
            picard, attempts, validated = tubes.validate(i, zbox, predict)
        except (ValueError, FloatingPointError) as error:
            raise _step_error(i, stage, error_set, error) from error
        if not validated:
            failed[i] = True
            if picard is None:
                break
        picard_lo[i], picard_hi[i] = picard.lo, picard.hi
        refined[i] = attempts
        region = picard.hull(0.0)
        try:
            stage = "remainder"
            rem = remainders.over_step(
                i, picard, tubes.bounds, error_set.c, error_set.G[:, : error_set.used]
            )
            stage = "guards"
            _prove_guards(i, predict, ed, forms, tubes, rem, steps, region, guard_slack)
            stage = "propagation"
            error_set.advance(i, rem, region.mag)
        except (ValueError, FloatingPointError) as error:
            raise _step_error(i, stage, error_set, error) from error
        interval_lo[i], interval_hi[i] = _step_enclosure(
            error_set, i, picard, sweep(tubes.rate(i), steps.step), rem.hull
        )
    return PassResult(
        interval=Interval(interval_lo, interval_hi),
        points=Interval(error_set.points_lo, error_set.points_hi),
        picard=Interval(picard_lo, picard_hi),
        tube=tubes.tube,
        final_center=error_set.c,
        final_generators=error_set.G[:, : error_set.used].copy(),
        failed=failed,
        refined=refined,
        guard_slack=guard_slack,
        num_generators=error_set.used,
        tube_evaluations=tubes.evaluations,
    )


def _step_error(i: int, stage: str, error_set, cause: Exception) -> StepError:
    """``cause`` at step i, with the error coordinate whose box was widest entering it."""
    radius = 0.5 * (error_set.points_hi[i] - error_set.points_lo[i])
    radius = np.where(np.isfinite(radius), radius, np.inf)
    k = int(np.argmax(radius))
    return StepError(i, stage, k, float(radius[k]), cause)


def _prove_guards(i, predict, ed, forms, tubes, rem, steps, region, guard_slack) -> None:
    """Step i's guards (``guards.prove_guards_on_step``; not in a prediction pass)."""
    if not (_SKIP_GUARDS or predict):
        guard_slack[i] = prove_guards_on_step(
            ed,
            forms,
            tubes.bounds,
            i,
            rem.centre,
            rem.generators,
            rem.box,
            rem.vec,
            steps.W,
            region,
            steps.r_cols,
            steps.rdot_cols,
            rem.shape,
        )


def _step_enclosure(error_set, i, picard: Interval, move: Interval, hull):
    """The error box over step i: the Picard box intersected with ``box(Z_{k+1}) - [0, h]
    F(T_k)`` (``move``: ``[0, h] F(T_k)``; ``e(t) = e(t_{k+1}) - int_t^{t_{k+1}} F``) and
    with the box ``hull`` of the step's set (None in a prediction pass)."""
    back = Interval(error_set.points_lo[i + 1], error_set.points_hi[i + 1]) - move
    lo = np.maximum(picard.lo, np.nextafter(back.lo, -np.inf))
    hi = np.minimum(picard.hi, np.nextafter(back.hi, np.inf))
    if hull is not None:
        lo, hi = np.maximum(lo, hull[0]), np.minimum(hi, hull[1])
    if np.any(lo > hi):  # cannot happen for valid enclosures; fall back to Picard
        lo, hi = picard.lo, picard.hi
    return lo, hi


class _ErrorSet:
    """The error zonotope ``c + G beta`` at the current grid time, its generators
    preallocated for every step (none is dropped, ``used`` of them so far), and its boxes
    at the grid times so far (``points_lo``, ``points_hi``: (K + 1, n))."""

    def __init__(self, steps: LinearisedSteps, timed: bool):
        ed = steps.error_dynamics
        n, d, num_steps = ed.n, ed.d, steps.num_steps
        self.steps, self.timed = steps, timed
        pieces = steps.input_maps.shape[1]
        n_gen = n + num_steps * (pieces * (d + n) + n)
        self.c = steps.initial_center.copy()
        m0 = steps.initial_generators.shape[1]
        n_gen += m0 - n
        self.G = np.zeros((n, n_gen))
        self.G[:, :m0] = steps.initial_generators
        self.used = m0
        self.points_lo = np.empty((num_steps + 1, n))
        self.points_hi = np.empty((num_steps + 1, n))
        hw = np.abs(self.G[:, : self.used]).sum(axis=1)
        self.points_lo[0] = np.nextafter(self.c - hw, -np.inf)
        self.points_hi[0] = np.nextafter(self.c + hw, np.inf)
        # the disturbance's generators, per step: sub * maps_q B diag(gamma) for each piece q
        sub = steps.step / pieces
        W = steps.W
        dist_gen = sub * np.einsum(
            "kqij,kjl->kiql", steps.input_maps, steps.B * W.hi[None, None, :]
        )
        self.dist_gen = dist_gen.reshape(num_steps, n, pieces * d)
        self.abs_maps = np.abs(steps.input_maps).sum(axis=1)  # (K, n, n)
        if timed:
            self.abs_A1 = np.abs(steps.in_time.A1)

    def advance(self, i: int, rem: StepRemainder, e_mag: np.ndarray) -> None:
        """Propagates the set over step i with the remainder bound ``rem`` (``e_mag``: a bound
        on ``|e|`` over the step): ``e+ = Phi e + int_0^h e^{A(h-s)} (B w + l) ds``.
        Time-varying: ``l = (s - h/2) A1 e(s) + l2``, whose first part is ``C e_k`` (exactly,
        on the zonotope) plus ``N = int e^{A(h-s)} (s - h/2) A1 (e(s) - e^{As} e_k) ds``,
        second order in h: ``|N| <= U |A1| U (|A1| |e| h^4/16 + (|B| gamma + |l2|) h^3/8)``."""
        s = self.steps
        n, d = s.error_dynamics.n, s.error_dynamics.d
        h, B, W = s.step, s.B, s.W
        pieces = s.input_maps.shape[1]
        sub = h / pieces
        c, G, used = self.c, self.G, self.used
        Gu = G[:, :used]
        step_map, step_map_err, lrem, extra = s.Phi[i], s.Phi_err[i], rem.bound, 0.0
        if self.timed:
            U_step = s.within_step[1]
            step_map = s.Phi[i] + s.in_time.C[i]
            step_map_err = s.Phi_err[i] + s.in_time.C_err[i] + 2 * _U * np.abs(step_map)
            lrem = rem.in_time
            v2 = np.abs(B[i]) @ W.hi + rem.in_time.mag
            inner = (h**4 / 16) * (self.abs_A1[i] @ e_mag) + (h**3 / 8) * v2
            extra = U_step[i] @ (self.abs_A1[i] @ (U_step[i] @ inner))
            extra = np.nextafter(extra * (1 + 8 * (n + 2) * _U), np.inf)
        cnew = step_map @ c + sub * (s.input_maps[i].sum(axis=0) @ lrem.mid)
        Gnew = step_map @ Gu
        absPhi = np.abs(step_map)
        v_step = np.abs(B[i]) @ W.hi + lrem.mag
        box = (
            step_map_err @ (np.abs(c) + np.abs(Gu).sum(axis=1))  # exponential truncation
            + (n + 3) * _U * 2 * (absPhi @ (np.abs(c) + np.abs(Gu).sum(axis=1)))  # rounding
            + h * s.vary[i] @ v_step  # variation of e^{As} on the step
            + (n + 3 + pieces) * _U * 2 * sub * (self.abs_maps[i] @ v_step)
            + extra
            + 1e-300
        )
        G[:, :used] = Gnew
        G[:, used : used + pieces * d] = self.dist_gen[i]
        used += pieces * d
        for q in range(pieces):
            G[:, used : used + n] = sub * s.input_maps[i, q] * lrem.rad[None, :]
            used += n
        G[:, used : used + n] = np.diag(box)
        used += n
        self.c, self.used = cnew, used
        hw = np.abs(G[:, :used]).sum(axis=1) * (1 + (used + 2) * _U)
        self.points_lo[i + 1] = np.nextafter(cnew - hw, -np.inf)
        self.points_hi[i + 1] = np.nextafter(cnew + hw, np.inf)
