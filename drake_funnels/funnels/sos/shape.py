"""The funnel's shape P(t): the closed loop's Lyapunov (ellipsoidal reachability) ODE along
the nominal, and the search of its diagonal weight W against the linearisation's exact
reachable box.

``P' = A P + P A' + sum_j (pi_j P + gamma_j^2 b_j b_j' / pi_j)``,
``pi_j = sqrt(gamma_j^2 b_j' W b_j / tr(W P))``; ``A, B = [b_j]`` the Jacobians of the error
dynamics at ``e = w = 0``, ``gamma`` the disturbance bound; times in s.
"""

from __future__ import annotations

import numpy as np


def shape_rhs(P, A, B, gamma, weights):
    """P' of the ellipsoidal-reachability Lyapunov equation with weight W = diag(weights).

    Batched: P (..., n, n), A (n, n), B (n, d), weights (..., n)."""
    trace = np.einsum("...i,...ii->...", weights, P)
    q = (gamma[None, :] * B) ** 2  # (n, d): diagonal of gamma_j^2 b_j b_j'
    pi = np.sqrt(np.maximum(weights @ q, 1e-300) / trace[..., None])  # (..., d)
    AP = A @ P
    Pdot = AP + np.swapaxes(AP, -1, -2) + pi.sum(-1)[..., None, None] * P
    Pdot = Pdot + np.einsum("ij,...j,kj->...ik", B, gamma**2 / pi, B)
    return 0.5 * (Pdot + np.swapaxes(Pdot, -1, -2))


def integrate_shape(P0, A3, B3, gamma, weights, h):
    """RK4 of the shape ODE on steps of h [s]; A3, B3 (K, 3, ...) at each step's start, middle
    and end. ``weights`` (n,) or a batch (M, n): returns (K+1, n, n) or (K+1, M, n, n)."""
    K = A3.shape[0]
    P = np.empty((K + 1, *np.shape(weights)[:-1], *P0.shape))
    P[0] = P0
    for i in range(K):
        p = P[i]
        k1 = shape_rhs(p, A3[i, 0], B3[i, 0], gamma, weights)
        k2 = shape_rhs(p + 0.5 * h * k1, A3[i, 1], B3[i, 1], gamma, weights)
        k3 = shape_rhs(p + 0.5 * h * k2, A3[i, 1], B3[i, 1], gamma, weights)
        k4 = shape_rhs(p + h * k3, A3[i, 2], B3[i, 2], gamma, weights)
        P[i + 1] = p + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return P


def expm_series(M: np.ndarray, terms: int = 16) -> np.ndarray:
    """Batched matrix exponential (..., n, n): Taylor series after scaling and squaring
    (floating point, not an enclosure)."""
    norm = np.abs(M).sum(-1).max()
    squarings = max(0, int(np.ceil(np.log2(max(norm, 1e-300) / 0.25))))
    X = M / 2.0**squarings
    term = np.broadcast_to(np.eye(M.shape[-1]), M.shape).copy()
    out = term.copy()
    for i in range(1, terms + 1):
        term = term @ X / i
        out = out + term
    for _ in range(squarings):
        out = out @ out
    return out


def linear_reachable_half_widths(A, B, gamma, P0, rho0, h) -> np.ndarray:
    """Half widths (K+1, n) of the exact reachable box of the linearisation
    e' = A_k e + B_k w on steps of h (A, B at each step's middle), from {e'P0^-1 e <= rho0}:
    support functions through the state-transition matrices (midpoint rule for the
    disturbance integral). An estimate for the shape search, not an enclosure."""
    K, n = A.shape[0], A.shape[1]
    phi = expm_series(A * h)
    half = expm_series(A * h / 2)
    psi = np.empty((K + 1, n, n))
    psi[0] = np.eye(n)
    for i in range(K):
        psi[i + 1] = phi[i] @ psi[i]
    inv = np.linalg.inv(psi)
    # Phi(t_m, t_i + h/2) b_j = psi_m psi_{i+1}^-1 half_i B_i
    gain = np.einsum("iab,ibc,icd->iad", inv[1:], half, B)  # (K, n, d)
    contrib = np.abs(np.einsum("mab,ibd->miad", psi, gain)) @ gamma  # (K+1, K, n)
    mask = np.arange(K)[None, :] < np.arange(K + 1)[:, None]
    dist = h * np.sum(contrib * mask[..., None], axis=1)
    init = np.sqrt(rho0 * np.einsum("mab,bc,mac->ma", psi, P0, psi))
    return init + dist


def search_shape_weights(A3, B3, gamma, P0, rho0, h, A_mid, B_mid, rounds: int = 3) -> tuple:
    """Log-weights of W (first fixed at 0) minimising
    max_i (max_t ellipsoid box_i / max_t linear reachable box_i), by batched grid search on
    a coarse grid, refined ``rounds`` times around the best. Returns (log_weights, objective)."""
    n = P0.shape[0]
    target = linear_reachable_half_widths(A_mid, B_mid, gamma, P0, rho0, h).max(axis=0)
    centre, span = np.zeros(n - 1), 4.0
    best_value = np.inf
    for _ in range(rounds):
        axes = [np.linspace(c - span, c + span, 7) for c in centre]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, n - 1)
        logw = np.concatenate([np.zeros((len(grid), 1)), grid], axis=1)
        P = integrate_shape(P0, A3, B3, gamma, np.exp(logw), h)  # (K+1, M, n, n)
        box = np.sqrt(rho0 * np.diagonal(P, axis1=-2, axis2=-1)).max(axis=0)  # (M, n)
        value = np.max(box / target, axis=1)
        j = int(np.argmin(value))
        if value[j] < best_value:
            best_value, centre = float(value[j]), grid[j]
        span /= 3.0
    return np.concatenate([[0.0], centre]), best_value
