"""One certificate sample: the SOS program (Drake ``MathematicalProgram``) for the smallest rate
``sigma = rho'/rho`` at a fixed level, and the post-solve check of its Gram matrix.

In normalised indeterminates ``e = sqrt(rho) L y`` (``P = L L'``), ``w = diag(gamma) v``:

    sigma - V'(y, v)/rho - lambda(y) (1 - y'y) - sum_j mu_j (1 - v_j^2) - eps m'm   is SOS,

``V'`` from the Taylor-expanded error dynamics; ``lambda`` free, ``mu_j >= 0`` (constants when
the disturbance enters affinely with a constant input matrix, else SOS polynomials).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from pydrake.solvers import MathematicalProgram, SolverOptions
from pydrake.symbolic import Monomial, MonomialBasis, Polynomial, TaylorExpand, Variable, Variables

from drake_funnels.funnels.sos.config import SOLVERS, SosCertificateError, SosFunnelConfig
from drake_funnels.funnels.sos.error_dynamics import SosErrorDynamics

#: Solves again with 10x, then 100x the SOS margin where the post-solve check fails.
_MARGIN_RETRIES = 2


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


class SosProgramBuilder:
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
        self.solver = SOLVERS[config.solver]()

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
            sigma, lam_min, res, elapsed = self.solve_once(taylor, L, Pdot, rho, gamma, margin)
            total += elapsed
            if lam_min >= res:
                break
        return sigma, lam_min, res, total

    def solve_once(self, taylor, L, Pdot, rho, gamma, margin: float) -> tuple:
        """One solve of the sample's SDP with the SOS margin ``margin m'm``: (sigma,
        lambda_min + eps, ||R||_F, solve time)."""
        prog = MathematicalProgram()
        prog.AddIndeterminates(self.y)
        prog.AddIndeterminates(self.v)
        sigma, p, mu, mu_grams = self._sos_condition(prog, taylor, L, Pdot, rho, gamma, margin)
        Q = prog.AddSosConstraint(p, self.basis)
        prog.AddLinearCost(sigma)
        started = time.perf_counter()
        result = self.solver.Solve(prog, None, SolverOptions())
        elapsed = time.perf_counter() - started
        if not result.is_success():
            raise SosCertificateError(
                f"SOS program failed ({result.get_solution_result()}) at rho = {rho:.4g}"
            )
        lam_min, residual = self._gram_check(prog, result, p, Q, mu, mu_grams, margin)
        return float(result.GetSolution(sigma)), lam_min, residual, elapsed

    def _sos_condition(self, prog, taylor, L, Pdot, rho, gamma, margin: float) -> tuple:
        """Adds sigma and the multipliers to ``prog``; returns (sigma, the polynomial that
        must be SOS, mu, the multipliers' Gram matrices)."""
        ed, n, d = self.ed, self.ed.n, self.ed.d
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
            mu = None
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
        return sigma, p, mu, mu_grams

    def _gram_check(self, prog, result, p, Q, mu, mu_grams, margin: float) -> tuple:
        """(lambda_min(Q) + margin, ||R||_F): ``mu`` clipped at 0 (constant case), the
        coefficient residual ``p - m'Qm`` as a symmetric perturbation R of the Gram matrix,
        lambda_min lowered to a multiplier Gram matrix's smallest eigenvalue where negative."""
        ed = self.ed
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
        return float(lam_min), float(np.linalg.norm(residual))
