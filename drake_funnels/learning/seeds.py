"""Environment seed ranges for the prior set, the bound set and the test set.

PAC-Bayes validity is structural: the environments that train the prior (S_hat), the
environments the bound is computed on (S) and the environments used for testing are drawn
from disjoint seed ranges. A :class:`SeedPlan` records the three ranges, refuses overlaps on
construction, and travels inside every certificate.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

PURPOSES = ("prior", "bound", "test")
"""The purposes a :class:`SeedPlan` assigns; a free-standing range may carry any label."""


@dataclass(frozen=True)
class SeedRange:
    """The environment seeds ``start, start + 1, ..., stop - 1`` (half-open ``[start, stop)``).

    ``purpose`` says what the seeds are for: ``"prior"``, ``"bound"``, ``"test"`` or any
    other label.
    """

    start: int
    stop: int
    purpose: str

    def __post_init__(self):
        for name in ("start", "stop"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer):
                raise ValueError(f"SeedRange.{name} must be an integer; got {value!r}")
            object.__setattr__(self, name, int(value))
        if self.start < 0:
            raise ValueError(f"SeedRange.start must be >= 0; got {self.start}")
        if self.stop < self.start:
            raise ValueError(f"SeedRange.stop must be >= start; got [{self.start}, {self.stop})")
        if not isinstance(self.purpose, str) or not self.purpose:
            raise ValueError(f"SeedRange.purpose must be a non-empty string; got {self.purpose!r}")

    def __len__(self) -> int:
        return self.stop - self.start

    def __str__(self) -> str:
        return f"{self.purpose} seeds [{self.start}, {self.stop})"

    def seeds(self) -> np.ndarray:
        """The seeds of this range as an int64 array, in increasing order."""
        return np.arange(self.start, self.stop, dtype=np.int64)

    def contains(self, seeds) -> np.ndarray:
        """Elementwise: whether each of ``seeds`` lies in ``[start, stop)``."""
        seeds = np.asarray(seeds)
        return (seeds >= self.start) & (seeds < self.stop)

    def overlap(self, other: SeedRange) -> tuple[int, int] | None:
        """The half-open interval shared with ``other``, or None when they are disjoint."""
        lo, hi = max(self.start, other.start), min(self.stop, other.stop)
        return (lo, hi) if lo < hi else None

    def to_dict(self) -> dict:
        return {"start": self.start, "stop": self.stop, "purpose": self.purpose}

    @classmethod
    def from_dict(cls, d: dict) -> SeedRange:
        """The range ``to_dict`` wrote (integer-valued floats are taken as integers)."""
        _check_keys("SeedRange", d, ("start", "stop", "purpose"))

        def whole(value):
            return int(value) if isinstance(value, float) and value.is_integer() else value

        return cls(start=whole(d["start"]), stop=whole(d["stop"]), purpose=d["purpose"])


def _check_keys(what: str, d, keys: tuple[str, ...]) -> None:
    """Raises a ValueError naming the keys ``d`` lacks (a TypeError if it is no dict)."""
    if not isinstance(d, dict):
        raise TypeError(f"{what}.from_dict needs a dict, got {type(d).__name__}")
    missing = [k for k in keys if k not in d]
    if missing:
        raise ValueError(f"{what}.from_dict: missing {missing}, got keys {sorted(d)}")


def check_disjoint(*ranges: SeedRange) -> None:
    """Raises ValueError naming the first two of ``ranges`` that share a seed."""
    for a, b in itertools.combinations(ranges, 2):
        shared = a.overlap(b)
        if shared is not None:
            raise ValueError(
                f"seed ranges overlap: {a} and {b} share seeds [{shared[0]}, {shared[1]})"
            )


@dataclass(frozen=True)
class SeedPlan:
    """Disjoint seed ranges for the prior set S_hat, the bound set S and the test set."""

    prior: SeedRange
    bound: SeedRange
    test: SeedRange

    def __post_init__(self):
        for purpose in PURPOSES:
            r = getattr(self, purpose)
            if not isinstance(r, SeedRange):
                raise ValueError(f"SeedPlan.{purpose} must be a SeedRange; got {r!r}")
            if r.purpose != purpose:
                raise ValueError(
                    f"SeedPlan.{purpose} must have purpose {purpose!r}; got {r.purpose!r}"
                )
        check_disjoint(self.prior, self.bound, self.test)

    @classmethod
    def default(cls, n_prior: int, n_bound: int, n_test: int, start: int = 0) -> SeedPlan:
        """Lays the three ranges end to end: prior, then bound, then test, from ``start``."""
        for name, n in (("n_prior", n_prior), ("n_bound", n_bound), ("n_test", n_test)):
            if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 0:
                raise ValueError(f"{name} must be a non-negative integer; got {n!r}")
        if isinstance(start, bool) or not isinstance(start, int | np.integer) or start < 0:
            raise ValueError(f"start must be a non-negative integer; got {start!r}")
        a = int(start)
        b = a + int(n_prior)
        c = b + int(n_bound)
        d = c + int(n_test)
        return cls(
            prior=SeedRange(a, b, "prior"),
            bound=SeedRange(b, c, "bound"),
            test=SeedRange(c, d, "test"),
        )

    def check_bound_seeds(self, seeds) -> np.ndarray:
        """Checks that ``seeds`` are the whole bound range S, each once, none from S_hat or test.

        Returns the seeds as an int64 array in the order given. Using a subset of S would let
        a caller pick favourable environments after seeing their costs, so it is refused.
        """
        seeds = np.asarray(seeds)
        if seeds.ndim != 1:
            raise ValueError(f"bound seeds must be a 1-D array; got shape {seeds.shape}")
        if seeds.size and not np.issubdtype(seeds.dtype, np.integer):
            raise ValueError(f"bound seeds must be integers; got dtype {seeds.dtype}")
        seeds = seeds.astype(np.int64)
        for other in (self.prior, self.test):
            inside = other.contains(seeds)
            if inside.any():
                raise ValueError(
                    f"bound seeds include {int(inside.sum())} seed(s) from the {other}, "
                    f"e.g. {int(seeds[inside][0])}"
                )
        outside = ~self.bound.contains(seeds)
        if outside.any():
            raise ValueError(
                f"bound seeds include {int(outside.sum())} seed(s) outside the {self.bound}, "
                f"e.g. {int(seeds[outside][0])}"
            )
        unique, counts = np.unique(seeds, return_counts=True)
        if (counts > 1).any():
            raise ValueError(f"bound seeds repeat seed {int(unique[counts > 1][0])}")
        if seeds.size != len(self.bound):
            raise ValueError(
                f"bound seeds cover {seeds.size} of the {len(self.bound)} seeds in the "
                f"{self.bound}; the bound must use all of them"
            )
        return seeds

    def to_dict(self) -> dict:
        return {purpose: getattr(self, purpose).to_dict() for purpose in PURPOSES}

    @classmethod
    def from_dict(cls, d: dict) -> SeedPlan:
        _check_keys("SeedPlan", d, PURPOSES)
        return cls(**{purpose: SeedRange.from_dict(d[purpose]) for purpose in PURPOSES})
