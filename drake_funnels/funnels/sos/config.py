"""Settings of the SOS method, its solvers and its error."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.solvers import ClarabelSolver, CsdpSolver, ScsSolver

#: The SDP solvers ``SosFunnelConfig.solver`` names.
SOLVERS = {"clarabel": ClarabelSolver, "scs": ScsSolver, "csdp": CsdpSolver}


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
        if self.solver not in SOLVERS:
            raise ValueError(f"unknown solver {self.solver!r}; available: {sorted(SOLVERS)}")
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
