"""Shape coordinates of a step's error set: ``y = T^-1 e`` with ``T`` from the zonotope's
shape ``G G'``, in which the set is nearly a box, so that quadratics over the set
(``quadratic_in_shape_coordinates``: the Lagrange remainder, the guards' second-order form)
do not combine correlated errors as if they were independent."""

from __future__ import annotations

import numba
import numpy as np

from drake_funnels.funnels.arithmetic.interval_arithmetic import Interval
from drake_funnels.funnels.interval.config import UNIT_ROUNDOFF as _U


def shape_coordinates(c, G, step_box, W, n):
    """Coordinates y = T^-1 e in which the step's error set (zonotope c + G beta plus the
    step's motion box, hull 0) is nearly a box, T from the zonotope's shape G G'. Returns
    (Tf, yz, delta, zz): Tf = blockdiag(T, I) acting on z = (e, w), the box yz of (y, w), the
    bound delta on the residual e - T y of the computed inverse, and yz's outer products."""
    return shape_with_box(shape_basis(c, G, n), step_box, W, n)


def shape_basis(c, G, n, fixed=None) -> dict:
    """The part of ``shape_coordinates`` that depends on the zonotope only; ``fixed``: the
    ``(T, T^-1)`` of an earlier basis to use instead of the zonotope's own."""
    if fixed is None:
        lam, V = np.linalg.eigh(G @ G.T + 1e-24 * np.eye(n))
        scale = np.sqrt(np.maximum(lam, 1e-24))
        T = V * scale[None, :]
        Tinv = (V / scale[None, :]).T
    else:
        T, Tinv = fixed
    cy, abs_Gy, resid, magnitude = _generator_sums(
        np.ascontiguousarray(T), np.ascontiguousarray(Tinv), G, np.ascontiguousarray(c)
    )
    return {
        "T": T,
        "Tinv": Tinv,
        "abs_T": np.abs(T),
        "abs_Tinv": np.abs(Tinv),
        "cy": cy,
        "abs_Gy": abs_Gy,
        "m": G.shape[1],
        "resid": resid,
        "inverse_resid": np.abs(np.eye(n) - T @ Tinv),
        "magnitude": magnitude,
    }


def _generator_sums(T, Tinv, G, c):
    """``cy = T^-1 c`` and, with ``Gy = T^-1 G`` (as computed), ``sum_j |Gy_j|``,
    ``sum_j |G_j - T Gy_j| + |c - T cy|`` and ``sum_j |G_j| + |c|`` (floating point;
    ``shape_with_box`` adds the bound on their rounding, which holds for any order of
    summation). The products by BLAS, the sums in one compiled pass (numpy's would make
    three temporaries the size of G)."""
    Gy = Tinv @ G
    cy = Tinv @ c
    abs_Gy, resid, magnitude = _row_sums(G, Gy, T @ Gy)
    return cy, abs_Gy, resid + np.abs(c - T @ cy), magnitude + np.abs(c)


@numba.njit(cache=True)
def _row_sums(G, Gy, TGy):
    """Per row a: ``sum_j |Gy[a, j]|``, ``sum_j |G[a, j] - TGy[a, j]|``, ``sum_j |G[a, j]|``."""
    n, m = G.shape
    abs_Gy, resid, magnitude = np.zeros(n), np.zeros(n), np.zeros(n)
    for a in range(n):
        s1, s2, s3 = 0.0, 0.0, 0.0
        for j in range(m):
            s1 += abs(Gy[a, j])
            s2 += abs(G[a, j] - TGy[a, j])
            s3 += abs(G[a, j])
        abs_Gy[a], resid[a], magnitude[a] = s1, s2, s3
    return abs_Gy, resid, magnitude


def shape_with_box(basis: dict, step_box, W, n):
    """``shape_coordinates`` from its ``shape_basis`` and the step's box."""
    p = n + len(W.lo)
    cy, abs_Gy = basis["cy"], basis["abs_Gy"]
    ry = (abs_Gy + basis["abs_Tinv"] @ step_box) * (1 + (basis["m"] + 4) * 2 * _U) + 1e-300
    resid = (
        basis["resid"]
        + basis["inverse_resid"] @ step_box
        + 4 * (n + 2) * _U * (basis["abs_T"] @ (abs_Gy + np.abs(cy) + ry) + basis["magnitude"])
        + 1e-300
    )
    yz = Interval(
        np.concatenate([np.minimum(cy - ry, 0.0), W.lo]),
        np.concatenate([np.maximum(cy + ry, 0.0), W.hi]),
    )
    Tf = np.eye(p)
    Tf[:n, :n] = basis["T"]
    delta = np.concatenate([resid, np.zeros(p - n)])
    return Tf, yz, delta, outer_interval(yz)


def quadratic_in_shape_coordinates(H_lo, H_hi, shape) -> Interval:
    """Encloses z' H z / 2 (one value per component of H: (m, p, p)) over the step's error
    set, evaluated in the shape coordinates of ``shape_coordinates`` so that correlated errors
    are not combined as if independent; the inverse's residual enters as cross terms."""
    Tf, yz, delta, zz = shape
    p = H_lo.shape[-1]
    Hc, Hr = 0.5 * (H_lo + H_hi), 0.5 * (H_hi - H_lo)
    absTf = np.abs(Tf)
    Hy_c = Tf.T @ Hc @ Tf  # broadcast over the components
    Hy_r = absTf.T @ (Hr + 4 * (p + 2) * _U * (np.abs(Hc) + Hr)) @ absTf + 1e-300
    quad = Interval(Hy_c - Hy_r, Hy_c + Hy_r) * zz[None]
    q_lo, q_hi = quad.lo.sum(axis=(1, 2)), quad.hi.sum(axis=(1, 2))
    Hmag = np.maximum(np.abs(H_lo), np.abs(H_hi))
    cross = (Hmag @ (2 * (absTf @ yz.mag) + delta)) @ delta
    slack = p * p * 2 * _U * np.maximum(np.abs(q_lo), np.abs(q_hi)) + 1e-300
    return Interval(0.5 * (q_lo - slack - cross), 0.5 * (q_hi + slack + cross))


def outer_interval(v: Interval) -> Interval:
    """Interval enclosure of z_j z_k for z in the box v (squares are non-negative)."""
    a = v.lo[:, None] * v.lo[None, :]
    b = v.lo[:, None] * v.hi[None, :]
    c = v.hi[:, None] * v.lo[None, :]
    d = v.hi[:, None] * v.hi[None, :]
    lo = np.minimum(np.minimum(a, b), np.minimum(c, d))
    hi = np.maximum(np.maximum(a, b), np.maximum(c, d))
    diag = np.arange(len(v.lo))
    lo[diag, diag] = np.where((v.lo <= 0) & (v.hi >= 0), 0.0, lo[diag, diag])
    return Interval(np.nextafter(lo, -np.inf), np.nextafter(hi, np.inf))
