"""The linearisation remainder of a step, ``l = F(e, w, rho) - A e - B w`` with ``A, B`` at
the step's midpoint, bounded over the step's set.

First over the Picard box (the mean-value form ``F(0, 0, rho) + (J(hull(T, 0), W, R) - [A B])
z`` intersected with the Lagrange form ``F(0, 0, rho) + (J(0, 0, rho) - [A B]) z + z' H z /
2``); in a rigorous pass then over the set of the step (``linear.step_set``, a zonotope that
keeps the step's motion correlated with the error at its start), the quadratic evaluated in
its shape coordinates (``shape``), and where the error dynamics provide one, by their
remainder model (e.g. second-order Taylor models in those coordinates). Each bound gives a
tighter set for the next (``_STEP_SET_PASSES`` passes, the remainder model on the last)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drake_funnels.funnels.arithmetic.interval_arithmetic import Interval, interval_matvec
from drake_funnels.funnels.interval.config import UNIT_ROUNDOFF as _U
from drake_funnels.funnels.interval.evaluation import nested_bounds
from drake_funnels.funnels.interval.linear import step_box, step_set
from drake_funnels.funnels.interval.linearisation import LinearisedSteps
from drake_funnels.funnels.interval.shape import (
    outer_interval,
    quadratic_in_shape_coordinates,
    shape_basis,
    shape_with_box,
)

#: Remainder bounds per rigorous step, each over the step set the last one gives (>= 1).
_STEP_SET_PASSES = 2
#: Relative growth of a step's set box (in the batch's shape coordinates) over the first
#: step's, allowed for the later steps of a batch of remainder bounds.
REMAINDER_MARGIN = 0.02


@dataclass
class StepRemainder:
    """The remainder bound of one step and the sets it was bounded over.

    Attributes:
        bound: l over the step, (n,).
        vec: the box of z = (e, w) over the step (the Picard box, hull 0, and W), (n + d,).
        in_time: with the time-varying linearisation, ``l2 = l - (t - t_mid) A1 e`` over the
            step (what the remainder model bounds); else None.
        centre, generators, box: the step's set (``linear.step_set``, with ``step_box`` of
            the bound before the last remainder model's); None in a prediction pass.
        shape: its ``shape.shape_coordinates``; None in a prediction pass.
        hull: ``(lo, hi)``, the box of the step's set with the last bound, or None.
    """

    bound: Interval
    vec: Interval
    in_time: Interval | None = None
    centre: np.ndarray | None = None
    generators: np.ndarray | None = None
    box: np.ndarray | None = None
    shape: tuple | None = None
    hull: tuple | None = None


class RemainderBounds:
    """Bounds the remainder of each step of one pass over ``steps``; ``AB`` (K, n, n + d) the
    linearisations ``[A B]``. A prediction pass (``rigorous`` False) bounds it over the Picard
    box only; a rigorous one also over the step's set, with the remainder model, in batches
    of ``remainder_lookahead`` steps where the model bounds several at once (its ``steps``).
    """

    def __init__(
        self, steps: LinearisedSteps, AB: np.ndarray, *, rigorous: bool, remainder_lookahead: int
    ):
        ed = steps.error_dynamics
        n, d, num_steps = ed.n, ed.d, steps.num_steps
        zc = [Interval(np.zeros(num_steps))] * n
        J0_lo, J0_hi = nested_bounds(
            ed.jac_ew0_interval(*zc, *[Interval(0.0)] * d, *steps.r_cols, *steps.rdot_cols),
            num_steps,
        )
        # d F / d(e, w) at (0, 0, rho) minus [A B], over each step's reference
        self.J0_lo, self.J0_hi = np.nextafter(J0_lo - AB, -np.inf), np.nextafter(J0_hi - AB, np.inf)
        self.steps, self.AB = steps, AB
        self.passes = _STEP_SET_PASSES if rigorous else 0
        self.model = steps.remainder if rigorous else None
        self.in_time = steps.in_time if rigorous else None
        if self.in_time is not None:
            self.abs_A1 = np.abs(self.in_time.A1)
        self.lookahead = remainder_lookahead
        self.batched = remainder_lookahead > 1 and hasattr(self.model, "steps")
        #: The remainder model's bounds of a batch of steps over their predicted sets.
        self.batch = None

    def over_step(
        self, i: int, picard: Interval, bounds: dict, c: np.ndarray, G: np.ndarray
    ) -> StepRemainder:
        """Step i's remainder over its Picard box ``picard`` (``bounds``: the bounds over the
        steps' tubes, ``tube.tube_bounds``) and, in a rigorous pass, over the step's set from
        the error zonotope ``c + G beta`` at the step's start."""
        s = self.steps
        W = s.W
        p = s.error_dynamics.n + len(W.lo)
        region = picard.hull(0.0)
        vec = Interval(np.concatenate([region.lo, W.lo]), np.concatenate([region.hi, W.hi]))
        # Lagrange form: F = F(0) + J(0, rho) z + z' H(xi) z / 2, z = (e, w).
        zz = outer_interval(vec)
        quad = Interval(bounds["H_lo"][i], bounds["H_hi"][i]) * zz[None]
        quad_lo = quad.lo.sum(axis=(1, 2))
        quad_hi = quad.hi.sum(axis=(1, 2))
        slack = p * p * 2 * _U * np.maximum(np.abs(quad_lo), np.abs(quad_hi))
        half_quad = Interval(0.5 * (quad_lo - slack) - 1e-300, 0.5 * (quad_hi + slack) + 1e-300)
        # Mean-value form: l = drift + (J - [A B]) (P x W), with P the Picard box.
        rem_mean = s.drift[i] + interval_matvec(bounds["JA_lo"][i], bounds["JA_hi"][i], vec)
        lagrange_linear = s.drift[i] + interval_matvec(self.J0_lo[i], self.J0_hi[i], vec)
        out = StepRemainder(bound=(lagrange_linear + half_quad).intersect(rem_mean), vec=vec)
        if self.passes:
            self._on_step_set(out, i, lagrange_linear, bounds, c, G, region)
        return out

    def _on_step_set(self, out: StepRemainder, i, lagrange_linear, bounds, c, G, region):
        """Tightens ``out`` over the set of step i, which needs a bound on ``v = B w + l``
        over the step: each remainder bound over that set gives a tighter set for the next
        (every one valid). The remainder model (the costly bound) only on the last: on the
        drone's "x+0.6" at 10 % the outlet came within 1 % of Taylor models on both passes."""
        s = self.steps
        n, W, B = s.error_dynamics.n, s.W, s.B
        centre, generators, box_0, hU = step_set(
            c, G, s.Phi[i], s.Phi_err[i], s.within_step, i, s.step
        )
        if self.batch is not None and i < self.batch["until"]:  # the batch's coordinates
            basis = shape_basis(centre, generators, n, self.batch["T"])
        else:
            self.batch = None
            basis = shape_basis(centre, generators, n)
        rem, rem2, tv_mag = out.bound, None, None
        for set_pass in range(self.passes):
            box = step_box(box_0, hU, np.abs(B[i]) @ W.hi + rem.mag)
            shape = shape_with_box(basis, box, W, n)
            quad_shape = quadratic_in_shape_coordinates(bounds["H_lo"][i], bounds["H_hi"][i], shape)
            rem = rem.intersect(lagrange_linear + quad_shape)
            if self.model is not None and set_pass == self.passes - 1:
                rem, rem2, tv_mag = self._with_model(i, rem, shape, basis, region)
        # The set over the whole step with the last remainder bound (which holds along every
        # solution: they stay in the last pass's set), as a box. Tighter than the Picard box
        # where the vector field over the tube is large (stiff rate rows).
        v_mag = rem.mag
        if rem2 is not None:
            # |int_0^s e^{A(s-u)} (u - h/2) A1 e(u) du| <= h U (h/4) |A1| |e|: as if
            # |l| <= |l2| + (h/4) |A1| |e| (half the bound on l itself)
            v_mag = np.minimum(v_mag, np.nextafter(rem2.mag + 0.5 * tv_mag, np.inf))
        final_box = step_box(box_0, hU, np.abs(B[i]) @ W.hi + v_mag)
        m = generators.shape[1]
        step_hw = (np.abs(generators).sum(axis=1) + final_box) * (1 + (m + 4) * 2 * _U)
        out.bound, out.in_time = rem, rem2
        out.centre, out.generators, out.box, out.shape = centre, generators, box, shape
        out.hull = (np.nextafter(centre - step_hw, -np.inf), np.nextafter(centre + step_hw, np.inf))

    def _with_model(self, i, rem, shape, basis, region):
        """``rem`` intersected with the remainder model's bound over step i's set (in its
        shape coordinates ``shape``, ``basis``). Returns ``(rem, rem2, tv_mag)``: with the
        time-varying linearisation also the bound ``rem2`` on ``l2 = l - (t - t_mid) A1 e``
        and ``tv_mag`` >= ``|(t - t_mid) A1 e|``; else None for both."""
        s = self.steps
        AB_time = None if self.in_time is None else self.in_time.AB_time
        if self.batched:
            until = min(s.num_steps, i + self.lookahead)
            self.batch = remainder_batch(
                self.batch, self.model, i, shape, basis, self.AB, AB_time, until
            )
        if self.batch is not None:
            model_bound = self.batch["bounds"][i - self.batch["start"]]
        elif AB_time is not None:
            model_bound = self.model(i, shape, self.AB[i], AB_time[i])
        else:
            model_bound = self.model(i, shape, self.AB[i])
        if AB_time is None:
            return rem.intersect(s.drift[i] + model_bound), None, None
        # l = (t - t_mid) A1 e + l2: the model bounds l2; |(t - t_mid) A1 e| <= (h/2) |A1| |e|
        # converts between the two bounds.
        n = s.error_dynamics.n
        tv_mag = (0.5 * s.step) * (self.abs_A1[i] @ region.mag) * (1 + 4 * n * _U)
        rem2 = s.drift[i] + model_bound
        rem2 = rem2.intersect(_widened(rem, tv_mag))
        rem = rem.intersect(_widened(rem2, tv_mag))
        return rem, rem2, tv_mag


def remainder_batch(batch, remainder, i, shape, basis, AB, AB_time, until):
    """The batch of remainder bounds that covers step i: the current one if step i's set
    (its box ``shape[1]`` and residual bound ``shape[2]`` in the batch's coordinates) lies in
    the box the batch was bounded over (None if it does not: the step is bounded alone, and
    the next one in its own coordinates); without a current batch, a new one for steps
    i..until-1 bounded over step i's box (exactly, for step i; grown by ``REMAINDER_MARGIN``
    about its centre, and the residual bound doubled, for the later ones) in step i's
    coordinates."""
    Tf, yz, delta, _ = shape
    if batch is not None:
        j = i - batch["start"]
        inside = (
            np.all(yz.lo >= batch["lo"][j])
            and np.all(yz.hi <= batch["hi"][j])
            and np.all(delta <= batch["delta"][j])
        )
        return batch if inside else None
    L = until - i
    mid, rad = yz.mid, yz.rad
    grown = rad * (1 + REMAINDER_MARGIN) + 1e-300
    lo = np.tile(np.nextafter(mid - grown, -np.inf), (L, 1))
    hi = np.tile(np.nextafter(mid + grown, np.inf), (L, 1))
    lo[0], hi[0] = yz.lo, yz.hi
    deltas = np.tile(2 * delta + 1e-300, (L, 1))
    deltas[0] = delta
    steps = np.arange(i, until)
    bounds = remainder.steps(
        steps, Tf, lo, hi, deltas, AB[i:until], None if AB_time is None else AB_time[i:until]
    )
    return {
        "start": i,
        "until": until,
        "T": (basis["T"], basis["Tinv"]),
        "lo": lo,
        "hi": hi,
        "delta": deltas,
        "bounds": bounds,
    }


def _widened(v: Interval, r: np.ndarray) -> Interval:
    """``v + [-r, r]``, rounded outward."""
    return Interval(np.nextafter(v.lo - r, -np.inf), np.nextafter(v.hi + r, np.inf))
