"""Bounded disturbance signals, piecewise constant in time (zero-order hold, never interpolated,
so every value stays inside the admissible box)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.trajectories import PiecewisePolynomial

from drake_funnels.checks import check_finite, check_int, first_index


def check_bound(bound, name: str = "bound", what: str = "disturbance bound") -> np.ndarray:
    """Validates a disturbance box half-width vector (>= 0, finite); errors call the vector
    ``what`` and its entries ``name[i]``."""
    bound = np.asarray(bound, dtype=float)
    if bound.ndim != 1:
        raise ValueError(f"{what} must be a vector, got shape {bound.shape}")
    check_finite(bound, name, what)
    if np.any(bound < 0):
        (i,) = first_index(bound < 0)
        raise ValueError(f"{what} must be non-negative, got {name}[{i}] = {float(bound[i])!r}")
    return bound


def _check_positive(name: str, value) -> float:
    """``value`` as a float if it is finite and > 0, else a ValueError naming it."""
    if isinstance(value, str | bytes | bool) or np.size(value) != 1:
        raise ValueError(f"{name} must be a positive number, got {value!r}")
    v = float(np.asarray(value, dtype=float).reshape(()))
    if not (np.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be positive and finite, got {name} = {value!r}")
    return v


@dataclass(frozen=True)
class PiecewiseConstantDisturbance:
    """A batch of zero-order-hold signals sharing switch times.

    ``values[i, s]`` holds on ``[breaks[s], breaks[s+1])`` for rollout i (right-continuous,
    like Drake's ``PiecewisePolynomial.ZeroOrderHold``); after the last break the last value
    holds.

    Attributes:
        breaks: switch times (S+1,), increasing, starting at 0 [s].
        values: (N, S, d) disturbance values.
    """

    breaks: np.ndarray
    values: np.ndarray

    def __post_init__(self):
        breaks = np.asarray(self.breaks, dtype=float)
        values = np.asarray(self.values, dtype=float)
        if values.ndim != 3:
            raise ValueError(f"values must have shape (N, S, d), got {values.shape}")
        if breaks.shape != (values.shape[1] + 1,):
            raise ValueError(
                f"breaks must have S+1 = {values.shape[1] + 1} entries, got {breaks.shape}"
            )
        check_finite(breaks, "breaks", "disturbance breaks")
        if np.any(np.diff(breaks) <= 0):
            (s,) = first_index(np.diff(breaks) <= 0)
            raise ValueError(
                f"breaks must be strictly increasing, got breaks[{s + 1}] = "
                f"{float(breaks[s + 1])!r} after breaks[{s}] = {float(breaks[s])!r}"
            )
        check_finite(values, "values", "disturbance values")
        object.__setattr__(self, "breaks", breaks)
        object.__setattr__(self, "values", values)

    @property
    def num_rollouts(self) -> int:
        return self.values.shape[0]

    @property
    def num_disturbances(self) -> int:
        return self.values.shape[2]

    def segment(self, t: float) -> int:
        """Index of the segment active at time t (right-continuous)."""
        s = int(np.searchsorted(self.breaks, t, side="right")) - 1
        return min(max(s, 0), self.values.shape[1] - 1)

    def at(self, t: float) -> np.ndarray:
        """Values (N, d) at time t."""
        return self.values[:, self.segment(t)]

    def max_abs(self) -> np.ndarray:
        return np.abs(self.values).max(axis=(0, 1))

    def trajectory(self, i: int) -> PiecewisePolynomial:
        """Rollout i's signal as a Drake zero-order-hold trajectory."""
        samples = np.vstack([self.values[i], self.values[i, -1:]]).T
        return PiecewisePolynomial.ZeroOrderHold(self.breaks, samples)

    def select(self, index) -> PiecewiseConstantDisturbance:
        return PiecewiseConstantDisturbance(self.breaks, self.values[index])


def _grid(duration: float, period: float) -> np.ndarray:
    duration = _check_positive("duration", duration)
    period = _check_positive("switch period", period)
    num = int(np.ceil(duration / period - 1e-12))
    return period * np.arange(num + 1)


def zero(n: int, d: int, duration: float) -> PiecewiseConstantDisturbance:
    """n signals w = 0 with d components on [0, duration]."""
    n, d = check_int("n", n, 0), check_int("d", d, 0)
    duration = _check_positive("duration", duration)
    return PiecewiseConstantDisturbance(np.array([0.0, duration]), np.zeros((n, 1, d)))


def uniform_random(
    n: int, bound, duration: float, period: float, rng: np.random.Generator
) -> PiecewiseConstantDisturbance:
    """Values uniform in the box, re-drawn every ``period`` seconds."""
    n = check_int("n", n, 0)
    bound = check_bound(bound)
    breaks = _grid(duration, period)
    values = rng.uniform(-1.0, 1.0, size=(n, len(breaks) - 1, len(bound))) * bound
    return PiecewiseConstantDisturbance(breaks, values)


def bang_bang(
    n: int,
    bound,
    duration: float,
    period: float,
    rng: np.random.Generator,
    switch_probability: float = 0.2,
) -> PiecewiseConstantDisturbance:
    """Values at the box corners; each component flips sign at a grid time with the given
    probability (random switching times on the ``period`` grid)."""
    n = check_int("n", n, 0)
    bound = check_bound(bound)
    p = switch_probability
    if isinstance(p, str | bytes | bool) or np.size(p) != 1 or not 0.0 <= float(p) <= 1.0:
        raise ValueError(f"switch_probability must lie in [0, 1], got {p!r}")
    breaks = _grid(duration, period)
    s = len(breaks) - 1
    signs = np.where(rng.random((n, 1, len(bound))) < 0.5, -1.0, 1.0)
    flips = np.where(rng.random((n, s - 1, len(bound))) < switch_probability, -1.0, 1.0)
    signs = np.concatenate([signs, signs * np.cumprod(flips, axis=1)], axis=1)
    return PiecewiseConstantDisturbance(breaks, signs * bound)


def constant_corners(bound, duration: float) -> PiecewiseConstantDisturbance:
    """All 2^d constant signals at the corners of the box."""
    bound = check_bound(bound)
    duration = _check_positive("duration", duration)
    d = len(bound)
    corners = np.array(np.meshgrid(*[[-1.0, 1.0]] * d, indexing="ij")).reshape(d, -1).T
    return PiecewiseConstantDisturbance(np.array([0.0, duration]), (corners * bound)[:, None, :])


def from_signs(signs: np.ndarray, bound, period: float) -> PiecewiseConstantDisturbance:
    """Bang-bang signals from a (N, S, d) array of signs in [-1, 1] on a ``period`` grid."""
    bound = check_bound(bound)
    period = _check_positive("period", period)
    signs = np.asarray(signs, dtype=float)
    if signs.ndim != 3 or signs.shape[2] != len(bound):
        raise ValueError(
            f"signs must have shape (N, S, d) with d = {len(bound)} (the bound's size), got "
            f"{signs.shape}"
        )
    check_finite(signs, "signs")
    if np.any(np.abs(signs) > 1.0):
        i = first_index(np.abs(signs) > 1.0)
        raise ValueError(f"signs must lie in [-1, 1], got signs{list(i)} = {float(signs[i])!r}")
    breaks = period * np.arange(signs.shape[1] + 1)
    return PiecewiseConstantDisturbance(breaks, np.clip(signs, -1.0, 1.0) * bound)
