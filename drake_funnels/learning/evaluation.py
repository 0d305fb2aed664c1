"""Evaluating a PAC-Bayes posterior on novel environments of any scenario (paper Sec. VI-A,
Table I).

The posterior ``p`` over m policies is tested on environments drawn from seeds disjoint from
the prior and bound sets. Each test environment ``E_j`` gets one policy ``i_j ~ p`` (drawn with
a recorded seed), so every per-environment cost ``y_j`` is an independent draw in [0, 1]
whose mean is the posterior's expected cost; the policy's ``observe="nominal"`` plan is then
scored

- ``"funnel"``: by the funnel-sequence cost ``C`` (the quantity the bound is about); also
  reported exactly over the posterior, ``sum_i p_i C(pi_i, E_j)`` (``"funnel_expected"``,
  :func:`~drake_funnels.learning.pac_bayes.expected_cost`: rounding past 0 or 1 clipped,
  anything further out refused);
- ``"none"``: by the rollout cost ``c`` of the batched twin without disturbance;
- ``"uniform"``: ``c`` under zero-order-hold signals uniform in the disturbance box
  (``PolicyCostEvaluator.disturbance_box``: the funnels' box, the scenario's for the
  ablation), redrawn
  every ``switch_period``;
- ``"bang_bang"``: ``c`` under signals at the box's corners whose components flip sign at
  random grid times;
- ``"corners"``: the worst ``c`` over the 2^d constant signals at the box's corners;
- ``"adversarial"``: ``c`` under one signal per (policy, environment) that the scenario makes
  from the plan (``scenario.adversarial_disturbance``; the forest's pushes towards the obstacle
  nearest the nominal path), at the box's corners, switching every ``switch_period``.

Signals. ``rollout_cost`` rolls every plan out under every signal it is given, so signals are
shared by a *group* of environments: seeds ``s`` with the same ``s // group_size`` get the same
``num_signals`` signals, drawn from ``default_rng([signal_seed, kind, group])`` (so a cost
depends only on the policy, the seed and the configuration, whatever the backend's blocks).
``y_j`` is the mean over its group's signals (the max over the corners for ``"corners"``).

Confidence intervals. Given the signals, the ``y_j`` are independent and in [0, 1], so by
Hoeffding's inequality ``|mean y - E[mean y]| <= sqrt(log(2/alpha) / (2 n))`` with probability at
least ``1 - alpha`` (two-sided, no assumption on the distribution; clipped to [0, 1]). For the
random kinds the interval is about the expected cost given the drawn signals.

With funnels and ``observe="nominal"`` every rollout stays in its funnels, so ``c <= C`` for
every environment and signal: the evaluation counts the violations (it must find none). The
ablation without funnels has no such guarantee.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from drake_funnels.learning.backends import EvaluationBackend, InProcessBackend
from drake_funnels.learning.pac_bayes import expected_cost
from drake_funnels.learning.policy_costs import (
    PolicyCostEvaluator,
    PolicyCostFactory,
    load_rollout_model,
)
from drake_funnels.planning.rollout_model import check_sampled_on_funnel_grids
from drake_funnels.rollouts import disturbances as dist

#: Rollout disturbance kinds, in report order.
DISTURBANCE_KINDS = ("none", "uniform", "bang_bang", "corners", "adversarial")
#: Everything :func:`evaluate_posterior` can report.
ALL_KINDS = ("funnel", "funnel_expected") + DISTURBANCE_KINDS
#: What :class:`EvaluationConfig` reports by default (the highway's Table I columns).
DEFAULT_KINDS = ("funnel", "funnel_expected", "none", "uniform", "bang_bang", "corners")


def hoeffding_interval(values, alpha: float = 0.05) -> tuple[float, float]:
    """Two-sided ``1 - alpha`` Hoeffding interval for the mean of independent values in
    [0, 1]: ``mean +- sqrt(log(2 / alpha) / (2 n))``, clipped to [0, 1]."""
    y = np.asarray(values, dtype=float).reshape(-1)
    if y.size == 0:
        raise ValueError("need at least one value for a confidence interval")
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must lie in (0, 1), got {alpha!r}")
    bad = ~np.isfinite(y) | (y < 0.0) | (y > 1.0)
    if bad.any():
        j = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"Hoeffding's interval needs finite values in [0, 1]; got values[{j}] = {float(y[j])!r}"
        )
    half = math.sqrt(math.log(2.0 / alpha) / (2.0 * y.size))
    mean = float(y.mean())
    return max(0.0, mean - half), min(1.0, mean + half)


def group_signals(
    kind: str,
    group: int,
    num_signals: int,
    horizon: float,
    switch_period: float,
    signal_seed: int,
    bound,
) -> dist.PiecewiseConstantDisturbance:
    """The signals of one seed group on [0, horizon] [s] in the box of half widths
    ``bound``."""
    bound = np.asarray(bound, dtype=float)
    if kind not in DISTURBANCE_KINDS:
        raise ValueError(f"disturbance kind must be one of {DISTURBANCE_KINDS}, got {kind!r}")
    if kind == "adversarial":
        raise ValueError("adversarial signals are made per plan by the scenario, not per group")
    if kind == "none":
        return dist.zero(1, len(bound), horizon)
    if kind == "corners":
        return dist.constant_corners(bound, horizon)
    rng = np.random.default_rng([int(signal_seed), DISTURBANCE_KINDS.index(kind), int(group)])
    if kind == "uniform":
        return dist.uniform_random(num_signals, bound, horizon, switch_period, rng)
    return dist.bang_bang(num_signals, bound, horizon, switch_period, rng)


@dataclass(frozen=True)
class RolloutCostFactory:
    """Builds a :class:`RolloutCostEvaluator`: ``(P, N)`` rollout costs ``c`` of the plans
    of the ``PolicyCostFactory`` ``base`` under ``kind`` signals (module docstring)."""

    base: PolicyCostFactory
    kind: str = "none"
    num_signals: int = 1
    group_size: int = 500
    switch_period: float = 0.5
    signal_seed: int = 0

    def __post_init__(self):
        if self.kind not in DISTURBANCE_KINDS:
            raise ValueError(f"kind must be one of {DISTURBANCE_KINDS}, got {self.kind!r}")
        scenario = self.base.scenario
        if self.kind == "adversarial" and not hasattr(scenario, "adversarial_disturbance"):
            raise ValueError(
                f"the {scenario.name!r} scenario makes no adversarial signals "
                "(no adversarial_disturbance)"
            )
        for name in ("num_signals", "group_size"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if not self.switch_period > 0:
            raise ValueError(f"switch_period must be positive, got {self.switch_period!r}")

    def __call__(self) -> RolloutCostEvaluator:
        self.base()  # sets worker threads
        return RolloutCostEvaluator(self)


class RolloutCostEvaluator:
    """``costs(theta (P, q), env_seeds (N,)) -> (P, N)`` rollout costs in [0, 1]."""

    def __init__(self, factory: RolloutCostFactory):
        self.factory = factory
        self.planning = PolicyCostEvaluator(factory.base)
        self.scenario = self.planning.scenario
        self.rollouts = load_rollout_model(self.scenario.robot)
        self.bound = self.planning.disturbance_box.half_widths
        if factory.base.funnels:
            check_sampled_on_funnel_grids(
                self.rollouts.step, self.planning.funnels, self.planning.names
            )

    def costs(self, theta: np.ndarray, env_seeds: np.ndarray) -> np.ndarray:
        theta = np.asarray(theta, dtype=float)
        return self._costs(theta, None, np.asarray(env_seeds, dtype=np.int64), theta.shape[0])

    def assigned_costs(self, theta, assignment, env_seeds) -> np.ndarray:
        """(N,) the rollout cost of each environment under its own policy
        ``theta[assignment[n]]``: one plan and one batch of rollouts for all of them."""
        theta = np.asarray(theta, dtype=float)
        seeds = np.asarray(env_seeds, dtype=np.int64)
        return self._costs(theta, np.asarray(assignment), seeds, 1)[0]

    def _costs(self, theta, assignment, seeds, rows: int) -> np.ndarray:
        f = self.factory
        horizon = f.base.K * self.scenario.decision_period
        groups = seeds // f.group_size
        out = np.empty((rows, seeds.size))
        for g in np.unique(groups):
            cols = np.flatnonzero(groups == g)
            batch = self.planning.batch(seeds[cols])
            plan = self.planning.plan(
                theta, batch, None if assignment is None else assignment[cols]
            )
            if f.kind == "adversarial":
                w = self.scenario.adversarial_disturbance(plan, batch, self.bound, f.switch_period)
                c = self.scenario.rollout_cost(plan, batch, self.rollouts, w, per_sequence=True)
                out[:, cols] = c.cost[..., 0]
                continue
            w = group_signals(
                f.kind, int(g), f.num_signals, horizon, f.switch_period, f.signal_seed, self.bound
            )
            c = self.scenario.rollout_cost(plan, batch, self.rollouts, w).cost  # (P, n, D)
            out[:, cols] = c.max(axis=-1) if f.kind == "corners" else c.mean(axis=-1)
        return out


@dataclass(frozen=True, eq=False)
class AssignedCostFactory:
    """Costs of environments each under its own policy: the evaluator's ``costs(theta,
    env_seeds)`` ignores ``theta`` (pass a (1, 1) placeholder) and returns (1, N), environment
    ``env_seeds[n]`` under ``policies[index of that seed]``, through ``base``'s evaluator
    (``assigned_costs``: one plan and one batch of rollouts for every policy at once, where
    one call per policy would roll a few environments at a time).

    Attributes:
        base: a ``PolicyCostFactory`` (funnel-sequence costs) or a ``RolloutCostFactory``.
        policies: (m, q) the policies.
        seeds: (n,) every seed this factory may be asked for, distinct.
        index: (n,) the policy of each of ``seeds``.
    """

    base: PolicyCostFactory | RolloutCostFactory
    policies: np.ndarray
    seeds: np.ndarray
    index: np.ndarray

    def __call__(self) -> AssignedCostEvaluator:
        return AssignedCostEvaluator(self)


class AssignedCostEvaluator:
    """``costs(placeholder (1, q'), env_seeds (N,)) -> (1, N)`` (:class:`AssignedCostFactory`)."""

    def __init__(self, factory: AssignedCostFactory):
        self.factory = factory
        self.inner = factory.base()
        order = np.argsort(factory.seeds)
        self._sorted, self._index = factory.seeds[order], factory.index[order]

    def costs(self, theta: np.ndarray, env_seeds: np.ndarray) -> np.ndarray:
        seeds = np.asarray(env_seeds, dtype=np.int64)
        at = np.searchsorted(self._sorted, seeds)
        if np.any(at >= self._sorted.size) or np.any(
            self._sorted[np.minimum(at, self._sorted.size - 1)] != seeds
        ):
            raise ValueError("AssignedCostFactory was asked for a seed it has no policy for")
        policies = np.asarray(self.factory.policies, dtype=float)
        return self.inner.assigned_costs(policies, self._index[at], seeds)[None]


@dataclass(frozen=True)
class EvaluationConfig:
    """Settings of :func:`evaluate_posterior`.

    Attributes:
        kinds: what to report (``ALL_KINDS`` subset).
        num_signals: signals per seed group for the random kinds.
        group_size: seeds per signal group.
        switch_period: switch grid of the random signals [s].
        alpha: the confidence intervals are at level ``1 - alpha``.
        seed: draws the policy of each test environment (``default_rng([seed, 1])``) and the
            signals (``signal_seed``).
    """

    kinds: tuple[str, ...] = DEFAULT_KINDS
    num_signals: int = 1
    group_size: int = 500
    switch_period: float = 0.5
    alpha: float = 0.05
    seed: int = 0

    def __post_init__(self):
        if isinstance(self.kinds, str):
            raise TypeError(
                f"EvaluationConfig.kinds must be a tuple of kind names, got {self.kinds!r}"
            )
        bad = [k for k in self.kinds if k not in ALL_KINDS]
        if bad:
            raise ValueError(f"unknown kinds {bad}; choose from {ALL_KINDS}")
        object.__setattr__(self, "kinds", tuple(self.kinds))

        def integer(name: str, minimum: int) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < minimum:
                raise ValueError(
                    f"EvaluationConfig.{name} must be an integer >= {minimum}, got {v!r}"
                )
            object.__setattr__(self, name, int(v))

        def real(name: str) -> float:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float | np.integer | np.floating):
                raise TypeError(f"EvaluationConfig.{name} must be a real number, got {v!r}")
            return float(v)

        integer("num_signals", 1)
        integer("group_size", 1)
        integer("seed", 0)
        if not (math.isfinite(real("switch_period")) and self.switch_period > 0):
            raise ValueError(
                f"EvaluationConfig.switch_period must be positive and finite, got "
                f"{self.switch_period!r}"
            )
        if not 0.0 < real("alpha") < 1.0:  # also refuses NaN
            raise ValueError(f"EvaluationConfig.alpha must lie in (0, 1), got {self.alpha!r}")


@dataclass
class EvaluationResult:
    """Per-environment costs and their summaries.

    Attributes:
        env_seeds: (n,) test seeds.
        policy_index: (n,) the posterior's policy drawn for each environment.
        costs: kind -> (n,) per-environment cost.
        summary: kind -> {"mean", "ci_lo", "ci_hi", "n", "seconds"}.
        config: the :class:`EvaluationConfig`.
        c_above_C: kind -> number of environments whose rollout cost exceeds the funnel cost.
        extra: anything else (e.g. the certificate's bounds) written with the summary.
    """

    env_seeds: np.ndarray
    policy_index: np.ndarray
    costs: dict[str, np.ndarray]
    summary: dict[str, dict]
    config: EvaluationConfig
    c_above_C: dict[str, int] = field(default_factory=dict)
    extra: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {
            "stage": "evaluate",
            "config": asdict(self.config),
            "confidence_interval": (
                f"two-sided Hoeffding at level {1 - self.config.alpha:g} on the mean of "
                "independent per-environment costs in [0, 1]"
            ),
            "num_environments": int(self.env_seeds.size),
            "env_seeds": [int(self.env_seeds.min()), int(self.env_seeds.max()) + 1],
            "summary": self.summary,
            "rollout_cost_above_funnel_cost": self.c_above_C,
            **self.extra,
        }

    def save(self, path: str | Path) -> Path:
        """``path`` (.npz: seeds, policy index, per-kind costs) and a .json sidecar."""
        path = Path(path).with_suffix(".npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(
            path,
            env_seeds=self.env_seeds,
            policy_index=self.policy_index,
            **{f"cost_{k}": v for k, v in self.costs.items()},
        )
        path.with_suffix(".json").write_text(json.dumps(self.to_json(), indent=1))
        return path


def _check_posterior(theta, p) -> tuple[np.ndarray, np.ndarray]:
    theta = np.asarray(theta, dtype=float)
    p = np.asarray(p, dtype=float)
    if theta.ndim != 2 or p.shape != (theta.shape[0],) or theta.shape[0] < 1:
        raise ValueError(f"need theta (m, q) and p (m,), got {theta.shape} and {p.shape}")
    if not np.all(np.isfinite(p)) or p.min() < -1e-12 or abs(p.sum() - 1.0) > 1e-6:
        raise ValueError("p must be a probability vector")
    p = np.clip(p, 0.0, None)
    return theta, p / p.sum()


def evaluate_posterior(
    factory: PolicyCostFactory,
    theta,
    p,
    test_seeds,
    backend: EvaluationBackend | None = None,
    config: EvaluationConfig | None = None,
    progress: bool = True,
) -> EvaluationResult:
    """Expected costs of the posterior ``p`` over policies ``theta`` (m, q) on ``test_seeds``
    (module docstring), computed through ``backend`` (default in-process)."""
    config = EvaluationConfig() if config is None else config
    theta, p = _check_posterior(theta, p)
    seeds = np.asarray(test_seeds, dtype=np.int64)
    if seeds.ndim != 1 or seeds.size == 0 or np.unique(seeds).size != seeds.size:
        raise ValueError("test_seeds must be a non-empty 1-D array of distinct seeds")
    backend = InProcessBackend() if backend is None else backend
    idx = np.random.default_rng([config.seed, 1]).choice(len(p), size=seeds.size, p=p)
    out: dict[str, np.ndarray] = {}
    summary: dict[str, dict] = {}
    bar = tqdm(config.kinds, desc="evaluation (cost kinds)", unit="kind", disable=not progress)
    for kind in bar:
        bar.set_postfix(kind=kind)
        start = time.perf_counter()
        if kind == "funnel_expected":
            y = expected_cost(p, backend.evaluate(factory, theta, seeds))
        else:
            f = (
                factory
                if kind == "funnel"
                else RolloutCostFactory(
                    factory,
                    kind,
                    config.num_signals,
                    config.group_size,
                    config.switch_period,
                    config.seed,
                )
            )
            assigned = AssignedCostFactory(f, theta, seeds, idx)
            y = backend.evaluate(assigned, np.zeros((1, 1)), seeds)[0]
        out[kind] = y
        lo, hi = hoeffding_interval(y, config.alpha)
        summary[kind] = {
            "mean": float(y.mean()),
            "ci_lo": lo,
            "ci_hi": hi,
            "n": int(y.size),
            "seconds": time.perf_counter() - start,
        }
    above = {}
    if "funnel" in out:
        for kind in DISTURBANCE_KINDS:
            if kind in out:
                above[kind] = int(np.sum(out[kind] > out["funnel"] + 1e-12))
    return EvaluationResult(seeds, idx, out, summary, config, above)
