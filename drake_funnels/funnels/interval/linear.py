"""Linear algebra of the linearised step, with rigorous error bounds: the exponential
``e^{A h}`` (``expm_enclosure``), how an input over a step enters the next error set
(``input_maps``, ``variation_bound``), the motion within a step (``within_step_bounds``) and
the set over a step (``step_set``), and the first-order effect of a linearisation that varies
along the step (``linearisation_in_time``). The matrices come in batches, one per step:
``A``: (K, n, n)."""

from __future__ import annotations

import numpy as np
from scipy.linalg import matrix_balance

from drake_funnels.funnels.error_dynamics.base import ErrorDynamics
from drake_funnels.funnels.interval.config import UNIT_ROUNDOFF as _U
from drake_funnels.funnels.interval.evaluation import point_stack
from drake_funnels.funnels.interval.reference import rho_points
from drake_funnels.primitives.base import MotionPrimitive


def _balancing_ratio(M: np.ndarray) -> np.ndarray:
    """``D_i / D_j`` (K, n, n) for the diagonal similarities ``D^-1 M_k D`` that balance a
    batch M (``scipy.linalg.matrix_balance``; powers of two, so dividing by it is exact)."""
    scale = np.ones(M.shape[:-1])
    for k in range(M.shape[0]):
        _, (scale[k], _) = matrix_balance(M[k], permute=False, separate=True)
    return scale[:, :, None] / scale[:, None, :]


def expm_enclosure(A: np.ndarray, t: float, order: int) -> tuple[np.ndarray, np.ndarray]:
    """exp(A t) for a batch A (K, n, n): (value, elementwise error bound).

    Each ``A t`` is first balanced by a diagonal similarity ``D^-1 (A t) D`` with powers of two
    (``scipy.linalg.matrix_balance``; exact in floating point), which keeps badly scaled
    closed loops (e.g. a quadrotor's fast attitude states) inside the series' radius. Truncated
    Taylor series on the balanced matrix; the truncation error is bounded in the infinity norm
    by ``a^(p+1) / (p+1)! / (1 - a / (p+2))``, ``a = ||D^-1 A t D||_inf``, the floating-point
    error of the series by ``(p + n + 2) u`` times the series of ``|D^-1 A t D|``; both are
    mapped back through the (exact) scaling.
    """
    M = A * t
    n = A.shape[-1]
    ratio = _balancing_ratio(M) if np.abs(M).sum(axis=-1).max() >= 0.5 else np.ones_like(M)
    M = M / ratio  # D^-1 M D
    eye = np.broadcast_to(np.eye(n), A.shape)
    term = eye.copy()
    value = eye.copy()
    absterm = eye.copy()
    absval = eye.copy()
    absM = np.abs(M)
    for i in range(1, order + 1):
        term = term @ M / i
        value = value + term
        absterm = absterm @ absM / i
        absval = absval + absterm
    a = np.abs(M).sum(axis=-1).max(axis=-1)
    p = order
    if np.any(a >= p + 2):
        raise ValueError("time step too large for the exponential enclosure")
    fact = float(np.prod(np.arange(1, p + 2, dtype=float)))
    trunc = a ** (p + 1) / fact / (1.0 - a / (p + 2))
    err = trunc[:, None, None] * np.ones_like(value) + (p + n + 4) * _U * absval * 2
    return value * ratio, err * ratio


def input_maps(A, h: float, pieces: int, order: int):
    """How an input ``v(s)`` over step ``[0, h]`` enters: ``int_0^h e^{A (h-s)} v(s) ds`` lies in
    ``sum_q maps[:, q] int_{piece q} v ds`` plus a box ``h vary |v|``, for any measurable ``v``
    bounded by ``|v|`` (``maps``: (K, pieces, n, n), ``e^{A (h - s_q)}`` at the midpoints
    ``s_q`` of the ``pieces`` equal pieces; ``vary``: (K, n, n)). Over piece q,
    ``e^{A (h-s)} = e^{A lead_q} e^{A (end_q - s)}`` with ``lead_q = h - end_q``; the second
    factor's variation about its midpoint value is :func:`variation_bound` of the piece, the
    first is bounded by its enclosure, and the products' enclosure errors are added."""
    sub = h / pieces
    mid_map, mid_err = expm_enclosure(A, 0.5 * sub, order)  # e^{A sub/2}
    V_sub = variation_bound(A, mid_map, mid_err, sub, order)
    n = A.shape[-1]
    maps, total = [], np.zeros_like(A)
    for q in range(pieces):
        lead = (pieces - q - 1) * sub
        if lead == 0.0:
            maps.append(mid_map)
            total = total + V_sub
            continue
        value, err = expm_enclosure(A, lead + 0.5 * sub, order)
        lead_map, lead_err = expm_enclosure(A, lead, order)
        abs_lead = np.abs(lead_map) + lead_err  # >= |e^{A lead}|
        maps.append(value)
        total = total + (abs_lead @ (V_sub + mid_err)) * (1 + 4 * (n + 2) * _U) + err
    vary = np.nextafter((total / pieces) * (1 + 4 * (pieces + 2) * _U) + 1e-300, np.inf)
    return np.stack(maps, axis=1), vary


def variation_bound(A, Phi_half, Phi_half_err, h: float, order: int) -> np.ndarray:
    """``V`` (K, n, n) with ``int_0^h |e^{A (h - s)} - Phi_half| ds <= h V`` entrywise, for
    ``Phi_half`` the computed ``e^{A h/2}`` (error ``Phi_half_err``): the variation of the
    step's input map, which ``propagate`` adds as a box ``h V |v|`` for inputs ``|v|``.

    ``|e^{A (h-s)} - e^{A h/2}| <= |e^{A h/2}| (e^{|A| |s - h/2|} - I)``, whose mean over the
    step is ``S = sum_{j >= 1} X^j / (j + 1)!`` with ``X = |A| h / 2`` (half the pointwise
    bound ``e^X - I`` at the step's ends, to first order). ``S`` is summed to ``order`` terms
    (all non-negative, rounding inflated), its tail bounded by ``X^(order+1) e^X / (order+2)!``
    with ``e^X`` enclosed by :func:`expm_enclosure`."""
    n = A.shape[-1]
    X = np.abs(A) * (0.5 * h)
    if not np.all(np.isfinite(X)):
        raise ValueError("the linearisation has non-finite entries")
    eX, eX_err = expm_enclosure(np.abs(A), 0.5 * h, order)
    term = np.broadcast_to(np.eye(n), A.shape).copy()
    total = np.zeros_like(X)
    for j in range(1, order + 1):
        term = term @ X / (j + 1)  # X^j / (j + 1)!
        total = total + term
    power = term @ X / (order + 2)  # X^(order+1) / (order+2)!
    tail = power @ (eX + eX_err)
    # Every operation above is on non-negative numbers: term j is computed to a relative
    # (j + 1)(n + 2) u (X itself, then a product of n terms and a division per power), the
    # tail to (order + 3)(n + 2) u, their sum to (order + 2) u more.
    mean = (total + tail) * (1 + 2 * (order + 4) * (n + 3) * _U) + 1e-300
    absPhi = np.abs(Phi_half) + Phi_half_err  # >= |e^{A h/2}|
    vary = (absPhi @ mean) * (1 + 4 * (n + 2) * _U) + Phi_half_err
    return np.nextafter(vary, np.inf)


def within_step_bounds(A: np.ndarray, h: float, order: int):
    """``(E, U)``, entrywise bounds for s in [0, h] on a step's motion (``A``: (K, n, n)):
    ``|e^{A s} - I - (s / h)(e^{A h} - I)| <= E`` and ``|e^{A s}| <= U``. In the balanced
    coordinates of ``expm_enclosure`` (``B = D^-1 A D``, D powers of two) the series terms of
    order j >= 2 differ by at most ``h^j |B|^j / j!``, so ``E = D (e^{|B| h} - I - h |B|)
    D^-1`` and ``U = D e^{|B| h} D^-1`` (balancing keeps these near the true sizes)."""
    n = A.shape[-1]
    ratio = _balancing_ratio(A * h)
    absB = np.abs(A / ratio)
    value, err = expm_enclosure(absB, h, order)
    U = np.nextafter((value + err) * (1 + 4 * _U), np.inf)
    E = U - np.eye(n) - h * absB
    E = np.maximum(np.nextafter(E + (n + 4) * _U * (U + h * absB + 1.0), np.inf), 0.0)
    return E * ratio, U * ratio


def step_set(c, G, Phi, Phi_err, within_step, i, h):
    """The error set over step i, ``e(s) = e^{A s} e_k + int_0^s e^{A (s-u)} v(u) du`` for s
    in [0, h] and ``e_k`` in the zonotope (c, G), as a zonotope with a box:
    ``e^{A s} = (I + Phi) / 2 + lambda (Phi - I) / 2 + D(s)``, lambda in [-1, 1],
    ``|D| <= E + Phi_err`` (``within_step_bounds``; ``lambda beta_j`` are new factors); the
    integral lies in ``h U |v|``. Returns (centre, generators, box, hU): the box without the
    integral, which ``step_box(box, hU, v_mag)`` adds for ``|v| <= v_mag`` (``v = B w + l``,
    the disturbance and the linearisation remainder over the step's tube)."""
    E, U = within_step
    n = len(c)
    eye = np.eye(n)
    plus, minus = 0.5 * (eye + Phi), 0.5 * (Phi - eye)
    centre = plus @ c
    generators = np.hstack([plus @ G, minus @ G, (minus @ c)[:, None]])
    mag = np.abs(c) + np.abs(G).sum(axis=1)
    box = (
        (E[i] + Phi_err) @ mag
        + (n + 4) * 2 * _U * ((np.abs(Phi) + eye) @ mag)  # rounding of the products
        + 1e-300
    )
    return centre, generators, np.nextafter(box * (1 + 8 * _U), np.inf), h * U[i]


def step_box(box, hU, v_mag):
    """The step set's box with the integral ``h U v_mag`` added, rounded up."""
    n = len(box)
    return np.nextafter((box + hU @ v_mag) * (1 + 4 * (n + 2) * _U), np.inf)


def linearisation_in_time(
    ed: ErrorDynamics, primitive: MotionPrimitive, times: np.ndarray, A: np.ndarray, order: int
):
    """The time-varying linearisation ``A + (t - t_mid) A1`` of each step and its exact
    first-order effect: ``(A1, C, C_err, AB_time)``, with A1 (K, n, n) the secant of the
    Jacobian ``d F / d e`` at (0, 0, rho) between the step's ends (any matrix is sound: what
    it misses stays in the remainder), ``C = int_0^h e^{A (h - s)} A1 (s - h/2) e^{A s} ds``
    enclosed (``|C - C_exact| <= C_err``) from the exponential of the block matrix
    ``[[A, A1, 0], [0, A, I], [0, 0, A]]`` (Van Loan), and ``AB_time = (h/2) [A1, 0]``
    (the linearisation's change over half a step, in the remainder model's ``tau``)."""
    n, d, k = ed.n, ed.d, ed.k
    num_steps = len(times) - 1
    h = float(times[1] - times[0])
    rho = rho_points(primitive, times, k)
    cols = [rho[:, j] for j in range(2 * k)]
    J = point_stack(ed.jac_ew_point(*[0.0] * n, *[0.0] * d, *cols), num_steps + 1)
    A1 = (J[1:, :, :n] - J[:-1, :, :n]) / h
    eye = np.broadcast_to(np.eye(n), A.shape)
    block = np.zeros((num_steps, 3 * n, 3 * n))
    block[:, :n, :n] = block[:, n : 2 * n, n : 2 * n] = block[:, 2 * n :, 2 * n :] = A
    block[:, :n, n : 2 * n] = A1
    block[:, n : 2 * n, 2 * n :] = eye
    E, E_err = expm_enclosure(block, h, order)
    E12, E13 = E[:, :n, n : 2 * n], E[:, :n, 2 * n :]
    C = E13 - (0.5 * h) * E12
    C_err = E_err[:, :n, 2 * n :] + 0.5 * h * E_err[:, :n, n : 2 * n]
    C_err = np.nextafter(
        (C_err + 4 * _U * (np.abs(E13) + 0.5 * h * np.abs(E12))) * (1 + 4 * _U), np.inf
    )
    AB_time = np.zeros((num_steps, n, n + d))
    AB_time[:, :, :n] = (0.5 * h) * A1
    return A1, C, C_err, AB_time
