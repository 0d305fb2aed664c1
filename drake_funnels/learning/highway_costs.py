"""The highway cost evaluator: funnel-sequence costs of policy populations (paper Sec. VI-A).

:class:`HighwayCostFactory` is the picklable factory of the evaluation backends
(:mod:`drake_funnels.learning.backends`); the :class:`HighwayCostEvaluator` it builds turns
``(P, q)`` policy weights and ``(N,)`` environment seeds into the ``(P, N)`` matrix of
funnel-sequence costs ``C(pi, E) = 1 - k/K``: it draws the environments with
``HighwayBatch.from_seeds``, plans every policy in every environment with
``planner.plan(observe="nominal")`` (the population's scores, batched) and scores the plans with
``costs.funnel_sequence_cost``. Entry ``(i, j)`` depends only on ``theta[i]`` and seed ``j``.

Funnels: ``funnels=True`` plans over the composable interval funnel library (sound: the cost
bounds every rollout under every admissible disturbance); ``funnels=False`` is the paper's
ablation, planning over zero-width boxes around the nominal trajectories
(``planner.NominalBoxFunnels``): its cost is the cost of the undisturbed nominal sequence and
bounds nothing under disturbances.

Heavy objects (the funnel library, the twin's rollout models) are loaded once per process and
shared by every evaluator built there (:func:`load_funnels`, :func:`load_rollout_model`).
"""

from __future__ import annotations

import functools
import hashlib
import multiprocessing
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drake_funnels.learning import policy
from drake_funnels.scenarios.highway import HighwayBatch, HighwayScenarioConfig

#: ``funnel_method`` recorded for the ablation's zero-width funnels.
NOMINAL_METHOD = "nominal (zero-width boxes: no funnels)"


@functools.lru_cache(maxsize=4)
def load_funnels(funnel_dir: str | None, funnels: bool = True):
    """The funnel library planned over: ``FunnelLibrary.load(funnel_dir)`` (hash-checked), or
    ``car.funnel_library()`` when ``funnel_dir`` is None; zero-width nominal boxes when
    ``funnels`` is False. Cached per process."""
    from drake_funnels.planning.planner import NominalBoxFunnels
    from drake_funnels.robots import car

    if not funnels:
        return NominalBoxFunnels(car.primitive_library(), (0.0, 0.0, 0.0))
    if funnel_dir is None:
        return car.funnel_library()
    from drake_funnels.funnels.library import FunnelLibrary

    return FunnelLibrary.load(Path(funnel_dir))


@functools.lru_cache(maxsize=1)
def load_rollout_model():
    """The car's batched-twin ``RolloutModel`` (~1.5 s to build), cached per process."""
    from drake_funnels.planning.planner import RolloutModel
    from drake_funnels.robots import car

    return RolloutModel.build(car.primitive_library())


def funnels_hash(funnels, names) -> str:
    """sha256 over the funnels' time grids, interval boxes, inlets and outlets (the
    ``FunnelLibrary.hash`` recipe, for any library with ``[name]``)."""
    if hasattr(funnels, "hash"):
        return funnels.hash()
    import json

    digest = hashlib.sha256()
    for name in names:
        f = funnels[name]
        digest.update(name.encode())
        for a in (f.times, f.interval_lo, f.interval_hi):
            digest.update(np.ascontiguousarray(a).tobytes())
        digest.update(json.dumps([f.inlet.to_dict(), f.outlet.to_dict()]).encode())
    return digest.hexdigest()


def _single_thread_in_workers() -> None:
    """Backend workers share the machine's cores: one torch thread each."""
    if multiprocessing.parent_process() is not None:
        import torch

        torch.set_num_threads(1)


@dataclass(frozen=True)
class HighwayCostFactory:
    """Builds a :class:`HighwayCostEvaluator` (picklable: paths and configs only).

    Attributes:
        funnel_dir: a saved ``FunnelLibrary`` directory (the pipeline's ``funnels`` stage);
            None uses ``car.funnel_library()``.
        funnels: False plans over zero-width nominal boxes (the paper's "without funnels").
        K: decisions per episode.
        config: the (frozen) scenario.
        arch: the policy architecture the weights are for.
        env_chunk: environments planned at once (bounds memory, not the result).
    """

    funnel_dir: str | None = None
    funnels: bool = True
    K: int = 10
    config: HighwayScenarioConfig = field(default_factory=HighwayScenarioConfig)
    arch: policy.PolicyArchitecture = policy.DEFAULT_ARCHITECTURE
    env_chunk: int = 1000

    def __post_init__(self):
        if self.funnel_dir is not None:
            object.__setattr__(self, "funnel_dir", str(self.funnel_dir))
        if not (isinstance(self.K, int) and 1 <= self.K <= self.config.num_primitives):
            raise ValueError(
                f"K must be an integer in [1, {self.config.num_primitives}], got {self.K!r}"
            )
        if not (isinstance(self.env_chunk, int) and self.env_chunk >= 1):
            raise ValueError(f"env_chunk must be an integer >= 1, got {self.env_chunk!r}")

    @property
    def funnel_method(self) -> str:
        return load_funnels(self.funnel_dir, True).method if self.funnels else NOMINAL_METHOD

    def __call__(self) -> HighwayCostEvaluator:
        _single_thread_in_workers()
        return HighwayCostEvaluator(self)


class HighwayCostEvaluator:
    """``costs(theta (P, q), env_seeds (N,)) -> (P, N)`` funnel-sequence costs in [0, 1]."""

    def __init__(self, factory: HighwayCostFactory):
        from drake_funnels.robots import car

        self.factory = factory
        self.library = car.primitive_library()
        self.funnels = load_funnels(factory.funnel_dir, factory.funnels)
        self.names = tuple(p.name for p in self.library)

    def batch(self, env_seeds) -> HighwayBatch:
        return HighwayBatch.from_seeds(np.asarray(env_seeds, dtype=np.int64), self.factory.config)

    def plan(self, theta: np.ndarray, batch: HighwayBatch):
        """The ``observe="nominal"`` plan of policies ``theta`` (P, q) in ``batch``."""
        from drake_funnels.planning import planner

        fn = functools.partial(
            policy.scores, np.asarray(theta, dtype=float), arch=self.factory.arch
        )
        return planner.plan(fn, batch, self.library, self.funnels, K=self.factory.K)

    def costs(self, theta: np.ndarray, env_seeds: np.ndarray) -> np.ndarray:
        from drake_funnels.planning.costs import funnel_sequence_cost

        theta = np.asarray(theta, dtype=float)
        seeds = np.asarray(env_seeds, dtype=np.int64)
        out = np.empty((theta.shape[0], seeds.size))
        step = self.factory.env_chunk
        for s in range(0, seeds.size, step):
            batch = self.batch(seeds[s : s + step])
            out[:, s : s + step] = funnel_sequence_cost(
                self.plan(theta, batch), batch, self.funnels
            ).cost
        return out
