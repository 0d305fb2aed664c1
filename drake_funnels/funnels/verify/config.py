"""The budget of one verification (``VerificationConfig``) and the disturbance families it
spends it on (``FAMILIES``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drake_funnels.checks import check_int, is_positive, is_real
from drake_funnels.rollouts.twin import DEFAULT_STEP

#: The disturbance families of a verification, in the order they run.
FAMILIES = ("zero", "constant_corners", "uniform", "bang_bang", "adversarial")


@dataclass
class VerificationConfig:
    """Budget of one verification.

    Attributes:
        max_corners: largest number of inlet corners used as initial states (a random subset
            when the inlet has more: a 12-state inlet has 4096); None uses them all.
        num_random_initial: random interior initial states (box inlet), or boundary and
            interior samples each (ellipsoid inlet).
        num_uniform: uniform-random signals (re-drawn every ``switch_period``).
        num_bang_bang: bang-bang signals (box corners, random switching times on the
            ``switch_period`` grid, each component flipping with ``switch_probability``).
        switch_period: disturbance switch grid [s]; a multiple of ``step``.
        switch_probability: per-period flip probability of the bang-bang family.
        num_targets: adversarial target times per funnel face (0 turns the search off).
        target_separation: smallest gap between two target times of one face [s]; each start
            minimises its face's margin over a window this wide around its target.
        adversarial_rounds: greedy sign-flip rounds per start (each one twin call).
        num_confirm: worst rollouts (smallest margins) rerun in Simulator, besides the worst
            of each family.
        step: twin and fixed-step Simulator step [s].
        batch_size: largest twin batch.
        seed: random seed.
    """

    num_random_initial: int = 16
    max_corners: int | None = None
    num_uniform: int = 256
    num_bang_bang: int = 256
    switch_period: float = 1.0 / 32.0
    switch_probability: float = 0.2
    num_targets: int = 4
    target_separation: float = 0.1
    adversarial_rounds: int = 6
    num_confirm: int = 3
    step: float = DEFAULT_STEP
    batch_size: int = 4096
    seed: int = 0

    @classmethod
    def full(cls, seed: int = 0) -> VerificationConfig:
        """The paper-size budget (tens of thousands of rollouts per funnel)."""
        return cls(
            num_random_initial=64,
            num_uniform=4096,
            num_bang_bang=4096,
            num_targets=8,
            target_separation=0.05,
            adversarial_rounds=16,
            num_confirm=6,
            seed=seed,
        )

    def __post_init__(self):
        for name in ("step", "switch_period"):
            if not is_positive(getattr(self, name)):
                raise ValueError(
                    f"VerificationConfig.{name} must be positive and finite, got "
                    f"{getattr(self, name)!r}"
                )
        ratio = self.switch_period / self.step
        if not (self.step > 0 and ratio >= 1 and abs(ratio - round(ratio)) < 1e-9):
            raise ValueError(
                f"switch_period {self.switch_period} must be a positive multiple of the step "
                f"{self.step} (switches on the twin's step grid)"
            )
        for name in (
            "num_random_initial",
            "num_uniform",
            "num_bang_bang",
            "num_targets",
            "adversarial_rounds",
            "num_confirm",
            "seed",
        ):
            check_int(f"VerificationConfig.{name}", getattr(self, name), 0)
        check_int("VerificationConfig.batch_size", self.batch_size, 1)
        if self.max_corners is not None:
            check_int("VerificationConfig.max_corners", self.max_corners, 0)
        p = self.switch_probability
        if not (is_real(p) and 0.0 <= p <= 1.0):
            raise ValueError(f"VerificationConfig.switch_probability must lie in [0, 1], got {p!r}")
        sep = self.target_separation
        if not (is_real(sep) and np.isfinite(sep) and sep >= 0):
            raise ValueError(
                f"VerificationConfig.target_separation must be finite and >= 0, got {sep!r}"
            )
