"""Evaluation backends return the same cost matrix; blocks cover it exactly once."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from drake_funnels.learning.backends import (
    InProcessBackend,
    ProcessPoolBackend,
    TargetDistanceCost,
    make_backend,
    split_blocks,
    worker_stats,
)

FACTORY = TargetDistanceCost(target=(0.5, -1.0, 2.0, 0.0), width=1.5, noise=0.3)


@pytest.fixture(scope="module")
def problem():
    rng = np.random.default_rng(1)
    theta = rng.normal(0.0, 1.5, (7, 4))
    seeds = np.arange(100, 113)
    return theta, seeds


def _direct(theta, seeds):
    """Costs one entry at a time, straight from the definition."""
    t = FACTORY.env_targets(seeds)
    return np.array(
        [[1.0 - np.exp(-np.sum((th - tj) ** 2) / (2 * 1.5**2)) for tj in t] for th in theta]
    )


@pytest.mark.parametrize("p,n,k", [(7, 13, 4), (7, 2, 5), (1, 1, 3), (3, 40, 1)])
def test_split_blocks_partition(p, n, k):
    count = np.zeros((p, n), int)
    for ps, es in split_blocks(p, n, k):
        count[ps, es] += 1
    np.testing.assert_array_equal(count, 1)


def test_in_process_matches_definition(problem):
    theta, seeds = problem
    c = InProcessBackend().evaluate(FACTORY, theta, seeds)
    assert c.shape == (7, 13) and np.all((c >= 0) & (c <= 1))
    np.testing.assert_allclose(c, _direct(theta, seeds), rtol=1e-12, atol=1e-15)


def test_process_pool_matches_in_process_and_reuses_workers(problem):
    theta, seeds = problem
    expected = InProcessBackend().evaluate(FACTORY, theta, seeds)
    with ProcessPoolBackend(num_workers=2, blocks_per_worker=2) as backend:
        for _ in range(2):
            np.testing.assert_array_equal(backend.evaluate(FACTORY, theta, seeds), expected)
        # Fewer environments than blocks: the policy axis is split too.
        np.testing.assert_array_equal(backend.evaluate(FACTORY, theta, seeds[:1]), expected[:, :1])
        stats = [backend._pool().submit(worker_stats).result() for _ in range(4)]
    pids = {pid for pid, _ in stats}
    assert len(pids) <= 2
    # Each worker built the evaluator at most once despite three calls.
    assert all(builds <= 1 for _, builds in stats)


@pytest.mark.skipif(
    importlib.util.find_spec("ray") is None, reason="ray not installed (pip install .[ray])"
)
def test_ray_matches_in_process(problem):
    theta, seeds = problem
    expected = InProcessBackend().evaluate(FACTORY, theta, seeds)
    with make_backend("ray", num_workers=2) as backend:
        np.testing.assert_array_equal(backend.evaluate(FACTORY, theta, seeds), expected)


class _BadRange:
    def __call__(self):
        return self

    def costs(self, theta, env_seeds):
        return np.full((len(theta), len(env_seeds)), 1.5)


def test_bad_inputs_and_outputs_raise(problem):
    theta, seeds = problem
    backend = InProcessBackend()
    with pytest.raises(ValueError, match="in \\[0, 1\\]"):
        backend.evaluate(_BadRange(), theta, seeds)
    with pytest.raises(ValueError, match="integer"):
        backend.evaluate(FACTORY, theta, seeds.astype(float))
    with pytest.raises(ValueError, match="theta must have shape"):
        backend.evaluate(FACTORY, theta[0], seeds)
    with pytest.raises(TypeError, match="picklable"):
        backend.evaluate(lambda: FACTORY, theta, seeds)
    with pytest.raises(ValueError, match="backend must be"):
        make_backend("threads")
    with pytest.raises(ValueError, match="num_workers"):
        ProcessPoolBackend(num_workers=0)
