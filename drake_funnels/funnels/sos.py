"""The SOS / Lyapunov funnel method (``method="sos"``): sampled in time, Taylor-truncated.

In error coordinates ``e = x - x_nom(t)`` (``x_nom`` from the primitive's reference through
``nominal_map``; state units m, m, rad for the car) the closed loop reads
``e' = F(e, w, rho(t))``, ``rho = (r, r')``. The funnel is the time-varying ellipsoid

    E(t) = {e : e' P(t)^-1 e <= rho(t)},   V(e, t) = e' S(t) e,  S = P^-1.

Shape. ``P`` solves the closed loop's Lyapunov (ellipsoidal reachability) differential equation
along the nominal, ``P' = A P + P A' + sum_j (pi_j P + gamma_j^2 b_j b_j' / pi_j)`` with
``A, B = [b_j]`` the Jacobians of ``F`` at ``e = w = 0`` and
``pi_j = sqrt(gamma_j^2 b_j' W b_j / tr(W P))`` (the rate that minimises ``d tr(W P)/dt``).
For the linearisation with ``rho = 1`` this is an exact invariant; the diagonal weight ``W``
(the scaling of the shape) is searched by Nelder-Mead to minimise, over state dimensions, the
ratio between the ellipsoid's box and the linearisation's exact reachable box (support
functions through the state-transition matrices): that is what makes the boxes tight, ``rho``
only absorbs the nonlinearity.

Level. At every certificate sample ``t_c`` (every ``certificate_stride`` output steps) one SDP
(``MathematicalProgram``, ``AddSosConstraint`` with an explicit ``MonomialBasis``, Clarabel by
default) finds the smallest rate ``sigma = rho'/rho`` such that, in normalised coordinates
``e = sqrt(rho) L y`` (``P = L L'``), ``w = diag(gamma) v``,

    sigma - V'(y, v)/rho - lambda(y) (1 - y'y) - sum_j mu_j (1 - v_j^2) - eps m'm   is SOS,

with ``V'`` built from the order-``taylor_order`` Taylor expansion of ``F`` in ``e``
(``pydrake.symbolic.TaylorExpand``) at ``rho(t_c)``; ``lambda`` free (degree 2), ``mu_j >= 0``
(the S-procedure for the disturbance box); ``rho`` is fixed at the sample, so the program is
linear. ``rho`` then grows as ``rho(t) = rho(t_c) exp(sigma_c (t - t_c))`` up to the next sample.
When ``F`` is affine in ``w`` with a ``B`` that does not depend on ``e`` (the car), ``w`` enters
the basis only linearly (13 monomials for 3 states); otherwise the full degree-2 basis in
``(y, v)`` is used with SOS multipliers ``mu_j(y, v)``.

Gaps closed, as far as they go:

* Taylor remainder: the Lagrange remainder of order ``taylor_order + 1`` is bounded by interval
  arithmetic over the ellipsoid's box and the reference enclosed over the certificate interval,
  and enters the rate as ``2 sqrt(delta' |S| delta / rho)`` (Cauchy-Schwarz on ``2 e'S delta``).
* SDP tolerance: after each solve the Gram matrix ``Q`` of the identity ``p = m'Qm`` is
  checked: with the coefficient residual ``r = p - m'Qm`` written as a symmetric matrix ``R``,
  ``lambda_min(Q) + eps >= ||R||_F`` proves ``p + eps m'm = m'(Q + eps I + R) m`` SOS
  (``mu_j`` clipped at 0 first). The check is in floating point (errors ~1e-15, not bounded).
  A sample whose Gram matrix misses it is solved again with 10x, then 100x the margin.
* Between samples: at every output grid time the exact (not Taylor) ``V'`` is evaluated on
  sampled boundary points and every disturbance corner and compared with the rate in use;
  ``metadata["between_samples"]`` records the smallest slack and the count of violations.
  This is a falsification check, not a proof.
* The steering clip (any min/max) is proved inactive over every output interval by interval
  arithmetic (``interval.check_guards``), over the box of the ellipsoids at both ends.

Gaps that remain (``soundness`` says so): the SOS condition holds only at the certificate
samples; ``rho`` between samples is an exponential interpolation; the box over an output
interval is the hull of the ellipsoids' boxes at both ends (plus the nominal's rigorous
enclosure over the interval), not an enclosure of the ellipsoids in between; the remainder
bound assumes the error at the sample lies in the ellipsoid's box.
"""

from __future__ import annotations

import hashlib
import itertools
import math
import os
import time as _time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import sympy
from pydrake.solvers import (
    ClarabelSolver,
    CsdpSolver,
    MathematicalProgram,
    ScsSolver,
    SolverOptions,
)
from pydrake.symbolic import (
    Expression,
    Monomial,
    MonomialBasis,
    Polynomial,
    TaylorExpand,
    Variable,
    Variables,
    from_sympy,
    to_sympy,
)

from drake_funnels.funnels import interval
from drake_funnels.funnels.arithmetic.interval_arithmetic import LAMBDIFY_MODULE, Interval
from drake_funnels.funnels.funnel import Funnel
from drake_funnels.funnels.library import FunnelLibrary, NotComposableError
from drake_funnels.funnels.reference_enclosure import enclose_reference
from drake_funnels.funnels.sets import Box, Ellipsoid
from drake_funnels.funnels.validation import (
    check_funnel_problem,
    check_nominal_follows_reference,
    nominal_expressions,
)
from drake_funnels.primitives.base import MotionPrimitive, PrimitiveLibrary
from drake_funnels.rollouts.disturbances import check_bound
from drake_funnels.systems.symbolic_dynamics import ClosedLoopDynamics

SOUNDNESS = (
    "sos (not rigorous): time-varying quadratic Lyapunov funnel; the SOS condition is imposed "
    "only at certificate samples (rho interpolated exponentially between them), on the "
    "dynamics Taylor-truncated in the error (the Lagrange remainder is bounded by interval "
    "arithmetic and added to the rate), SDPs solved to a tolerance (each Gram matrix checked "
    "PSD beyond its coefficient residual after the solve); the box over an output interval is "
    "the hull of the ellipsoids' boxes at its two ends plus the nominal's enclosure (sampled); "
    "the exact dynamics are checked between samples on sampled boundary points only; min/max "
    "branches proved inactive by interval arithmetic."
)

_SOLVERS = {"clarabel": ClarabelSolver, "scs": ScsSolver, "csdp": CsdpSolver}


class SosCertificateError(RuntimeError):
    """An SDP failed, or its Gram matrix did not pass the post-solve PSD check."""


@dataclass(frozen=True)
class SosFunnelConfig:
    """Settings of the SOS method.

    Attributes:
        step: output grid step [s] (the funnel's interval boxes).
        certificate_stride: output steps per SDP sample (the certificate step is
            ``step * certificate_stride`` [s]).
        taylor_order: order of the Taylor expansion of the error dynamics in e.
        solver: "clarabel", "scs" or "csdp".
        gram_margin: eps of the strict SOS margin ``eps m'm`` (normalised units).
        search_shape: search the diagonal weight W of the shape ODE (else W = I).
        shape_weights: fixed log-weights (n,) of W when not searching (None: zeros).
        check_points: boundary points per output time of the between-samples check.
        seed: seed of those points.
    """

    step: float = 1.0 / 256.0
    certificate_stride: int = 4
    taylor_order: int = 3
    solver: str = "clarabel"
    gram_margin: float = 1e-6
    search_shape: bool = True
    shape_weights: tuple | None = None
    check_points: int = 64
    seed: int = 0

    def __post_init__(self):
        def real(value) -> bool:
            return isinstance(value, int | float | np.integer | np.floating) and not isinstance(
                value, bool
            )

        def count(name: str, minimum: int) -> None:
            value = getattr(self, name)
            if not (real(value) and isinstance(value, int | np.integer) and value >= minimum):
                raise ValueError(
                    f"SosFunnelConfig.{name} must be an integer >= {minimum}, got {value!r}"
                )

        if not (real(self.step) and np.isfinite(self.step) and self.step > 0):
            raise ValueError(f"SosFunnelConfig.step must be positive, got {self.step!r}")
        count("certificate_stride", 1)
        count("taylor_order", 1)
        count("check_points", 0)
        count("seed", 0)
        if self.solver not in _SOLVERS:
            raise ValueError(f"unknown solver {self.solver!r}; available: {sorted(_SOLVERS)}")
        if not (real(self.gram_margin) and np.isfinite(self.gram_margin) and self.gram_margin > 0):
            margin = self.gram_margin
            raise ValueError(
                f"SosFunnelConfig.gram_margin must be positive and finite, got {margin!r}"
            )
        if not isinstance(self.search_shape, bool | np.bool_):
            raise ValueError(
                f"SosFunnelConfig.search_shape must be a bool, got {self.search_shape!r}"
            )
        if self.shape_weights is not None:
            w = np.asarray(self.shape_weights, dtype=float)
            if w.ndim != 1 or w.size == 0 or not np.all(np.isfinite(w)):
                raise ValueError(
                    "SosFunnelConfig.shape_weights must be None or a vector of finite "
                    f"log-weights, got {self.shape_weights!r}"
                )


# --------------------------------------------------------------------------------------
# Symbolic preparation
# --------------------------------------------------------------------------------------
@dataclass
class SosErrorDynamics:
    """e' = F(e, w, rho) in Drake and numpy form, with what the method needs.

    Attributes:
        n, d, k: numbers of states, disturbances and reference entries.
        e, w, r, rdot: Drake variables of F (``F`` is in these).
        F: (n,) Drake ``Expression`` (smooth branch of every min/max).
        constant_input: True when dF/dw depends on neither e nor w (then ``B(rho)``).
        jac_point: (e, w, r, rdot) -> (n, n + d) Jacobian, numpy.
        f_point: (e, w, r, rdot) -> (n,) F, numpy, broadcasting.
        nominal_point, nominal_interval: x_nom(r), numpy and interval.
        remainder_interval: (e, w, r, rdot) intervals -> derivatives of order
            ``taylor_order + 1`` (list per component, one per multi-index).
        multi_indices: those multi-indices (over z = e, or (e, w) if not constant_input).
        guards: min/max branches (``interval.Guard``), proved by ``interval.check_guards``.
    """

    n: int
    d: int
    k: int
    taylor_order: int
    e: np.ndarray
    w: np.ndarray
    r: np.ndarray
    rdot: np.ndarray
    F: np.ndarray
    constant_input: bool
    jac_point: Callable
    f_point: Callable
    nominal_point: Callable
    nominal_interval: Callable
    remainder_interval: Callable
    multi_indices: list
    guards: list = field(default_factory=list)


def prepare_sos_error_dynamics(
    dynamics: ClosedLoopDynamics, nominal_map: Callable[[list], list], taylor_order: int = 3
) -> SosErrorDynamics:
    """Builds F(e, w, rho) from the Diagram's symbolic form (``nominal_map`` maps SymPy
    reference symbols to the nominal state) and lambdifies the pieces the method needs."""
    n, d, k = dynamics.num_states, dynamics.num_disturbances, dynamics.num_reference
    if k == 0:
        raise ValueError("the SOS method needs the reference as input port 'r'")
    memo: dict = {}
    symbols = [to_sympy(v, memo=memo) for v in dynamics.variables()]
    exprs = [to_sympy(e, memo=memo) for e in dynamics.xdot]
    xs, ws, rs = symbols[:n], symbols[n : n + d], symbols[n + d :]
    es = [sympy.Dummy(f"e{i}") for i in range(n)]
    rdots = [sympy.Dummy(f"rdot{i}") for i in range(k)]
    xnom = nominal_expressions(nominal_map, rs, n)
    subs = {x: xn + e for x, xn, e in zip(xs, xnom, es, strict=True)}
    args = [*es, *ws, *rs, *rdots]
    guards: list = []
    F = []
    for i, fi in enumerate(exprs):
        drift = sum(sympy.diff(xnom[i], r) * rd for r, rd in zip(rs, rdots, strict=True))
        F.append(interval._choose_branches(fi.xreplace(subs) - drift, guards, args, n + d))
    Fm = sympy.Matrix(F)
    jac_w = Fm.jacobian(ws)
    constant_input = not (jac_w.free_symbols & set(es + list(ws)))
    zs = list(es) if constant_input else [*es, *ws]
    order = taylor_order + 1
    multi = list(itertools.combinations_with_replacement(range(len(zs)), order))
    remainder = [[sympy.diff(F[i], *[zs[j] for j in a]) for a in multi] for i in range(n)]
    # Drake forms: reverse the to_sympy memo, add variables for e and rdot.
    back = {key: val for key, val in memo.items() if isinstance(key, sympy.Basic)}
    e_vars = np.array([Variable(f"e{i}") for i in range(n)])
    rdot_vars = np.array([Variable(f"rdot{i}") for i in range(k)])
    back |= dict(zip(es, e_vars, strict=True)) | dict(zip(rdots, rdot_vars, strict=True))
    F_drake = np.array([_as_expression(from_sympy(f, memo=back)) for f in F])
    return SosErrorDynamics(
        n=n,
        d=d,
        k=k,
        taylor_order=taylor_order,
        e=e_vars,
        w=np.asarray(dynamics.disturbance),
        r=np.asarray(dynamics.reference),
        rdot=rdot_vars,
        F=F_drake,
        constant_input=constant_input,
        jac_point=sympy.lambdify(args, Fm.jacobian([*es, *ws]).tolist(), "numpy", cse=True),
        f_point=sympy.lambdify(args, F, "numpy", cse=True),
        nominal_point=sympy.lambdify(list(rs), xnom, "numpy", cse=True),
        nominal_interval=sympy.lambdify(list(rs), xnom, modules=[LAMBDIFY_MODULE], cse=True),
        remainder_interval=sympy.lambdify(args, remainder, modules=[LAMBDIFY_MODULE], cse=True),
        multi_indices=multi,
        guards=guards,
    )


def _as_expression(value) -> Expression:
    return value if isinstance(value, Expression) else Expression(value)


# --------------------------------------------------------------------------------------
# Reference, linearisation, shape
# --------------------------------------------------------------------------------------
def _reference_and_rate(primitive: MotionPrimitive, t: np.ndarray) -> tuple:
    """(r (T, k), r' (T, k)) at times t: r' shifts the derivative blocks and adds the next."""
    r = primitive.reference(t)
    rows = primitive.reference_trajectory.rows()
    nxt = primitive.reference_trajectory.derivative(primitive.reference_derivative_order + 1)
    top = np.stack([np.asarray(nxt.value(ti)).ravel() for ti in t])
    return r, np.concatenate([r[:, rows:], top], axis=1)


def _cols(a: np.ndarray) -> list:
    return [a[..., j] for j in range(a.shape[-1])]


def _jacobians(ed: SosErrorDynamics, r: np.ndarray, rd: np.ndarray) -> tuple:
    """A (T, n, n), B (T, n, d) at e = w = 0."""
    num = len(r)
    z = [np.zeros(num)] * (ed.n + ed.d)
    J = ed.jac_point(*z, *_cols(r), *_cols(rd))
    J = np.stack(
        [np.stack([np.broadcast_to(np.asarray(v, float), (num,)) for v in row], -1) for row in J],
        1,
    )
    return J[:, :, : ed.n], J[:, :, ed.n :]


def _shape_rhs(P, A, B, gamma, weights):
    """P' of the ellipsoidal-reachability Lyapunov equation with weight W = diag(weights).

    Batched: P (..., n, n), A (n, n), B (n, d), weights (..., n)."""
    trace = np.einsum("...i,...ii->...", weights, P)
    q = (gamma[None, :] * B) ** 2  # (n, d): diagonal of gamma_j^2 b_j b_j'
    pi = np.sqrt(np.maximum(weights @ q, 1e-300) / trace[..., None])  # (..., d)
    AP = A @ P
    Pdot = AP + np.swapaxes(AP, -1, -2) + pi.sum(-1)[..., None, None] * P
    Pdot = Pdot + np.einsum("ij,...j,kj->...ik", B, gamma**2 / pi, B)
    return 0.5 * (Pdot + np.swapaxes(Pdot, -1, -2))


def _integrate_shape(P0, A3, B3, gamma, weights, h):
    """RK4 of the shape ODE; A3, B3 (K, 3, ...) at each step's start, middle and end.
    ``weights`` (n,) or a batch (M, n): returns (K+1, n, n) or (K+1, M, n, n)."""
    K = A3.shape[0]
    P = np.empty((K + 1, *np.shape(weights)[:-1], *P0.shape))
    P[0] = P0
    for i in range(K):
        p = P[i]
        k1 = _shape_rhs(p, A3[i, 0], B3[i, 0], gamma, weights)
        k2 = _shape_rhs(p + 0.5 * h * k1, A3[i, 1], B3[i, 1], gamma, weights)
        k3 = _shape_rhs(p + 0.5 * h * k2, A3[i, 1], B3[i, 1], gamma, weights)
        k4 = _shape_rhs(p + h * k3, A3[i, 2], B3[i, 2], gamma, weights)
        P[i + 1] = p + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return P


def _expm(M: np.ndarray, terms: int = 16) -> np.ndarray:
    """Batched matrix exponential (..., n, n): Taylor series after scaling and squaring."""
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
    phi = _expm(A * h)
    half = _expm(A * h / 2)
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
        P = _integrate_shape(P0, A3, B3, gamma, np.exp(logw), h)  # (K+1, M, n, n)
        box = np.sqrt(rho0 * np.diagonal(P, axis1=-2, axis2=-1)).max(axis=0)  # (M, n)
        value = np.max(box / target, axis=1)
        j = int(np.argmin(value))
        if value[j] < best_value:
            best_value, centre = float(value[j]), grid[j]
        span /= 3.0
    return np.concatenate([[0.0], centre]), best_value


# --------------------------------------------------------------------------------------
# One certificate sample
# --------------------------------------------------------------------------------------
@dataclass
class SampleCertificate:
    """What one SDP proved at one sample.

    Attributes:
        sigma: certified rate rho'/rho from the SDP [1/s].
        remainder_rate: the Taylor-remainder term added to it [1/s].
        gram_min_eigenvalue: lambda_min(Q) + eps of the post-solve check.
        residual_bound: ||R||_F of the coefficient residual.
        solve_time: seconds in the solver.
    """

    sigma: float
    remainder_rate: float
    gram_min_eigenvalue: float
    residual_bound: float
    solve_time: float

    @property
    def checked(self) -> bool:
        return self.gram_min_eigenvalue >= self.residual_bound


#: Solves again with 10x, then 100x the SOS margin where the post-solve check fails.
_MARGIN_RETRIES = 2


class _SosProgramBuilder:
    """Builds and solves the per-sample SDP in normalised indeterminates y (n), v (d)."""

    def __init__(self, ed: SosErrorDynamics, config: SosFunnelConfig):
        self.ed, self.config = ed, config
        n, d = ed.n, ed.d
        self.y = np.array([Variable(f"y{i}") for i in range(n)])
        self.v = np.array([Variable(f"v{j}") for j in range(d)])
        self.Y = Variables(self.y)
        self.YV = Variables(np.concatenate([self.y, self.v]))
        p = config.taylor_order + 1
        self.half = (p + 1) // 2  # basis degree in y
        if ed.constant_input:
            basis = list(MonomialBasis(self.Y, self.half)) + [Monomial(vj) for vj in self.v]
        else:
            basis = list(MonomialBasis(self.YV, self.half))
        self.basis = np.array(basis)
        self.products = {}
        for i, a in enumerate(basis):
            for j in range(i, len(basis)):
                self.products.setdefault(a * basis[j], (i, j))
        self.mm = Polynomial(sum(m.ToExpression() ** 2 for m in basis), self.YV)
        self.solver = _SOLVERS[config.solver]()
        self.zero = {v: 0.0 for v in ed.e} | {v: 0.0 for v in ed.w}

    def taylor(self, r: np.ndarray, rd: np.ndarray) -> list:
        """F Taylor-expanded at e = 0 (and w = 0 unless affine), rho substituted."""
        ed = self.ed
        env = dict(zip(ed.r, r.tolist(), strict=True)) | dict(
            zip(ed.rdot, rd.tolist(), strict=True)
        )
        point = {v: 0.0 for v in ed.e}
        if not ed.constant_input:
            point |= {v: 0.0 for v in ed.w}
        return [TaylorExpand(f.EvaluatePartial(env), point, self.config.taylor_order) for f in ed.F]

    def solve(self, taylor, L, Pdot, rho, gamma) -> tuple:
        """(sigma, lambda_min + eps, ||R||_F, solve time) for one sample. Where the solver's
        Gram matrix misses the post-solve check (its PSD violation above the margin eps), the
        program is solved again with 10x and then 100x the margin, a stricter interior the
        solver's tolerance cannot cross (the car's "keep" needs it: docs/soundness.md); the
        certificate then holds with that margin, checked the same way. The solve time counts
        every attempt."""
        total = 0.0
        for k in range(_MARGIN_RETRIES + 1):
            margin = self.config.gram_margin * 10.0**k
            sigma, lam_min, res, elapsed = self._solve(taylor, L, Pdot, rho, gamma, margin)
            total += elapsed
            if lam_min >= res:
                break
        return sigma, lam_min, res, total

    def _solve(self, taylor, L, Pdot, rho, gamma, margin: float) -> tuple:
        """One solve of the sample's SDP with the SOS margin ``margin m'm``."""
        ed, n, d = self.ed, self.ed.n, self.ed.d
        prog = MathematicalProgram()
        prog.AddIndeterminates(self.y)
        prog.AddIndeterminates(self.v)
        sigma = prog.NewContinuousVariables(1, "sigma")[0]
        scaled = np.sqrt(rho) * L
        e_sub = [sum(scaled[i, j] * self.y[j] for j in range(n)) for i in range(n)]
        w_sub = [float(gamma[j]) * self.v[j] for j in range(d)]
        subs = {ed.e[i]: e_sub[i] for i in range(n)} | {ed.w[j]: w_sub[j] for j in range(d)}
        Linv = np.linalg.inv(L)
        K = -Linv @ Pdot @ Linv.T
        f_y = np.array([Polynomial(t.Substitute(subs), self.YV) for t in taylor])
        y_poly = np.array([Polynomial(yi, self.YV) for yi in self.y])
        g = Linv @ f_y
        vdot = y_poly @ K @ y_poly + (2.0 / np.sqrt(rho)) * sum(y_poly[i] * g[i] for i in range(n))
        one = Polynomial(1.0)
        yy = Polynomial(sum(yi * yi for yi in self.y), self.YV)
        lam_vars = self.YV if not ed.constant_input else self.Y
        lam = prog.NewFreePolynomial(lam_vars, 2 * self.half - 2)
        if ed.constant_input:
            mu = prog.NewContinuousVariables(d, "mu")
            prog.AddBoundingBoxConstraint(0.0, np.inf, mu)
            mu_terms = [Polynomial(mu[j]) for j in range(d)]
            mu_grams = []
        else:
            mu_terms, mu_grams = [], []
            for _ in range(d):
                poly, gram = prog.NewSosPolynomial(
                    np.array(list(MonomialBasis(self.YV, self.half - 1)))
                )
                mu_terms.append(poly)
                mu_grams.append(gram)
        box = sum(
            (mu_terms[j] * (one - Polynomial(self.v[j] * self.v[j], self.YV)) for j in range(d)),
            Polynomial(0.0),
        )
        p = sigma * one - vdot - lam * (one - yy) - box - margin * self.mm
        p.SetIndeterminates(self.YV)
        Q = prog.AddSosConstraint(p, self.basis)
        prog.AddLinearCost(sigma)
        started = _time.perf_counter()
        result = self.solver.Solve(prog, None, SolverOptions())
        elapsed = _time.perf_counter() - started
        if not result.is_success():
            raise SosCertificateError(
                f"SOS program failed ({result.get_solution_result()}) at rho = {rho:.4g}"
            )
        # Post-solve check: mu clipped at 0 (constant case), residual as a Gram perturbation.
        values = np.array(result.GetSolution(prog.decision_variables()))
        if ed.constant_input:
            index = prog.FindDecisionVariableIndices(mu)
            values[index] = np.maximum(values[index], 0.0)
        env = dict(zip(prog.decision_variables(), values, strict=True))
        if ed.constant_input:
            psd_parts = []
        else:
            psd_parts = [
                np.linalg.eigvalsh(np.atleast_2d(result.GetSolution(G))).min() for G in mu_grams
            ]
        Qv = np.atleast_2d(result.GetSolution(Q))
        residual = np.zeros_like(Qv)
        gram = {}
        for i, a in enumerate(self.basis):
            for j, b in enumerate(self.basis):
                key = a * b
                gram[key] = gram.get(key, 0.0) + Qv[i, j]
        coefficients = {m: c.Evaluate(env) for m, c in p.monomial_to_coefficient_map().items()}
        for m in set(gram) | set(coefficients):
            rest = coefficients.get(m, 0.0) - gram.get(m, 0.0)
            if rest == 0.0:
                continue
            if m not in self.products:
                raise SosCertificateError(f"monomial {m} of the SOS condition is not in the basis")
            i, j = self.products[m]
            if i == j:
                residual[i, i] += rest
            else:
                residual[i, j] += 0.5 * rest
                residual[j, i] += 0.5 * rest
        lam_min = np.linalg.eigvalsh(0.5 * (Qv + Qv.T)).min() + margin
        if psd_parts and min(psd_parts) < 0:
            lam_min = min(lam_min, min(psd_parts))  # a multiplier Gram matrix is not PSD
        return (
            float(result.GetSolution(sigma)),
            float(lam_min),
            float(np.linalg.norm(residual)),
            elapsed,
        )


# --------------------------------------------------------------------------------------
# The method
# --------------------------------------------------------------------------------------
def _inlet_shape(inlet, x_nom0: np.ndarray) -> tuple[np.ndarray, float]:
    """(P0, rho0) with {e : e'P0^-1 e <= rho0} containing inlet - x_nom(0)."""
    if isinstance(inlet, Box):
        n = inlet.dim
        if np.any(inlet.half_width <= 0):
            raise ValueError("the SOS method needs an inlet box with positive half widths")
        S, rho, center = np.diag(1.0 / (n * inlet.half_width**2)), 1.0, inlet.center
    elif isinstance(inlet, Ellipsoid):
        S, rho, center = inlet.S, inlet.rho, inlet.center
    else:
        raise TypeError(
            f"the SOS method needs a Box or Ellipsoid inlet, got {type(inlet).__name__}"
        )
    offset = center - x_nom0
    # ||e||_{S/rho} <= 1 + ||offset||_{S/rho} on the inlet (triangle inequality).
    rho0 = (1.0 + math.sqrt(offset @ S @ offset / rho)) ** 2
    return np.linalg.inv(S / rho), rho0


def compute_sos_funnel(
    primitive: MotionPrimitive,
    closed_loop_with_reference,
    nominal_map: Callable[[list], list],
    inlet: Box | Ellipsoid,
    disturbance_bound,
    config: SosFunnelConfig | None = None,
    error_dynamics: SosErrorDynamics | None = None,
) -> Funnel:
    """SOS funnel of ``primitive`` from ``inlet`` (state set at t = 0, primitive-local frame;
    an Ellipsoid, or a Box it circumscribes) under ``|w_j| <= disturbance_bound[j]``.

    ``closed_loop_with_reference`` is the Diagram with ports "w", "r", "x" (unused when
    ``error_dynamics`` from ``prepare_sos_error_dynamics`` is passed). The outlet is the
    ellipsoid at the final time in state coordinates; ``funnel.arrays`` holds the shapes
    ``P`` (K+1, n, n), levels ``rho`` (K+1,) and per-sample certificate data.
    """
    config = config if config is not None else SosFunnelConfig()
    started = _time.perf_counter()
    gamma = check_bound(disturbance_bound)
    if error_dynamics is None:
        dynamics = ClosedLoopDynamics.from_diagram(closed_loop_with_reference)
        error_dynamics = prepare_sos_error_dynamics(dynamics, nominal_map, config.taylor_order)
    ed = error_dynamics
    n, d, k = ed.n, ed.d, ed.k
    if ed.taylor_order != config.taylor_order:
        raise ValueError("error_dynamics was prepared for another taylor_order")
    h = config.step
    times = check_funnel_problem(primitive, n, d, k, gamma, inlet.dim, h)
    if nominal_map is not None:
        check_nominal_follows_reference(primitive, nominal_map)
    num_steps = len(times) - 1
    if np.any(gamma <= 0):
        raise ValueError("the SOS method needs a disturbance bound with positive entries")
    stride = config.certificate_stride
    if num_steps % stride:
        raise ValueError(f"{num_steps} steps are not a multiple of certificate_stride {stride}")

    # Linearisation at each step's start, middle and end (RK4 of the shape ODE).
    t3 = np.stack([times[:-1], times[:-1] + h / 2, times[1:]], axis=1).ravel()
    A3, B3 = _jacobians(ed, *_reference_and_rate(primitive, t3))
    A3, B3 = A3.reshape(num_steps, 3, n, n), B3.reshape(num_steps, 3, n, d)
    ref, ref_rate = _reference_and_rate(primitive, times)
    x_nom = np.stack(
        [
            np.broadcast_to(np.asarray(v, float), (len(times),))
            for v in ed.nominal_point(*_cols(ref))
        ],
        axis=1,
    )
    P0, rho0 = _inlet_shape(inlet, x_nom[0])

    # Shape: search W on the certificate grid, then integrate on the output grid.
    H = h * stride
    if config.search_shape:
        tc = times[::stride]
        t3c = np.stack([tc[:-1], tc[:-1] + H / 2, tc[1:]], axis=1).ravel()
        A3c, B3c = _jacobians(ed, *_reference_and_rate(primitive, t3c))
        m = len(tc) - 1
        A3c, B3c = A3c.reshape(m, 3, n, n), B3c.reshape(m, 3, n, d)
        log_w, shape_objective = search_shape_weights(
            A3c, B3c, gamma, P0, rho0, H, A3c[:, 1], B3c[:, 1]
        )
    else:
        log_w = np.zeros(n) if config.shape_weights is None else np.asarray(config.shape_weights)
        shape_objective = float("nan")
    weights = np.exp(log_w)
    P = _integrate_shape(P0, A3, B3, gamma, weights, h)
    A0, B0 = _jacobians(ed, ref, ref_rate)
    Pdot = np.stack([_shape_rhs(P[i], A0[i], B0[i], gamma, weights) for i in range(len(times))])

    # Level: one SDP per certificate sample, forward.
    builder = _SosProgramBuilder(ed, config)
    samples = np.arange(0, num_steps, stride)
    cert_end = times[samples + stride]
    enc = enclose_reference(
        primitive.reference_trajectory,
        primitive.reference_derivative_order + 1,
        times[samples],
        cert_end,
    )
    rows = primitive.reference_trajectory.rows()
    R_enc, Rd_enc = enc[:, :k], enc[:, rows : rows + k]
    rho = np.empty(len(times))
    rate = np.empty(num_steps)
    rho[0] = rho0
    certificates = []
    solve_time = 0.0
    for c, i in enumerate(samples):
        L = np.linalg.cholesky(P[i])
        taylor = builder.taylor(ref[i], ref_rate[i])
        sigma, lam_min, res, elapsed = builder.solve(taylor, L, Pdot[i], rho[i], gamma)
        solve_time += elapsed
        rem = _remainder_rate(ed, P[i], rho[i], gamma, R_enc[c], Rd_enc[c])
        cert = SampleCertificate(sigma, rem, lam_min, res, elapsed)
        if not cert.checked:
            raise SosCertificateError(
                f"post-solve check failed at t = {times[i]:.4f} s of {primitive.name!r}: "
                f"lambda_min(Q) + eps = {lam_min:.3e} < residual bound {res:.3e}"
            )
        certificates.append(cert)
        total = sigma + rem
        for j in range(i, i + stride):
            rho[j + 1] = rho[i] * math.exp(total * (times[j + 1] - times[i]))
            rate[j] = total

    # Boxes: nominal enclosed over each output step, error box hull of both ends (sampled).
    enc_steps = enclose_reference(
        primitive.reference_trajectory, primitive.reference_derivative_order, times[:-1], times[1:]
    )
    xn_int = ed.nominal_interval(*[enc_steps[:, j] for j in range(k)])
    xn_lo = np.stack([np.broadcast_to(Interval.lift(v).lo, (num_steps,)) for v in xn_int], 1)
    xn_hi = np.stack([np.broadcast_to(Interval.lift(v).hi, (num_steps,)) for v in xn_int], 1)
    half = np.sqrt(rho[:, None] * np.diagonal(P, axis1=1, axis2=2))
    step_half = np.maximum(half[:-1], half[1:])
    lo = np.nextafter(xn_lo - step_half, -np.inf)
    hi = np.nextafter(xn_hi + step_half, np.inf)

    # Min/max branches over every output step: mean-value form over the ellipsoids.
    if ed.guards:
        full = enclose_reference(
            primitive.reference_trajectory,
            primitive.reference_derivative_order + 1,
            times[:-1],
            times[1:],
        )
        guard_slack = _prove_guards(
            ed,
            P,
            rho,
            step_half,
            gamma,
            [full[:, j] for j in range(k)],
            [full[:, rows + j] for j in range(k)],
        )
    else:
        guard_slack = float("inf")

    between = _between_samples_check(ed, P, Pdot, rho, rate, ref, ref_rate, gamma, config)
    elapsed = _time.perf_counter() - started
    outlet = Ellipsoid(x_nom[-1], np.linalg.inv(P[-1]), rho[-1])
    return Funnel(
        primitive=primitive.name,
        times=times,
        interval_lo=lo,
        interval_hi=hi,
        nominal=primitive.nominal_state(times),
        inlet=inlet,
        outlet=outlet,
        method="sos",
        soundness=SOUNDNESS,
        disturbance_bound=gamma,
        metadata={
            "step": h,
            "certificate_step": H,
            "taylor_order": config.taylor_order,
            "solver": config.solver,
            "num_samples": len(samples),
            "compute_time_s": elapsed,
            "solve_time_s": solve_time,
            "shape_log_weights": log_w.tolist(),
            "shape_objective": shape_objective,
            "basis_size": len(builder.basis),
            "gram_check_passed": all(c.checked for c in certificates),
            "smallest_gram_margin": min(
                c.gram_min_eigenvalue - c.residual_bound for c in certificates
            ),
            "largest_remainder_rate": max(c.remainder_rate for c in certificates),
            "between_samples": between,
            "guard_slack": guard_slack,
        },
        arrays={
            "P": P,
            "rho": rho,
            "sample_times": times[samples],
            "sigma": np.array([c.sigma for c in certificates]),
            "remainder_rate": np.array([c.remainder_rate for c in certificates]),
            "gram_min_eigenvalue": np.array([c.gram_min_eigenvalue for c in certificates]),
            "residual_bound": np.array([c.residual_bound for c in certificates]),
        },
    )


@dataclass
class _GuardHost:
    """What ``interval.check_guards`` reads from its error dynamics."""

    n: int
    d: int
    guards: list


def _prove_guards(ed, P, rho, step_half, gamma, r_cols, rdot_cols) -> float:
    """Proves every min/max branch ``g < limit`` (or ``> limit``) over each output step, with
    ``e`` in the hull of the ellipsoids at both ends (inside their boxes), ``w`` in W and the
    reference enclosed over the step, by the tighter of two interval forms:
    ``g(0) + grad g(box) z`` and ``g(0) + grad g(0) z + z' H(box) z / 2``, where the linear
    term in ``e`` is the ellipsoids' support in the midpoint gradient plus the gradient's
    radius times the box. Steps neither proves go to ``interval.check_guards`` (box
    splitting, which raises ``SaturationError``). Returns the smallest slack."""
    n, d = ed.n, ed.d
    num = step_half.shape[0]
    e_box = [Interval(-step_half[:, i], step_half[:, i]) for i in range(n)]
    w_box = [Interval(np.full(num, -gamma[j]), np.full(num, gamma[j])) for j in range(d)]
    zero = [Interval(np.zeros(num))] * (n + d)
    z_half = np.concatenate([step_half, np.broadcast_to(gamma, (num, d))], axis=1)

    def stack(values):
        values = [Interval.lift(v) for v in values]
        lo = np.stack([np.broadcast_to(v.lo, (num,)) for v in values], 1)
        hi = np.stack([np.broadcast_to(v.hi, (num,)) for v in values], 1)
        return lo, hi

    def linear_spread(g_lo, g_hi):
        mid, rad = 0.5 * (g_lo + g_hi), 0.5 * (g_hi - g_lo)
        a = mid[:, :n]
        support = np.maximum(
            np.sqrt(rho[:-1] * np.einsum("ki,kij,kj->k", a, P[:-1], a)),
            np.sqrt(rho[1:] * np.einsum("ki,kij,kj->k", a, P[1:], a)),
        )
        return support + np.sum(rad * z_half, axis=1) + np.abs(mid[:, n:]) @ gamma

    smallest = np.inf
    failed = np.zeros(num, dtype=bool)
    for guard in ed.guards:
        g0_lo, g0_hi = stack([guard.value_interval(*zero, *r_cols, *rdot_cols)])
        first = linear_spread(*stack(guard.grad_interval(*e_box, *w_box, *r_cols, *rdot_cols)))
        second = linear_spread(*stack(guard.grad_interval(*zero, *r_cols, *rdot_cols)))
        H = [stack(row) for row in guard.hess_interval(*e_box, *w_box, *r_cols, *rdot_cols)]
        h_lo, h_hi = np.stack([h[0] for h in H], 1), np.stack([h[1] for h in H], 1)
        h_mag = np.maximum(np.abs(h_lo), np.abs(h_hi))  # (K, p, p)
        box_quad = np.einsum("ki,kij,kj->k", z_half, h_mag, z_half)
        # e'He over the ellipsoids: rho (|lambda|max(L'H_mid L) + || |L|' H_rad |L| ||_2).
        ee = []
        for Pe, re in ((P[:-1], rho[:-1]), (P[1:], rho[1:])):
            L = np.linalg.cholesky(Pe)
            mid = 0.5 * (h_lo + h_hi)[:, :n, :n]
            rad = 0.5 * (h_hi - h_lo)[:, :n, :n]
            core = np.abs(np.linalg.eigvalsh(np.swapaxes(L, 1, 2) @ mid @ L)).max(axis=1)
            absL = np.abs(L)
            extra = np.linalg.norm(np.swapaxes(absL, 1, 2) @ rad @ absL, ord=2, axis=(1, 2))
            ee.append(re * (core + extra))
        # the rest (every term with a w) on the box
        rest = box_quad - np.einsum("ki,kij,kj->k", step_half, h_mag[:, :n, :n], step_half)
        quad = np.minimum(box_quad, np.maximum(*ee) + rest)
        second = second + 0.5 * quad
        spread = np.minimum(first, second) * (1 + 1e-9) + 1e-12
        lo, hi = g0_lo[:, 0] - spread, g0_hi[:, 0] + spread
        slack = (guard.limit - hi) if guard.is_upper else (lo - guard.limit)
        failed |= slack <= 0
        smallest = min(smallest, float(slack.min()))
    if np.any(failed):
        index = np.flatnonzero(failed)
        interval.check_guards(
            _GuardHost(n, d, ed.guards),
            Interval(-step_half[index], step_half[index]),
            Interval(-gamma, gamma),
            [c[index] for c in r_cols],
            [c[index] for c in rdot_cols],
        )
    return smallest


def _remainder_rate(ed, P, rho, gamma, R, Rd) -> float:
    """Bound on 2 |e'S delta| / rho on the ellipsoid's boundary, delta the Lagrange remainder
    of the Taylor expansion, over the ellipsoid's box (hull 0), W and the reference enclosure."""
    half = np.sqrt(rho * np.diag(P))
    e_box = [Interval(-half[i], half[i]) for i in range(ed.n)]
    w_box = [Interval(-gamma[j], gamma[j]) for j in range(ed.d)]
    derivs = ed.remainder_interval(
        *e_box, *w_box, *[R[j] for j in range(ed.k)], *[Rd[j] for j in range(ed.k)]
    )
    zmag = np.concatenate([half, gamma]) if not ed.constant_input else half
    delta = np.zeros(ed.n)
    for i, row in enumerate(derivs):
        for alpha, dv in zip(ed.multi_indices, row, strict=True):
            counts = np.bincount(alpha, minlength=len(zmag))
            fact = np.prod([math.factorial(c) for c in counts])
            delta[i] += float(np.max(Interval.lift(dv).mag)) / fact * np.prod(zmag**counts)
    delta *= 1 + 1e-12
    S = np.linalg.inv(P)
    return 2.0 * math.sqrt(max(delta @ np.abs(S) @ delta, 0.0) / rho)


def _between_samples_check(ed, P, Pdot, rho, rate, ref, ref_rate, gamma, config) -> dict:
    """max over sampled boundary points and disturbance corners of the exact V'/rho at every
    output time, against the rate in use there (sampled; not a proof)."""
    n = ed.n
    rng = np.random.default_rng(config.seed)
    u = rng.standard_normal((config.check_points, n))
    u = np.concatenate([u / np.linalg.norm(u, axis=1, keepdims=True), np.eye(n), -np.eye(n)])
    corners = np.array(list(itertools.product(*[(-g, g) for g in gamma])))
    worst = np.inf
    violations = 0
    for i in range(len(rho) - 1):
        L = np.linalg.cholesky(P[i])
        S = np.linalg.inv(P[i])
        e = np.sqrt(rho[i]) * u @ L.T  # (M, n) on the boundary
        E = np.repeat(e, len(corners), axis=0)
        W = np.tile(corners, (len(e), 1))
        f = ed.f_point(
            *_cols(E),
            *_cols(W),
            *[np.full(len(E), v) for v in ref[i]],
            *[np.full(len(E), v) for v in ref_rate[i]],
        )
        f = np.stack([np.broadcast_to(np.asarray(v, float), (len(E),)) for v in f], 1)
        Sdot = -S @ Pdot[i] @ S
        vdot = np.einsum("mi,ij,mj->m", E, Sdot, E) + 2 * np.einsum("mi,ij,mj->m", E, S, f)
        slack = rate[i] - vdot / rho[i]
        worst = min(worst, float(slack.min()))
        violations += int(np.count_nonzero(slack < 0))
    return {
        "smallest_slack": worst,
        "violations": violations,
        "points_per_time": int(len(u) * len(corners)),
    }


# --------------------------------------------------------------------------------------
# Library
# --------------------------------------------------------------------------------------
def enclosing_ellipsoid(ellipsoids: list[Ellipsoid], center, margin: float) -> Ellipsoid:
    """An ellipsoid centred at ``center`` holding every ellipsoid (same-centre SDP
    ``P >= rho_j S_j^-1`` minimising the sum of squared box half widths normalised by the
    largest, for centre offsets grown by ``(1 + margin)`` in half widths, checked exactly)."""
    n = ellipsoids[0].dim
    shapes = [e.rho * np.linalg.inv(e.S) for e in ellipsoids]
    scale = np.max([np.diag(s) for s in shapes], axis=0)
    prog = MathematicalProgram()
    P = prog.NewSymmetricContinuousVariables(n, "P")
    for s in shapes:
        prog.AddPositiveSemidefiniteConstraint(
            np.array([[P[i, j] - s[i, j] for j in range(n)] for i in range(n)])
        )
    prog.AddLinearCost(sum(P[i, i] / scale[i] for i in range(n)))
    result = ClarabelSolver().Solve(prog)
    if not result.is_success():
        raise NotComposableError("could not fit an ellipsoid around the outlets")
    Pv = result.GetSolution(P)
    Pv = 0.5 * (Pv + Pv.T)
    grow = 1.0 + margin
    for _ in range(40):
        candidate = Ellipsoid(np.asarray(center, float), np.linalg.inv(Pv), grow**2)
        if all(e.is_subset_of(candidate) for e in ellipsoids):
            return candidate
        grow *= 1.0 + margin
    raise NotComposableError("the enclosing ellipsoid does not hold the outlets")


def compute_sos_library(
    primitives: PrimitiveLibrary,
    compute_funnel: Callable[[MotionPrimitive, Ellipsoid], Funnel],
    initial_inlet: Ellipsoid,
    margin: float = 0.03,
    max_iterations: int = 8,
    progress: bool = False,
) -> FunnelLibrary:
    """Common ellipsoidal inlet by fixed point: compute every funnel from the inlet; stop when
    every outlet (in the next primitive's frame) is inside it, else take the enclosing
    ellipsoid of the outlets, grown by ``margin``, as the next inlet."""
    if not (0 < margin < 1):
        raise ValueError(f"margin must lie in (0, 1), got {margin!r}")
    if not isinstance(initial_inlet, Ellipsoid):
        raise TypeError("the SOS library needs an Ellipsoid initial inlet")
    return FunnelLibrary.compute(
        primitives,
        compute_funnel,
        initial_inlet,
        margin,
        max_iterations,
        progress,
        outlet_set=lambda funnel, p: funnel.outlet.translate(-p.end_displacement),
        enclose=lambda outlets, inlet, m: enclosing_ellipsoid(outlets, inlet.center, m),
    )


def car_sos_library(
    params=None,
    config: SosFunnelConfig | None = None,
    cache_dir: str | Path | bool | None = None,
    progress: bool = False,
) -> FunnelLibrary:
    """The car's composable SOS funnel library, cached like ``car.funnel_library``.

    The initial inlet is the ellipsoid with semi-axes ``car.INITIAL_INLET_HALF_WIDTHS``.
    ``cache_dir=False`` skips the cache.
    """
    from drake_funnels.robots import car

    params = params if params is not None else car.CarParams()
    config = config if config is not None else SosFunnelConfig()
    library = car.primitive_library(params)
    path = None
    if cache_dir is not False:
        key = hashlib.sha256((car._cache_key("sos", params) + repr(config)).encode()).hexdigest()[
            :16
        ]
        root = Path(cache_dir or os.environ.get("DRAKE_FUNNELS_CACHE", "~/.cache/drake_funnels"))
        path = root.expanduser() / f"car-sos-{key}"
        if (path / "library.json").exists():
            return FunnelLibrary.load(path)
    dynamics = ClosedLoopDynamics.from_diagram(
        car.closed_loop(library[0], params, reference_as_input=True)
    )
    ed = prepare_sos_error_dynamics(dynamics, car.nominal_state_from_reference, config.taylor_order)

    def compute(primitive, inlet):
        return compute_sos_funnel(
            primitive,
            None,
            car.nominal_state_from_reference,
            inlet,
            car.DISTURBANCE_BOUND,
            config,
            error_dynamics=ed,
        )

    initial = Ellipsoid(np.zeros(3), np.diag(1.0 / car.INITIAL_INLET_HALF_WIDTHS**2), 1.0)
    result = compute_sos_library(library, compute, initial, progress=progress)
    if path is not None:
        result.save(path)
    return result
