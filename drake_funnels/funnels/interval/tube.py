"""The a-priori enclosure of each step: a tube box ``T_k`` (containing 0), validated by the
Picard test ``box(Z_k) + [0, h] F(T_k) subset of T_k`` (then every solution stays in ``T_k``
over the step), with the interval bounds of F, its Jacobian and Hessian over the tubes
(``tube_bounds``) that the rest of the step uses."""

from __future__ import annotations

import numpy as np

from drake_funnels.funnels.arithmetic.interval_arithmetic import Interval
from drake_funnels.funnels.error_dynamics.base import ErrorDynamics
from drake_funnels.funnels.interval.evaluation import columns, nested_bounds, steps_first
from drake_funnels.funnels.interval.linearisation import LinearisedSteps
from drake_funnels.funnels.sets import Zonotope


def tube_bounds(
    ed: ErrorDynamics, tube: Interval, W: Interval, r_cols, rdot_cols, AB: np.ndarray
) -> dict:
    """Interval Jacobian, Hessian and vector field of F over tube x W x R, for K steps."""
    n, d = ed.n, ed.d
    num = tube.lo.shape[0]
    t_cols = [tube[:, i] for i in range(n)]
    w_cols = [W[j] for j in range(d)]
    args = (*t_cols, *w_cols, *r_cols, *rdot_cols)
    p = n + d
    if ed.jacobian_hessian_bounds is not None:
        J_lo, J_hi, H_lo, H_hi = (steps_first(b, num) for b in ed.jacobian_hessian_bounds(*args))
    else:
        J_lo, J_hi = nested_bounds(ed.jac_ew_interval(*args), num)
        Hn = ed.hessian_interval(*args)
        H_lo = np.empty((num, n, p, p))
        H_hi = np.empty((num, n, p, p))
        for a in range(n):
            H_lo[:, a], H_hi[:, a] = nested_bounds(Hn[a], num)
    F_nat = columns(ed.f_natural_interval(*t_cols, *w_cols, *r_cols, *rdot_cols), num)
    F_lo, F_hi = F_nat.lo, F_nat.hi
    out = {}
    for q, g in enumerate(ed.guards):
        grad = columns(g.grad_interval(*t_cols, *w_cols, *r_cols, *rdot_cols), num)
        out[f"g{q}_lo"], out[f"g{q}_hi"] = grad.lo, grad.hi
        out[f"g{q}_H_lo"], out[f"g{q}_H_hi"] = nested_bounds(
            g.hess_interval(*t_cols, *w_cols, *r_cols, *rdot_cols), num
        )
    return out | {
        "JA_lo": np.nextafter(J_lo - AB, -np.inf),
        "JA_hi": np.nextafter(J_hi - AB, np.inf),
        "H_lo": H_lo,
        "H_hi": H_hi,
        "F_lo": F_lo,
        "F_hi": F_hi,
    }


def initial_tube(initial_center, initial_generators, num_steps: int) -> Interval:
    """A first tube guess for every step: the initial error zonotope's box (hull 0), slightly
    grown; failed steps are grown step by step."""
    lo, hi = Zonotope(initial_center, initial_generators).bounding_box()
    base = Interval(lo, hi).hull(0.0)
    margin = 0.1 * base.rad + 1e-3
    lo = np.broadcast_to(base.lo - margin, (num_steps, len(base.lo))).copy()
    hi = np.broadcast_to(base.hi + margin, (num_steps, len(base.hi))).copy()
    return Interval(lo, hi)


def sweep(rate: Interval, h: float) -> Interval:
    """``[0, h] F`` for F in ``rate``: how far a solution moves over a step, as a box."""
    return Interval(np.minimum(0.0, h * rate.lo), np.maximum(0.0, h * rate.hi))


class TubeGrower:
    """The tubes of one pass over the steps and the bounds over them (``bounds``, from
    ``tube_bounds``).

    With ``tube_given``, every step's tube is given; otherwise only step 0's, and the others
    are guessed ``lookahead`` steps at a time as the pass reaches them (``guess``). A step
    whose Picard test fails gets its tube grown around the Picard box (``tube_margin``: the
    relative growth) and its bounds re-evaluated, up to ``max_refinements`` times.
    """

    def __init__(
        self,
        steps: LinearisedSteps,
        tube: Interval,
        AB: np.ndarray,
        *,
        tube_given: bool,
        tube_margin: float,
        lookahead: int,
        max_refinements: int,
    ):
        self.steps, self.AB = steps, AB
        self.tube_given, self.tube_margin = tube_given, tube_margin
        self.lookahead, self.max_refinements = lookahead, max_refinements
        self.tube = Interval(tube.lo.copy(), tube.hi.copy())
        if tube_given:
            self.bounds = tube_bounds(
                steps.error_dynamics,
                self.tube,
                steps.W,
                steps.r_cols,
                steps.rdot_cols,
                AB,
            )
        else:  # only step 0's tube is known; the others are guessed on the way
            first = self._evaluate(0, 1)
            self.bounds = {
                key: np.repeat(value, steps.num_steps, axis=0) for key, value in first.items()
            }
        #: Evaluations of the bounds over tubes (the costly part of growing them).
        self.evaluations = 1
        #: Steps before it have their tubes.
        self.guessed_until = 1

    def _evaluate(self, i: int, j: int) -> dict:
        """The bounds of steps i..j-1 over their tubes."""
        s = self.steps
        return tube_bounds(
            s.error_dynamics,
            self.tube[i:j],
            s.W,
            [col[i:j] for col in s.r_cols],
            [col[i:j] for col in s.rdot_cols],
            self.AB[i:j],
        )

    def refresh(self, i: int, j: int) -> None:
        """Re-evaluates the bounds of steps i..j-1 over their (changed) tubes."""
        for key, value in self._evaluate(i, j).items():
            self.bounds[key][i:j] = value
        self.evaluations += 1

    def rate(self, i: int) -> Interval:
        """The bound on F over step i's tube, (n,)."""
        return Interval(self.bounds["F_lo"][i], self.bounds["F_hi"][i])

    def guess(self, i: int, points_lo: np.ndarray, points_hi: np.ndarray) -> None:
        """Guesses the tubes of steps i.. where step i has none (``points_lo``, ``points_hi``:
        the error set's box at each grid time, (K + 1, n), known up to step i): step i's box
        moved by step i-1's rate bound, grown; for the ``lookahead - 1`` steps after, the box
        extrapolated by its last change. One evaluation for all."""
        if self.tube_given or i < self.guessed_until:
            return
        tube, margin = self.tube, self.tube_margin
        self.guessed_until = min(self.steps.num_steps, i + self.lookahead)
        zbox = Interval(points_lo[i], points_hi[i])
        move = sweep(self.rate(i - 1), self.steps.step)
        d_lo, d_hi = points_lo[i] - points_lo[i - 1], points_hi[i] - points_hi[i - 1]
        for j in range(i, self.guessed_until):
            ahead_lo, ahead_hi = zbox.lo + (j - i) * d_lo, zbox.hi + (j - i) * d_hi
            ahead = Interval(np.minimum(ahead_lo, ahead_hi), np.maximum(ahead_lo, ahead_hi))
            guess = (ahead + move).hull(0.0)
            tube.lo[j] = guess.lo - margin * guess.rad - 1e-9
            tube.hi[j] = guess.hi + margin * guess.rad + 1e-9
        self.refresh(i, self.guessed_until)

    def validate(self, i: int, zbox: Interval, predict: bool):
        """Validates step i's tube by the Picard test from the error set's box ``zbox`` at
        the step's start, growing the tube where it fails. Returns ``(picard, attempts,
        validated)``: the Picard box ``zbox + [0, h] F(T_i)`` (outward rounded; None where
        ``max_refinements`` growths did not validate) and how often the tube was grown. A
        prediction pass (``predict``) returns at the first failure, unvalidated."""
        for attempt in range(self.max_refinements):
            picard = zbox + sweep(self.rate(i), self.steps.step)
            picard = Interval(np.nextafter(picard.lo, -np.inf), np.nextafter(picard.hi, np.inf))
            if np.all(picard.subset_of(self.tube[i])):
                return picard, attempt, True
            if predict:
                return picard, attempt, False
            self._grow(i, picard)
        return None, self.max_refinements, False

    def _grow(self, i: int, picard: Interval) -> None:
        """Grows step i's tube around its Picard box and re-evaluates its bounds. The later
        steps of a guessed window were extrapolated alike and tend to fall short alike: they
        grow by the same amounts and are re-evaluated in the same call."""
        tube, margin = self.tube, self.tube_margin
        grown = picard.hull(0.0)
        new_lo = np.minimum(tube.lo[i], grown.lo - margin * grown.rad - 1e-9)
        new_hi = np.maximum(tube.hi[i], grown.hi + margin * grown.rad + 1e-9)
        window = not self.tube_given and i + 1 < self.guessed_until
        if window:
            later = slice(i + 1, self.guessed_until)
            tube.lo[later] -= tube.lo[i] - new_lo
            tube.hi[later] += new_hi - tube.hi[i]
        tube.lo[i], tube.hi[i] = new_lo, new_hi
        self.refresh(i, self.guessed_until if window else i + 1)
