"""The PAC-Bayes certificate: the bound, everything it depends on, and what it guarantees.

:func:`compute_certificate` is the one entry point that turns a cost matrix on the bound set
S into a certificate. It checks that the cost matrix's environments are exactly the bound
seeds of the :class:`~drake_funnels.learning.seeds.SeedPlan`, logs the bound in the
:class:`~drake_funnels.learning.bound_log.BoundLog` of S, splits delta over every bound
logged there, and optimises the posterior at that share of delta.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import MISSING, asdict, dataclass, fields
from pathlib import Path

import numpy as np

from drake_funnels import __version__
from drake_funnels.checks import is_real
from drake_funnels.funnels.problem import DisturbanceBox
from drake_funnels.learning.bound_log import BoundLog, BoundRecord
from drake_funnels.learning.pac_bayes import check_costs, check_delta, optimize_posterior
from drake_funnels.learning.seeds import SeedPlan

OBSERVE_MODES = ("nominal", "actual")
"""Where the policy's observations come from: the nominal end state of each primitive, or
the actual (disturbed) state of the rollout."""


def hash_file_tree(paths) -> str:
    """sha256 hex digest over the bytes of the files in ``paths`` (directories recursed).

    Files are visited in sorted order of their paths; each contributes its length (8 bytes,
    little-endian) then its bytes, so moving bytes between files changes the hash.
    """
    if isinstance(paths, str | os.PathLike):
        paths = [paths]
    files = set()
    for path in map(Path, paths):
        if path.is_dir():
            files.update(f for f in path.rglob("*") if f.is_file())
        elif path.is_file():
            files.add(path)
        else:
            raise ValueError(f"hash_file_tree: no such file or directory: {str(path)!r}")
    h = hashlib.sha256()
    for f in sorted(files, key=lambda f: f.as_posix()):
        data = f.read_bytes()
        h.update(len(data).to_bytes(8, "little"))
        h.update(data)
    return h.hexdigest()


#: funnel_method values that mean "no funnels" (the paper's ablation): the costs are those of
#: the undisturbed nominal trajectories, so nothing is claimed about disturbed rollouts.
NO_FUNNEL_PREFIX = "nominal"


def guarantee_text(
    *,
    bound: float,
    delta_total: float,
    n_bounds: int,
    n: int,
    observe: str,
    seed_plan: SeedPlan,
    funnel_method: str = "interval",
    disturbance: DisturbanceBox | None = None,
) -> str:
    """The plain-English statement a certificate makes; ``disturbance`` is the box the
    funnels hold for (named in the text)."""
    box = "the admissible box" if disturbance is None else f"the box {disturbance.describe()}"
    text = (
        f"With probability at least {1.0 - delta_total:.6g} over the draw of the N = {n} "
        f"bound environments ({seed_plan.bound}), a policy drawn from the posterior p has an "
        f"expected funnel-sequence cost of at most {bound:.6g} on a new environment drawn "
        f"from the same distribution."
    )
    if n_bounds > 1:
        text += (
            f" {n_bounds} bounds were computed on these environments, so delta = "
            f"{delta_total:.6g} was split by a union bound: this one was computed at delta = "
            f"{delta_total / n_bounds:.6g}."
        )
    if funnel_method.startswith(NO_FUNNEL_PREFIX):
        text += (
            " Without funnels: the costs are those of the undisturbed nominal trajectories "
            "(zero-width funnels), so the bound covers only the disturbance-free nominal cost; "
            "it says nothing about rollouts under disturbances."
        )
    elif observe == "nominal":
        text += (
            " The policy observes the nominal end state of each primitive, so the funnel "
            "sequence it executes does not depend on the disturbance; every rollout stays in "
            "its funnels, so its cost is at most the funnel-sequence cost (c <= C), and the "
            f"bound holds rigorously for every disturbance in {box}."
        )
    else:
        text += (
            " The policy observes the actual (disturbed) state, so the funnel sequence it "
            "executes may depend on the disturbance: the bound holds for the funnel-sequence "
            "cost, but the rollout cost inequality c <= C is not implied by this certificate."
        )
    return text


@dataclass(frozen=True)
class Certificate:
    """A PAC-Bayes bound on the bound set S with everything needed to check and reproduce it."""

    kl_inverse_bound: float
    """The PAC-Bayes-kl bound on the expected cost (the tighter of the two)."""
    quadratic_bound: float
    """The paper's bound (sqrt(C_S + R) + sqrt(R))^2."""
    delta_total: float
    """The confidence parameter asked for, shared by all bounds computed on S."""
    delta: float
    """The share of delta_total this bound was computed at (delta_total / n_bounds)."""
    n_bounds: int
    """How many bounds computed on S share delta_total (this one included)."""
    n: int
    """Number of bound environments N."""
    m: int
    """Number of policies drawn from the prior."""
    kl: float
    """KL(p || p0) with p0 uniform, in nats."""
    emp_cost: float
    """Empirical cost C_S(p)."""
    p: tuple[float, ...]
    """The posterior over the m policies."""
    seed_plan: SeedPlan
    """The prior, bound and test seed ranges."""
    funnel_method: str
    """The funnel method ("interval" or "sos")."""
    funnel_library_hash: str
    """Hash of the funnel library the costs were computed with."""
    disturbance: dict | None
    """The disturbance box the funnels hold for (``DisturbanceBox.to_dict()``: half widths,
    names and units per axis); None without funnels."""
    observe: str
    """"nominal" or "actual": where the policy's observations come from."""
    prior_hash: str
    """Hash of the prior checkpoint the m policies were drawn from."""
    policy_seed: int
    """Seed that drew the m policies from the prior."""
    objective: str
    """The bound the posterior minimised."""
    solver: str
    """The Drake solver of the posterior's inner programs."""
    guarantee: str
    """What the certificate guarantees, in plain English."""
    version: str = __version__
    """drake_funnels version that computed it."""

    def __post_init__(self):
        if not isinstance(self.seed_plan, SeedPlan):
            raise TypeError(
                f"Certificate.seed_plan must be a SeedPlan, got {type(self.seed_plan).__name__}"
            )
        for name in ("n_bounds", "n", "m"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
                raise ValueError(f"Certificate.{name} must be an integer >= 1, got {value!r}")
        for name in ("delta_total", "delta"):
            value = getattr(self, name)
            if not (is_real(value) and 0.0 < value < 1.0):
                raise ValueError(f"Certificate.{name} must lie in (0, 1), got {value!r}")
        share = self.delta_total / self.n_bounds
        if not math.isclose(self.delta, share, rel_tol=1e-9):
            raise ValueError(
                f"Certificate.delta = {self.delta!r} must be delta_total / n_bounds = "
                f"{self.delta_total!r} / {self.n_bounds} = {share!r}"
            )
        if self.n != len(self.seed_plan.bound):
            raise ValueError(
                f"Certificate.n = {self.n} does not match the {len(self.seed_plan.bound)} seeds "
                f"of the {self.seed_plan.bound}"
            )
        p = np.asarray(self.p, dtype=float)
        if p.shape != (self.m,):
            raise ValueError(
                f"Certificate.p must hold m = {self.m} probabilities, got shape {p.shape}"
            )
        if not np.all(np.isfinite(p) & (p >= 0.0)):
            i = int(np.flatnonzero(~(np.isfinite(p) & (p >= 0.0)))[0])
            raise ValueError(f"Certificate.p must be >= 0 and finite, got p[{i}] = {float(p[i])!r}")
        if not math.isclose(float(p.sum()), 1.0, rel_tol=1e-6):
            raise ValueError(f"Certificate.p must sum to 1, got sum(p) = {float(p.sum())!r}")
        for name, lo, hi in (
            ("emp_cost", 0.0, 1.0),
            ("kl_inverse_bound", 0.0, 1.0),
            ("quadratic_bound", 0.0, math.inf),
            ("kl", 0.0, math.inf),
        ):
            value = getattr(self, name)
            if not (is_real(value) and lo <= value <= hi and not math.isnan(value)):
                raise ValueError(f"Certificate.{name} must lie in [{lo}, {hi}], got {value!r}")
        if self.observe not in OBSERVE_MODES:
            raise ValueError(
                f"Certificate.observe must be one of {OBSERVE_MODES}, got {self.observe!r}"
            )
        if self.disturbance is not None:
            DisturbanceBox.from_dict(self.disturbance)  # refuses a malformed box
        elif not self.funnel_method.startswith(NO_FUNNEL_PREFIX):
            raise ValueError(
                f"Certificate.disturbance is None, but funnels ({self.funnel_method!r}) hold "
                "for a disturbance box that the certificate must record"
            )

    @property
    def disturbance_box(self) -> DisturbanceBox | None:
        """:attr:`disturbance` as a DisturbanceBox."""
        return None if self.disturbance is None else DisturbanceBox.from_dict(self.disturbance)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["p"] = list(self.p)
        d["seed_plan"] = self.seed_plan.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Certificate:
        if not isinstance(d, dict):
            raise TypeError(f"Certificate.from_dict needs a dict, got {type(d).__name__}")
        names = {f.name for f in fields(cls)}
        required = {f.name for f in fields(cls) if f.default is MISSING}
        missing, unknown = sorted(required - set(d)), sorted(set(d) - names)
        if missing or unknown:
            raise ValueError(
                f"not a certificate: missing fields {missing}, unknown fields {unknown}"
            )
        d = dict(d)
        d["p"] = tuple(float(x) for x in d["p"])
        d["seed_plan"] = SeedPlan.from_dict(d["seed_plan"])
        return cls(**d)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> Certificate:
        try:
            data = json.loads(Path(path).read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise ValueError(f"{str(path)!r} is not a certificate (not JSON): {err}") from err
        try:
            return cls.from_dict(data)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{str(path)!r} is not a valid certificate: {err}") from err


def compute_certificate(
    costs,
    seed_plan: SeedPlan,
    bound_seeds,
    delta: float,
    log: BoundLog,
    *,
    funnel_method: str,
    funnel_library_hash: str,
    disturbance: DisturbanceBox | None,
    funnel_disturbance: DisturbanceBox | None,
    observe: str,
    prior_hash: str,
    policy_seed: int,
    objective: str = "quadratic",
    path: str | Path | None = None,
) -> Certificate:
    """Computes, logs and (if ``path`` is given) saves the certificate of a cost matrix.

    Args:
        costs: N x m funnel-sequence costs in [0, 1]; row j belongs to ``bound_seeds[j]``.
        seed_plan: the prior / bound / test seed ranges.
        bound_seeds: the N environment seeds of the rows: all of ``seed_plan.bound``, once.
        delta: the total confidence parameter in (0, 1), split over all bounds in ``log``.
        log: the bound log of this bound set; this bound is appended to it.
        funnel_method, funnel_library_hash: the funnel library the costs came from.
        disturbance: the disturbance box the certificate is asked for (None without funnels).
        funnel_disturbance: the box the funnel library was built for (``library.disturbance``);
            a certificate is refused unless it equals ``disturbance``.
        observe: "nominal" or "actual".
        prior_hash, policy_seed: the prior checkpoint and the seed that drew the policies.
        objective: the bound to minimise ("quadratic" or "kl_inverse").
        path: where to write the certificate as JSON.
    """
    c = check_costs(costs)
    delta = check_delta(delta)
    if observe not in OBSERVE_MODES:
        raise ValueError(f"observe must be one of {OBSERVE_MODES}; got observe = {observe!r}")
    if objective not in ("quadratic", "kl_inverse"):
        raise ValueError(f"objective must be 'quadratic' or 'kl_inverse'; got {objective!r}")
    if not isinstance(seed_plan, SeedPlan):
        raise TypeError(f"seed_plan must be a SeedPlan, got {type(seed_plan).__name__}")
    if isinstance(policy_seed, bool) or not isinstance(policy_seed, int | np.integer):
        raise ValueError(f"policy_seed must be an integer, got {policy_seed!r}")
    check_disturbance(funnel_method, disturbance, funnel_disturbance)
    seeds = seed_plan.check_bound_seeds(bound_seeds)
    n, m = c.shape
    if seeds.size != n:
        raise ValueError(f"costs has N = {n} rows but {seeds.size} bound seeds were given")
    log.append(
        BoundRecord(
            m=m,
            n=n,
            prior_hash=str(prior_hash),
            policy_seed=int(policy_seed),
            delta_total=delta,
            bound_seeds=(seed_plan.bound.start, seed_plan.bound.stop),
            extra={"funnel_method": funnel_method, "observe": observe, "objective": objective},
        )
    )
    n_bounds = len(log)
    delta_each = log.union_delta(delta)
    result = optimize_posterior(c, delta_each, objective=objective)
    cert = Certificate(
        kl_inverse_bound=result.kl_inverse_bound,
        quadratic_bound=result.quadratic_bound,
        delta_total=delta,
        delta=delta_each,
        n_bounds=n_bounds,
        n=n,
        m=m,
        kl=result.kl,
        emp_cost=result.emp_cost,
        p=tuple(float(x) for x in np.asarray(result.p)),
        seed_plan=seed_plan,
        funnel_method=str(funnel_method),
        funnel_library_hash=str(funnel_library_hash),
        disturbance=None if disturbance is None else disturbance.to_dict(),
        observe=observe,
        prior_hash=str(prior_hash),
        policy_seed=int(policy_seed),
        objective=objective,
        solver=result.solver,
        guarantee=guarantee_text(
            bound=min(result.kl_inverse_bound, result.quadratic_bound),
            delta_total=delta,
            n_bounds=n_bounds,
            n=n,
            observe=observe,
            seed_plan=seed_plan,
            funnel_method=str(funnel_method),
            disturbance=disturbance,
        ),
    )
    if path is not None:
        cert.save(path)
    return cert


def check_disturbance(
    funnel_method: str,
    disturbance: DisturbanceBox | None,
    funnel_disturbance: DisturbanceBox | None,
) -> None:
    """Refuses a certificate whose funnels hold for another box than the one asked for."""
    if str(funnel_method).startswith(NO_FUNNEL_PREFIX):
        if disturbance is not None:
            raise ValueError(
                f"funnel_method {funnel_method!r} has no funnels, so no disturbance box can be "
                f"certified; got disturbance = {disturbance!r}"
            )
        return
    for name, value in (("disturbance", disturbance), ("funnel_disturbance", funnel_disturbance)):
        if not isinstance(value, DisturbanceBox):
            raise TypeError(f"{name} must be a DisturbanceBox, got {value!r}")
    if disturbance != funnel_disturbance:
        raise ValueError(
            f"the funnels were built for the disturbance box {funnel_disturbance!r}, the "
            f"certificate asks for {disturbance!r}: recompute the funnels for that box"
        )
