"""Evaluation backends: cost matrices of policy populations over environments.

Contract. A *cost evaluator factory* is a picklable callable (typically a frozen dataclass
holding configs and small arrays) whose call builds a :class:`CostEvaluator`. The evaluator
may hold heavy, unpicklable objects (Drake Diagrams and Contexts, funnel libraries); it is
built once per worker process and reused for every later call with an equal factory. Its
``costs(theta, env_seeds)`` maps ``(P, q)`` flat policy weights and ``(N,)`` integer
environment seeds to a ``(P, N)`` array in ``[0, 1]``.

Entry ``(i, j)`` must depend only on ``theta[i]`` and ``env_seeds[j]`` (no state carried
between rows, columns or calls): backends split the matrix into blocks of environments (and of
policies when there are fewer environments than blocks) and reassemble it in order, so every
backend returns the same matrix.

Backends: :class:`InProcessBackend` (debugging, tiny problems), :class:`ProcessPoolBackend`
(the default; ``spawn`` workers kept alive between calls, since a worker importing torch and
pydrake takes ~1.8 s to start) and :class:`RayBackend` (a local or existing Ray cluster).
As with any ``spawn`` pool, a script using :class:`ProcessPoolBackend` must guard its entry
point with ``if __name__ == "__main__":``, and the factory's class must be importable by the
workers (defined in a module, not in ``__main__`` of an interactive session).
"""

from __future__ import annotations

import abc
import hashlib
import math
import multiprocessing
import os
import pickle
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from drake_funnels.checks import check_int


@runtime_checkable
class CostEvaluator(Protocol):
    """Evaluates policies on environments."""

    def costs(self, theta: np.ndarray, env_seeds: np.ndarray) -> np.ndarray:
        """``(P, q)`` weights, ``(N,)`` seeds -> ``(P, N)`` costs in ``[0, 1]``."""
        ...


CostEvaluatorFactory = Callable[[], CostEvaluator]

_CACHE_SIZE = 4


class _EvaluatorCache:
    """Evaluators keyed by the pickled bytes of their factory (small LRU)."""

    def __init__(self, size: int = _CACHE_SIZE):
        self._size = size
        self._items: OrderedDict[str, CostEvaluator] = OrderedDict()
        self.builds = 0

    def get(self, key: str, factory: CostEvaluatorFactory) -> CostEvaluator:
        if key in self._items:
            self._items.move_to_end(key)
            return self._items[key]
        evaluator = factory()
        if not callable(getattr(evaluator, "costs", None)):
            raise TypeError(f"factory {factory!r} returned {evaluator!r}, which has no costs()")
        self.builds += 1
        self._items[key] = evaluator
        while len(self._items) > self._size:
            self._items.popitem(last=False)
        return evaluator


# One cache per worker process (and one for in-process use through the same function).
_WORKER_CACHE = _EvaluatorCache()


def _factory_key(factory: CostEvaluatorFactory) -> str:
    try:
        data = pickle.dumps(factory)
    except Exception as err:
        raise TypeError(
            f"cost evaluator factory {factory!r} must be picklable (build heavy objects such "
            "as Drake Diagrams inside its __call__, not before)"
        ) from err
    return hashlib.sha256(data).hexdigest()


def _evaluate_block(
    key: str, factory: CostEvaluatorFactory, theta: np.ndarray, env_seeds: np.ndarray
) -> np.ndarray:
    """Worker entry point: evaluate one block with this process's cached evaluator."""
    return _checked(_WORKER_CACHE.get(key, factory).costs(theta, env_seeds), theta, env_seeds)


def worker_stats() -> tuple[int, int]:
    """``(pid, evaluator builds)`` of the calling worker; for tests and diagnostics."""
    return os.getpid(), _WORKER_CACHE.builds


def _checked(c, theta: np.ndarray, env_seeds: np.ndarray) -> np.ndarray:
    c = np.asarray(c, dtype=float)
    shape = (theta.shape[0], env_seeds.shape[0])
    if c.shape != shape:
        raise ValueError(f"CostEvaluator.costs returned shape {c.shape}, expected {shape}")
    if not np.all(np.isfinite(c)) or c.min(initial=0.0) < 0.0 or c.max(initial=0.0) > 1.0:
        raise ValueError(
            f"CostEvaluator.costs must return finite values in [0, 1], got range "
            f"[{np.nanmin(c) if c.size else 0}, {np.nanmax(c) if c.size else 0}]"
        )
    return c


def _validate_inputs(theta, env_seeds) -> tuple[np.ndarray, np.ndarray]:
    theta = np.asarray(theta, dtype=float)
    if theta.ndim != 2 or theta.shape[0] < 1:
        raise ValueError(f"theta must have shape (P, q) with P >= 1, got {theta.shape}")
    if not np.all(np.isfinite(theta)):
        i, j = np.argwhere(~np.isfinite(theta))[0]
        raise ValueError(f"theta contains NaN or inf entries: theta[{i}, {j}] = {theta[i, j]}")
    seeds = np.asarray(env_seeds)
    if seeds.ndim != 1 or seeds.shape[0] < 1 or not np.issubdtype(seeds.dtype, np.integer):
        raise ValueError(
            f"env_seeds must be a non-empty 1-D integer array, got shape {seeds.shape} "
            f"dtype {seeds.dtype}"
        )
    if seeds.min() < 0:
        raise ValueError(f"env_seeds must be >= 0, got {int(seeds.min())}")
    return theta, seeds.astype(np.int64)


def split_blocks(num_policies: int, num_envs: int, num_blocks: int) -> list[tuple[slice, slice]]:
    """Deterministic partition of a ``(P, N)`` matrix into about ``num_blocks`` blocks.

    Environments are split first (evaluators batch over environments); policies are split
    only when there are fewer environments than blocks. Returns ``(policy_slice, env_slice)``
    pairs covering the matrix exactly once, row-major.
    """
    sizes = (num_policies, num_envs, num_blocks)
    if (
        any(isinstance(v, bool) or not isinstance(v, int | np.integer) for v in sizes)
        or min(sizes) < 1
    ):
        raise ValueError(
            f"need positive sizes, got P={num_policies}, N={num_envs}, blocks={num_blocks}"
        )
    n_env = min(num_envs, num_blocks)
    n_pol = min(num_policies, math.ceil(num_blocks / n_env))

    def edges(n: int, k: int) -> list[slice]:
        e = np.linspace(0, n, k + 1).round().astype(int)
        return [slice(int(a), int(b)) for a, b in zip(e[:-1], e[1:], strict=True)]

    return [(ps, es) for ps in edges(num_policies, n_pol) for es in edges(num_envs, n_env)]


def _assemble(
    shape: tuple[int, int], blocks: list[tuple[slice, slice]], parts: list[np.ndarray]
) -> np.ndarray:
    out = np.empty(shape)
    for (ps, es), part in zip(blocks, parts, strict=True):
        out[ps, es] = part
    return out


class EvaluationBackend(abc.ABC):
    """Computes cost matrices; use as a context manager or call :meth:`close`."""

    @abc.abstractmethod
    def evaluate(
        self, factory: CostEvaluatorFactory, theta: np.ndarray, env_seeds: np.ndarray
    ) -> np.ndarray:
        """Cost matrix ``(P, N)`` of policies ``theta (P, q)`` on seeds ``env_seeds (N,)``."""

    def close(self) -> None:
        """Release workers; the backend may be used again afterwards (it restarts them)."""
        return None

    def __enter__(self) -> EvaluationBackend:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class InProcessBackend(EvaluationBackend):
    """Evaluates everything in the calling process (one evaluator per factory, cached)."""

    def __init__(self) -> None:
        self._cache = _EvaluatorCache()

    def evaluate(self, factory, theta, env_seeds) -> np.ndarray:
        theta, seeds = _validate_inputs(theta, env_seeds)
        evaluator = self._cache.get(_factory_key(factory), factory)
        return _checked(evaluator.costs(theta, seeds), theta, seeds)


def _default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1)


def _workers(num_workers) -> int:
    """The worker count: ``num_workers``, or the available CPUs for None."""
    if num_workers is None:
        return _default_workers()
    return check_int("num_workers", num_workers, 1)


class ProcessPoolBackend(EvaluationBackend):
    """A pool of ``spawn`` worker processes, started on first use and kept alive.

    Args:
        num_workers: worker processes (default: CPUs available to this process).
        blocks_per_worker: blocks per worker per call; more than 1 balances uneven work.
        initializer: optional callable run once in each worker (e.g. to set thread counts).
    """

    def __init__(
        self,
        num_workers: int | None = None,
        blocks_per_worker: int = 1,
        initializer: Callable[[], None] | None = None,
    ) -> None:
        self.num_workers = _workers(num_workers)
        self.blocks_per_worker = check_int("blocks_per_worker", blocks_per_worker, 1)
        if initializer is not None and not callable(initializer):
            raise TypeError(f"initializer must be callable or None, got {initializer!r}")
        self._initializer = initializer
        self._executor: ProcessPoolExecutor | None = None

    def _pool(self) -> ProcessPoolExecutor:
        if self._executor is None:
            self._executor = ProcessPoolExecutor(
                max_workers=self.num_workers,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=self._initializer,
            )
        return self._executor

    def evaluate(self, factory, theta, env_seeds) -> np.ndarray:
        theta, seeds = _validate_inputs(theta, env_seeds)
        key = _factory_key(factory)
        blocks = split_blocks(len(theta), len(seeds), self.num_workers * self.blocks_per_worker)
        pool = self._pool()
        futures = [
            pool.submit(_evaluate_block, key, factory, theta[ps], seeds[es]) for ps, es in blocks
        ]
        return _assemble((len(theta), len(seeds)), blocks, [f.result() for f in futures])

    def close(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None


class RayBackend(EvaluationBackend):
    """Ray actors, one per worker, each caching its evaluators.

    Connects to ``address`` if given (an existing cluster), else starts a local cluster with
    ``ray.init(num_cpus=num_workers, include_dashboard=False)`` and shuts it down on
    :meth:`close`. Requires ``pip install .[ray]``.
    """

    def __init__(self, num_workers: int | None = None, address: str | None = None) -> None:
        # Ray is optional (the ray extra): imported only when this backend is made
        try:
            import ray
        except ImportError as err:
            raise ImportError(
                "RayBackend needs Ray: install it with `pip install .[ray]` (or `pip install ray`)"
            ) from err
        self._ray = ray
        self.num_workers = _workers(num_workers)
        self.address = address
        self._started_ray = False
        self._actors: list = []

    def _workers(self) -> list:
        ray = self._ray
        if not ray.is_initialized():
            if self.address is None:
                ray.init(num_cpus=self.num_workers, include_dashboard=False)
            else:
                ray.init(address=self.address)
            self._started_ray = True
        if not self._actors:
            actor_cls = ray.remote(num_cpus=1)(_RayWorker)
            self._actors = [actor_cls.remote() for _ in range(self.num_workers)]
        return self._actors

    def evaluate(self, factory, theta, env_seeds) -> np.ndarray:
        theta, seeds = _validate_inputs(theta, env_seeds)
        key = _factory_key(factory)
        actors = self._workers()
        factory_ref = self._ray.put(factory)
        blocks = split_blocks(len(theta), len(seeds), len(actors))
        refs = [
            actors[k % len(actors)].evaluate.remote(key, factory_ref, theta[ps], seeds[es])
            for k, (ps, es) in enumerate(blocks)
        ]
        return _assemble((len(theta), len(seeds)), blocks, self._ray.get(refs))

    def close(self) -> None:
        for actor in self._actors:
            self._ray.kill(actor)
        self._actors = []
        if self._started_ray:
            self._ray.shutdown()
            self._started_ray = False


class _RayWorker:
    """Actor body (wrapped with ``ray.remote`` lazily so this module imports without Ray)."""

    def __init__(self) -> None:
        self._cache = _EvaluatorCache()

    def evaluate(self, key, factory, theta, env_seeds) -> np.ndarray:
        return _checked(self._cache.get(key, factory).costs(theta, env_seeds), theta, env_seeds)


def make_backend(name: str = "process", num_workers: int | None = None) -> EvaluationBackend:
    """Backend by name: ``"inprocess"``, ``"process"`` (default) or ``"ray"``."""
    if name not in ("inprocess", "process", "ray"):
        raise ValueError(f"backend must be 'inprocess', 'process' or 'ray', got {name!r}")
    if num_workers is not None:
        check_int("num_workers", num_workers, 1)
    if name == "inprocess":
        return InProcessBackend()
    if name == "process":
        return ProcessPoolBackend(num_workers)
    if name == "ray":
        return RayBackend(num_workers)
    raise ValueError(f"backend must be 'inprocess', 'process' or 'ray', got {name!r}")


@dataclass(frozen=True)
class TargetDistanceCost:
    """Synthetic cost with a known optimum, for tests and smoke runs of the pipeline.

    Environment ``E`` (seed ``s``) has target ``t_E = target + noise * z_s`` with
    ``z_s ~ N(0, I)`` drawn from ``np.random.default_rng(s)``; the cost is
    ``1 - exp(-|theta - t_E|^2 / (2 width^2))`` in ``[0, 1)``. It is its own factory
    (``__call__`` returns itself) and needs no heavy objects.
    """

    target: tuple[float, ...]
    width: float = 1.0
    noise: float = 0.0

    def __post_init__(self) -> None:
        if not self.target:
            raise ValueError("target must be non-empty")
        target = np.asarray(self.target, dtype=float)
        if not np.all(np.isfinite(target)):
            i = int(np.flatnonzero(~np.isfinite(target))[0])
            raise ValueError(f"target must be finite, got target[{i}] = {float(target[i])!r}")
        if not (np.isfinite(self.width) and self.width > 0):
            raise ValueError(f"width must be positive and finite, got {self.width}")
        if not (np.isfinite(self.noise) and self.noise >= 0):
            raise ValueError(f"noise must be >= 0 and finite, got {self.noise}")

    def __call__(self) -> TargetDistanceCost:
        return self

    def env_targets(self, env_seeds: np.ndarray) -> np.ndarray:
        """``(N, q)`` targets of the environments."""
        t = np.asarray(self.target, dtype=float)
        z = np.stack([np.random.default_rng(int(s)).standard_normal(t.size) for s in env_seeds])
        return t + self.noise * z

    def costs(self, theta: np.ndarray, env_seeds: np.ndarray) -> np.ndarray:
        theta = np.asarray(theta, dtype=float)
        d2 = ((theta[:, None, :] - self.env_targets(env_seeds)[None]) ** 2).sum(axis=-1)
        return -np.expm1(-d2 / (2.0 * self.width**2))

    def expected_cost(self, mu: np.ndarray, sigma: np.ndarray) -> float:
        """Exact ``E[cost]`` for ``theta ~ N(mu, diag sigma^2)`` and ``E ~ D`` (not a sample)."""
        v = self.width**2 + np.asarray(sigma, dtype=float) ** 2 + self.noise**2
        m = np.asarray(mu, dtype=float) - np.asarray(self.target, dtype=float)
        return float(1.0 - np.prod(np.sqrt(self.width**2 / v)) * np.exp(-0.5 * np.sum(m**2 / v)))
