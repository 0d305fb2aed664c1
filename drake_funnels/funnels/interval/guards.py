"""Proofs that the smooth branch of every min/max (each ``Guard`` of the error dynamics, e.g.
a steering clip) holds over a step's whole reachable set: a mean-value and a second-order form
over the step's zonotope (``prove_guards_on_step``), and where both fail, interval arithmetic
on the step's box split into sub-boxes (``check_guards``). A branch that cannot be proved
raises ``SaturationError``."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from drake_funnels.funnels.arithmetic.interval_arithmetic import Interval, interval_matvec
from drake_funnels.funnels.error_dynamics.base import ErrorDynamics, SaturationError
from drake_funnels.funnels.error_dynamics.symbolic import Guard
from drake_funnels.funnels.interval.config import UNIT_ROUNDOFF as _U
from drake_funnels.funnels.interval.evaluation import columns
from drake_funnels.funnels.interval.shape import quadratic_in_shape_coordinates


class GuardForm(NamedTuple):
    """A guard ``g`` at the nominal (e = w = 0) over each of K steps."""

    guard: Guard
    value: Interval  # g(0, 0, rho) over each step's reference, (K,)
    grad_mid: np.ndarray  # d g / d(e, w) at (0, 0, rho_mid), (K, n + d)
    grad_spread_lo: np.ndarray  # d g / d(e, w) at (0, 0, rho) minus grad_mid, (K, n + d)
    grad_spread_hi: np.ndarray


def guard_forms(ed: ErrorDynamics, r_cols, rdot_cols, num_steps: int) -> list[GuardForm]:
    """Each guard of ``ed`` at the nominal over each step's reference (``r_cols``,
    ``rdot_cols``: the reference and its rate over each step, one (K,) Interval per entry)."""
    n, d = ed.n, ed.d
    p = n + d
    zc = [Interval(np.zeros(num_steps))] * n
    rho_mid = [np.broadcast_to(np.asarray(col.mid), (num_steps,)) for col in (*r_cols, *rdot_cols)]
    forms = []
    for g in ed.guards:
        g0 = Interval.lift(g.value_interval(*zc, *[Interval(0.0)] * d, *r_cols, *rdot_cols))
        g0 = Interval(np.broadcast_to(g0.lo, (num_steps,)), np.broadcast_to(g0.hi, (num_steps,)))
        gp = g.grad_point(*[np.zeros(num_steps)] * p, *rho_mid)
        gp = np.stack([np.broadcast_to(np.asarray(v, dtype=float), (num_steps,)) for v in gp], 1)
        gr = columns(g.grad_interval(*zc, *[Interval(0.0)] * d, *r_cols, *rdot_cols), num_steps)
        gr_lo, gr_hi = gr.lo, gr.hi
        forms.append(
            GuardForm(
                g, g0, gp, np.nextafter(gr_lo - gp, -np.inf), np.nextafter(gr_hi - gp, np.inf)
            )
        )
    return forms


def prove_guards_on_step(
    ed: ErrorDynamics,
    forms: list[GuardForm],
    bounds: dict,
    i: int,
    c: np.ndarray,
    G: np.ndarray,
    step_box: np.ndarray,
    vec: Interval,
    W: Interval,
    region: Interval,
    r_cols,
    rdot_cols,
    shape,
) -> float:
    """Proves each smooth branch over the convex hull of {0} and step i's reachable set.

    First with the mean-value form about the nominal, whose linear part is evaluated over the
    zonotope (so correlated errors are not treated as independent):
    ``g(0) + grad g(0) e + (grad g(T) - grad g(0)) e``; where that fails, on the step's box
    split into sub-boxes (``check_guards``). Raises ``SaturationError`` if both fail.

    Args:
        forms: ``guard_forms`` of the steps.
        bounds: the bounds over the steps' tubes (``tube.tube_bounds``: each guard's gradient
            ``g{q}_lo``, ``g{q}_hi`` and Hessian ``g{q}_H_lo``, ``g{q}_H_hi``).
        c, G, step_box: the step's set, the zonotope ``c + G beta`` plus the box.
        vec: a box of ``z = (e, w)`` over the step; region: a box of e over the step (0 in it).
        shape: the step set's ``shape_coordinates``.

    Returns the smallest slack of a guard's bound against its limit (inf without guards).
    """
    n = ed.n
    slacks = []
    for q, (g, g0, gp, dr_lo, dr_hi) in enumerate(forms):
        a_e, a_w = gp[i, :n], gp[i, n:]
        spread = np.abs(a_e @ G).sum() + np.abs(a_e) @ step_box
        centre = a_e @ c
        slack = 8 * _U * (np.abs(a_e) @ (np.abs(c) + np.abs(G).sum(axis=1)) + spread)
        lin_hi = max(0.0, centre + spread + slack) + np.abs(a_w) @ W.hi
        lin_lo = min(0.0, centre - spread - slack) - np.abs(a_w) @ W.hi
        d_lo = np.nextafter(bounds[f"g{q}_lo"][i] - gp[i], -np.inf)
        d_hi = np.nextafter(bounds[f"g{q}_hi"][i] - gp[i], np.inf)
        rest = interval_matvec(d_lo[None, :], d_hi[None, :], vec)
        lo = g0.lo[i] + lin_lo + rest.lo[0]
        hi = g0.hi[i] + lin_hi + rest.hi[0]
        # Second-order form: g(0) + grad g(0, rho_mid) e + (grad g(0, rho) - ...) z
        #                    + z' H_g z / 2, the quadratic in the zonotope's shape coordinates.
        quad = quadratic_in_shape_coordinates(
            bounds[f"g{q}_H_lo"][i][None], bounds[f"g{q}_H_hi"][i][None], shape
        )
        drho = interval_matvec(dr_lo[i][None, :], dr_hi[i][None, :], vec)
        lo2 = g0.lo[i] + lin_lo + drho.lo[0] + quad.lo[0]
        hi2 = g0.hi[i] + lin_hi + drho.hi[0] + quad.hi[0]
        lo, hi = max(lo, lo2), min(hi, hi2)
        lo, hi = lo - 8 * _U * abs(lo) - 1e-300, hi + 8 * _U * abs(hi) + 1e-300
        slack = (g.limit - hi) if g.is_upper else (lo - g.limit)
        slacks.append(slack)
        if slack > 0:
            continue
        check_guards(
            ed,
            region[None] if region.lo.ndim == 1 else region,
            W,
            [col[i : i + 1] for col in r_cols],
            [col[i : i + 1] for col in rdot_cols],
            step_offset=i,
            only=[q],
            mean_value_range=(lo, hi),
        )
    return min(slacks) if slacks else np.inf


def check_guards(
    ed: ErrorDynamics,
    region: Interval,
    W: Interval,
    r_cols,
    rdot_cols,
    splits=(4, 8, 16),
    step_offset: int = 0,
    only=None,
    mean_value_range=None,
) -> None:
    """Proves every smooth branch over each step's region (K, n) x W x R_k.

    Each region is split into ``m^n`` sub-boxes and the guard enclosed on each by the
    mean-value form ``g(centre) + grad g(sub-box) (e - centre)`` (the centre value itself in
    interval arithmetic); steps that fail are retried with finer splits. Raises
    ``SaturationError`` when a branch cannot be proved at the finest split.
    """
    n, d = ed.n, ed.d
    pending = np.arange(region.lo.shape[0])
    for m in splits:
        if not ed.guards or pending.size == 0:
            return
        # sub-box offsets in [0, 1]^n
        grid = np.stack(np.meshgrid(*[np.arange(m)] * n, indexing="ij"), -1).reshape(-1, n)
        lo = region.lo[pending][:, None, :]
        width = (region.hi - region.lo)[pending][:, None, :] / m
        sub_lo = lo + grid[None] * width
        sub_hi = sub_lo + width
        sub_lo = np.nextafter(sub_lo, -np.inf) if m > 1 else sub_lo
        sub_hi = np.minimum(np.nextafter(sub_hi, np.inf), region.hi[pending][:, None, :] + 0)
        sub_hi = np.maximum(sub_hi, sub_lo)
        centre = 0.5 * (sub_lo + sub_hi)
        shape = sub_lo.shape[:2]
        e_box = [Interval(sub_lo[..., i], sub_hi[..., i]) for i in range(n)]
        e_mid = [Interval(centre[..., i]) for i in range(n)]
        w_box = [Interval(np.full(shape, W.lo[j]), np.full(shape, W.hi[j])) for j in range(d)]
        refs = [
            Interval(
                np.broadcast_to(c.lo[pending][:, None], shape),
                np.broadcast_to(c.hi[pending][:, None], shape),
            )
            for c in (*r_cols, *rdot_cols)
        ]
        ok = np.ones(shape[0], dtype=bool)
        for q, g in enumerate(ed.guards):
            if only is not None and q not in only:
                continue
            value = Interval.lift(g.value_interval(*e_mid, *w_box, *refs))
            grad = g.grad_interval(*e_box, *w_box, *refs)
            total = value
            for i in range(n):
                total = total + Interval.lift(grad[i]) * (e_box[i] - e_mid[i])
            # w enters through its own gradient over the whole box
            for j in range(d):
                total = total + Interval.lift(grad[n + j]) * w_box[j]
            lo_all = np.broadcast_to(total.lo, shape).min(axis=1)
            hi_all = np.broadcast_to(total.hi, shape).max(axis=1)
            ok &= (hi_all < g.limit) if g.is_upper else (lo_all > g.limit)
        pending = pending[~ok]
    if pending.size:
        g = ed.guards[only[0] if only else 0]
        extra = ""
        if mean_value_range is not None:
            extra = f" (mean-value range [{mean_value_range[0]:.4g}, {mean_value_range[1]:.4g}]"
            extra += f", limit {g.limit:.4g})"
        raise SaturationError(
            f"cannot prove the smooth branch '{g.text}' on step {int(pending[0]) + step_offset}"
            f"{extra}: a saturation may be active inside the funnel (lower the gains or the "
            "inlet)"
        )
