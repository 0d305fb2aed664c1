"""Interval forward-mode derivatives (value, gradient, Hessian) compiled with numba.

``tape_duals.evaluate_nodes`` (``funnels/error_dynamics/``) evaluates a closed loop's
straight-line program in interval arithmetic with first and second derivatives (``dual.Dual``:
a value, a gradient (p, K) and the upper triangle of a Hessian (p (p + 1) / 2, K) as Intervals)
in numpy, one node at a time: over a tube of K = 32 steps every operation is a handful of numpy
calls on arrays of a few thousand entries (on the drone, ~250 error-dependent nodes take about
half of a funnel's time). :func:`run_duals` runs the same operations (``dual.fmul``,
``dual.fadd``, ``dual.dual_mul``, ``dual.dual_unary``, ``dual.dual_power`` and the mean-value
tightening ``dual.tighten``, the same formulas and outward rounding) as one compiled loop over
the steps, the nodes of one step held in arrays small enough to stay in cache.

A program row is ``(opcode, destination, a, b, num, den, tightened)``: ``e_a`` or ``w_a`` (an
input), ``a + b``, ``a b``, ``sin a``, ``cos a``, ``a^(num / den)`` (den in (1, 2)), a copy;
``tightened`` is the row's index among the rows tightened by their mean-value form, or -1.
Slots that no row writes hold the reference-only nodes' values (``reference_lo/hi``, loaded
every step); ``has_g``/``has_H`` say which slots carry a gradient / Hessian (``None`` in a
``Dual``: a term that is identically zero is skipped, as there).

Rigour is the numpy code's: every product and sum moves each end outward by ``WIDEN_REL |r| +
WIDEN_ABS`` (``funnels/arithmetic/rounding.py``), which encloses the exact result of a
correctly rounded operation; sin, cos, sqrt, reciprocal and powers are ``taylor_kernel``'s
interval functions (those of ``interval_arithmetic``, libm widened by 4 ulps); sums over the
gradient use ``dual.isum``'s bound. numba compiles without ``fastmath``.
``tests/test_taylor_model.py`` checks the compiled evaluation against the numpy one.
"""

from __future__ import annotations

import numba
import numpy as np

from drake_funnels.funnels.arithmetic.rounding import WIDEN_ABS, WIDEN_REL
from drake_funnels.funnels.arithmetic.taylor_kernel import (
    COS,
    POW,
    SIN,
    elementary_derivative,
    interval_cos,
    interval_power,
    interval_sin,
)

#: Opcodes (``SIN``, ``COS``, ``POW`` are ``taylor_kernel``'s, so its derivative functions
#: take them as they are).
ADD, MUL, INPUT_E, INPUT_W, COPY = 0, 1, 6, 7, 8
__all__ = ["ADD", "MUL", "SIN", "COS", "POW", "INPUT_E", "INPUT_W", "COPY", "run_duals"]

_EPS = np.finfo(np.float64).eps


@numba.njit(cache=True, inline="always")
def _widen(lo, hi):
    return lo - (abs(lo) * WIDEN_REL + WIDEN_ABS), hi + (abs(hi) * WIDEN_REL + WIDEN_ABS)


@numba.njit(cache=True, inline="always")
def _fmul(alo, ahi, blo, bhi):
    p1, p2, p3, p4 = alo * blo, alo * bhi, ahi * blo, ahi * bhi
    return _widen(min(min(p1, p2), min(p3, p4)), max(max(p1, p2), max(p3, p4)))


@numba.njit(cache=True, inline="always")
def _fadd(alo, ahi, blo, bhi):
    return _widen(alo + blo, ahi + bhi)


@numba.njit(cache=True, inline="always")
def _intersect(alo, ahi, blo, bhi):
    """dual.intersect: a's enclosure where the two are disjoint (rounding)."""
    lo, hi = max(alo, blo), min(ahi, bhi)
    if lo > hi:
        return alo, ahi
    return lo, hi


@numba.njit(cache=True, inline="always")
def _sum_entries(xl, xh, dst, a, b, has_a, has_b, idx, start, stop):
    """Rows ``dst = a + b`` of the interval array (xl, xh) at the entries ``idx[start:stop]``
    (a term that is identically zero, ``has_a``/``has_b`` False, is left out, as ``None`` is
    in ``dual.add_opt``)."""
    for q in range(start, stop):
        j = idx[q]
        if has_a and has_b:
            xl[dst, j], xh[dst, j] = _fadd(xl[a, j], xh[a, j], xl[b, j], xh[b, j])
        elif has_a:
            xl[dst, j], xh[dst, j] = xl[a, j], xh[a, j]
        else:
            xl[dst, j], xh[dst, j] = xl[b, j], xh[b, j]


@numba.njit(cache=True)
def _step(
    k, program, has_g, has_H, g_ptr, g_idx, h_ptr, h_idx, second, tighten,
    vl, vh, gl, gh, hl, hh, E_lo, E_hi, W_lo, W_hi, Q_lo, Q_hi, tri_I, tri_J, full,
    Z_lo, Z_hi,
    cv_lo, cv_hi, cg_lo, cg_hi, store, sv_lo, sv_hi, sg_lo, sg_hi,
):  # fmt: skip
    """One step's rows; the slots' values in vl/vh, gradients gl/gh, Hessians hl/hh (only
    the entries in each slot's pattern are written; the others stay exactly zero)."""
    p = gl.shape[1]
    n = Q_lo.shape[0]
    for r in range(program.shape[0]):
        op, dst, a, b = program[r, 0], program[r, 1], program[r, 2], program[r, 3]
        if op == INPUT_E:
            vl[dst], vh[dst] = E_lo[a, k], E_hi[a, k]
            for j in range(p):
                if j < n:
                    gl[dst, j], gh[dst, j] = Q_lo[a, j], Q_hi[a, j]
                else:
                    gl[dst, j], gh[dst, j] = 0.0, 0.0
        elif op == INPUT_W:
            vl[dst], vh[dst] = W_lo[a, k], W_hi[a, k]
            for j in range(p):
                seed = 1.0 if j == n + a else 0.0
                gl[dst, j], gh[dst, j] = seed, seed
        elif op == COPY:
            vl[dst], vh[dst] = vl[a], vh[a]
            _sum_entries(gl, gh, dst, a, a, True, False, g_idx, g_ptr[dst], g_ptr[dst + 1])
            if second:
                _sum_entries(hl, hh, dst, a, a, True, False, h_idx, h_ptr[dst], h_ptr[dst + 1])
        elif op == ADD:
            vl[dst], vh[dst] = _fadd(vl[a], vh[a], vl[b], vh[b])
            _sum_entries(gl, gh, dst, a, b, has_g[a], has_g[b], g_idx, g_ptr[dst], g_ptr[dst + 1])
            if second and has_H[dst]:
                _sum_entries(
                    hl, hh, dst, a, b, has_H[a], has_H[b], h_idx, h_ptr[dst], h_ptr[dst + 1]
                )
        elif op == MUL:
            _mul_row(
                dst, a, b, second, has_g, has_H, g_idx[g_ptr[dst] : g_ptr[dst + 1]],
                h_idx[h_ptr[dst] : h_ptr[dst + 1]], vl, vh, gl, gh, hl, hh, tri_I, tri_J,
            )  # fmt: skip
        else:  # SIN, COS, POW of an error-dependent node
            _unary_row(
                op, dst, a, program[r, 4], program[r, 5], second, has_H,
                g_idx[g_ptr[dst] : g_ptr[dst + 1]], h_idx[h_ptr[dst] : h_ptr[dst + 1]],
                vl, vh, gl, gh, hl, hh, tri_I, tri_J,
            )  # fmt: skip
        c = program[r, 6]
        if store and c >= 0:  # the centre pass: keep the values at zero error
            sv_lo[c, k], sv_hi[c, k] = vl[dst], vh[dst]
            for j in range(p):
                sg_lo[c, j, k], sg_hi[c, j, k] = gl[dst, j], gh[dst, j]
        if tighten and c >= 0:
            _tighten(
                k, dst, c, second and has_H[dst], g_idx[g_ptr[dst] : g_ptr[dst + 1]],
                vl, vh, gl, gh, hl, hh, full,
                Z_lo, Z_hi, cv_lo, cv_hi, cg_lo, cg_hi,
            )  # fmt: skip


@numba.njit(cache=True)
def _mul_row(
    dst, a, b, second, has_g, has_H, g_pattern, h_pattern, vl, vh, gl, gh, hl, hh, tri_I, tri_J
):
    """Slot dst = a b (``dual.dual_mul``): the gradient entries ``g_pattern`` and, with
    ``second``, the Hessian triangle entries ``h_pattern``."""
    alo, ahi, blo, bhi = vl[a], vh[a], vl[b], vh[b]
    for j in g_pattern:
        if has_g[a] and has_g[b]:
            xl, xh = _fmul(alo, ahi, gl[b, j], gh[b, j])
            yl, yh = _fmul(blo, bhi, gl[a, j], gh[a, j])
            gl[dst, j], gh[dst, j] = _fadd(xl, xh, yl, yh)
        elif has_g[b]:
            gl[dst, j], gh[dst, j] = _fmul(alo, ahi, gl[b, j], gh[b, j])
        else:
            gl[dst, j], gh[dst, j] = _fmul(blo, bhi, gl[a, j], gh[a, j])
    if second and has_H[dst]:
        both_g = has_g[a] and has_g[b]
        for t in h_pattern:
            sl, sh = 0.0, 0.0
            if has_H[a] and has_H[b]:
                xl, xh = _fmul(alo, ahi, hl[b, t], hh[b, t])
                yl, yh = _fmul(blo, bhi, hl[a, t], hh[a, t])
                sl, sh = _fadd(xl, xh, yl, yh)
            elif has_H[b]:
                sl, sh = _fmul(alo, ahi, hl[b, t], hh[b, t])
            elif has_H[a]:
                sl, sh = _fmul(blo, bhi, hl[a, t], hh[a, t])
            if both_g:
                i, j = tri_I[t], tri_J[t]
                xl, xh = _fmul(gl[a, i], gh[a, i], gl[b, j], gh[b, j])
                yl, yh = _fmul(gl[a, j], gh[a, j], gl[b, i], gh[b, i])
                cl, ch = _fadd(xl, xh, yl, yh)
                if has_H[a] or has_H[b]:
                    sl, sh = _fadd(sl, sh, cl, ch)
                else:
                    sl, sh = cl, ch
            hl[dst, t], hh[dst, t] = sl, sh
    vl[dst], vh[dst] = _fmul(alo, ahi, blo, bhi)


@numba.njit(cache=True)
def _unary_row(
    op, dst, a, num, den, second, has_H, g_pattern, h_pattern, vl, vh, gl, gh, hl, hh, tri_I,
    tri_J,
):  # fmt: skip
    """Slot dst = f(a) for f sin, cos or x^(num / den) (``dual.dual_unary``): the gradient
    entries ``g_pattern`` and, with ``second``, the Hessian triangle entries ``h_pattern``."""
    ulo, uhi = vl[a], vh[a]
    if op == SIN:
        olo, ohi = interval_sin(ulo, uhi)
    elif op == COS:
        olo, ohi = interval_cos(ulo, uhi)
    else:
        olo, ohi = interval_power(ulo, uhi, num, den)
    f1l, f1h = elementary_derivative(op, 1, ulo, uhi, num, den)
    for j in g_pattern:
        gl[dst, j], gh[dst, j] = _fmul(f1l, f1h, gl[a, j], gh[a, j])
    if second:
        f2l, f2h = elementary_derivative(op, 2, ulo, uhi, num, den)
        for t in h_pattern:
            i, j = tri_I[t], tri_J[t]
            xl, xh = _fmul(gl[a, i], gh[a, i], gl[a, j], gh[a, j])
            sl, sh = _fmul(xl, xh, f2l, f2h)
            if has_H[a]:
                yl, yh = _fmul(f1l, f1h, hl[a, t], hh[a, t])
                sl, sh = _fadd(sl, sh, yl, yh)
            hl[dst, t], hh[dst, t] = sl, sh
    vl[dst], vh[dst] = olo, ohi


@numba.njit(cache=True)
def _tighten(
    k, dst, c, gradient, pattern, vl, vh, gl, gh, hl, hh, full, Z_lo, Z_hi, cv_lo, cv_hi,
    cg_lo, cg_hi,
):  # fmt: skip
    """dual.tighten: the value (and, with the Hessian, the gradient) intersected with
    its mean-value form about zero over the box Z. ``pattern``: the gradient entries that are
    not identically zero (the others, and the Hessian's outside them, are exactly 0, so they
    add nothing to the sums and stay 0)."""
    p = gl.shape[1]
    lo, hi = _dot_box(gl, gh, dst, np.arange(p), pattern, Z_lo, Z_hi, k)
    flo, fhi = _fadd(cv_lo[c, k], cv_hi[c, k], lo, hi)
    vl[dst], vh[dst] = _intersect(vl[dst], vh[dst], flo, fhi)
    if not gradient:
        return
    for i in pattern:
        lo, hi = _dot_box(hl, hh, dst, full[i], pattern, Z_lo, Z_hi, k)
        flo, fhi = _fadd(cg_lo[c, i, k], cg_hi[c, i, k], lo, hi)
        gl[dst, i], gh[dst, i] = _intersect(gl[dst, i], gh[dst, i], flo, fhi)


@numba.njit(cache=True, inline="always")
def _dot_box(xl, xh, row, columns, pattern, Z_lo, Z_hi, k):
    """``sum_{j in pattern} x[row, columns[j]] Z[j, k]`` for the intervals x and Z, each
    product rounded outward, the sum by ``dual.isum``'s bound ``(p + 2) eps sum |terms|``."""
    slack_factor = (Z_lo.shape[0] + 2) * _EPS
    sum_lo, sum_hi, mags = 0.0, 0.0, 0.0
    for j in pattern:
        t = columns[j]
        pl, ph = _fmul(xl[row, t], xh[row, t], Z_lo[j, k], Z_hi[j, k])
        sum_lo += pl
        sum_hi += ph
        mags += max(abs(pl), abs(ph))
    slack = slack_factor * mags
    return np.nextafter(sum_lo - slack, -np.inf), np.nextafter(sum_hi + slack, np.inf)


@numba.njit(cache=True)
def run_duals(
    program, has_g, has_H, g_ptr, g_idx, h_ptr, h_idx, reference_slots, reference_lo, reference_hi,
    E_lo, E_hi, W_lo, W_hi, Q_lo, Q_hi, tri_I, tri_J, full, second, tighten,
    Z_lo, Z_hi, cv_lo, cv_hi, cg_lo, cg_hi, store, sv_lo, sv_hi, sg_lo, sg_hi,
    outputs, og_lo, og_hi, oh_lo, oh_hi,
):  # fmt: skip
    """Runs ``program`` for every step k (the last axis of the inputs).

    Inputs: ``reference_lo/hi`` (len(reference_slots), K) the reference-only slots' values;
    ``E`` (n, K) the state error ``P^-1 y`` (whose gradient in y is the enclosure Q of
    ``P^-1``), ``W`` (d, K) the disturbance. With ``tighten``, every row with a tightened index
    c is intersected with its mean-value form over the box ``Z`` (p, K) of (y, w), about the
    centre pass's values ``cv`` (c, K) and gradients ``cg`` (c, p, K) (every tightened row
    depends on e or w, so has a gradient). With ``store``, those values and gradients are
    written to ``sv``, ``sg``.
    ``g_idx[g_ptr[s] : g_ptr[s + 1]]`` and ``h_idx[h_ptr[s] : h_ptr[s + 1]]``: the gradient
    entries and Hessian triangle entries of slot s that are not identically zero (its
    structural pattern); only those are computed.
    Outputs: the gradients ``og`` (len(outputs), p, K) and, with ``second``, the Hessian
    triangles ``oh`` (len(outputs), p (p + 1) / 2, K) of the ``outputs`` slots (zero where a
    slot has none)."""
    num_slots = has_g.shape[0]
    p, num_tri, K = og_lo.shape[1], tri_I.shape[0], E_lo.shape[1]
    vl, vh = np.zeros(num_slots), np.zeros(num_slots)
    gl, gh = np.zeros((num_slots, p)), np.zeros((num_slots, p))
    rows_H = num_slots if second else 1
    hl, hh = np.zeros((rows_H, num_tri)), np.zeros((rows_H, num_tri))
    for k in range(K):
        for q in range(reference_slots.shape[0]):
            s = reference_slots[q]
            vl[s], vh[s] = reference_lo[q, k], reference_hi[q, k]
        _step(
            k, program, has_g, has_H, g_ptr, g_idx, h_ptr, h_idx, second, tighten,
            vl, vh, gl, gh, hl, hh, E_lo, E_hi, W_lo, W_hi, Q_lo, Q_hi, tri_I, tri_J, full,
            Z_lo, Z_hi,
            cv_lo, cv_hi, cg_lo, cg_hi, store, sv_lo, sv_hi, sg_lo, sg_hi,
        )  # fmt: skip
        for o in range(outputs.shape[0]):
            s = outputs[o]
            for j in range(p):
                if has_g[s]:
                    og_lo[o, j, k], og_hi[o, j, k] = gl[s, j], gh[s, j]
                else:
                    og_lo[o, j, k], og_hi[o, j, k] = 0.0, 0.0
            if second:
                for t in range(num_tri):
                    if has_H[s]:
                        oh_lo[o, t, k], oh_hi[o, t, k] = hl[s, t], hh[s, t]
                    else:
                        oh_lo[o, t, k], oh_hi[o, t, k] = 0.0, 0.0
