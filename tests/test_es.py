"""ES prior training: gradient estimator, improvement on a known optimum, exact resume."""

from __future__ import annotations

import json

import numpy as np
import pytest

from drake_funnels.learning.backends import InProcessBackend, TargetDistanceCost
from drake_funnels.learning.es import (
    ESConfig,
    ESHistory,
    es_gradient,
    load_checkpoint,
    load_prior,
    plot_cost_curve,
    train_prior,
)

TARGET = np.array([1.5, -1.0, 2.0, 0.5, -2.0, 1.0])
COST = TargetDistanceCost(target=tuple(TARGET), width=3.0, noise=0.3)


def test_gradient_estimator_matches_analytic_gradient():
    # Cost sum(theta^2): E = |mu|^2 + sum(sigma^2), so d/dmu = 2 mu, d/dlog(sigma) = 2 sigma^2.
    rng = np.random.default_rng(0)
    k = 20000
    mu, sigma = np.array([0.5, -1.0, 2.0]), np.array([0.3, 1.0, 0.7])
    eps = rng.standard_normal((k, 3))
    theta = np.concatenate([mu + sigma * eps, mu - sigma * eps])
    costs = (theta**2).sum(axis=1, keepdims=True)  # one environment
    g_mu, g_ls = es_gradient(costs, eps, sigma)
    # Per-pair terms of each estimator give its standard error; allow 4 of them.
    c_plus, c_minus = costs[:k, 0, None], costs[k:, 0, None]
    pair_mu = 0.5 * (c_plus - c_minus) * eps / sigma
    pair_ls = (0.5 * (c_plus + c_minus) - costs.mean()) * (eps**2 - 1)
    for est, pairs, exact in [(g_mu, pair_mu, 2 * mu), (g_ls, pair_ls, 2 * sigma**2)]:
        np.testing.assert_allclose(est, pairs.mean(axis=0), rtol=1e-10, atol=1e-12)
        stderr = pairs.std(axis=0) / np.sqrt(k)
        assert np.all(np.abs(est - exact) < 4 * stderr), (est, exact, stderr)
        assert np.all(stderr < 0.1 * np.abs(exact))  # the check is not vacuous


def test_es_moves_prior_to_known_optimum(tmp_path):
    config = ESConfig(iterations=100, num_pairs=16, learning_rate=0.1, seed=3)
    q = TARGET.size
    before = COST.expected_cost(np.zeros(q), np.full(q, config.init_sigma))
    result = train_prior(COST, q, np.arange(8), config, backend=InProcessBackend(), progress=False)
    after = COST.expected_cost(result.prior.mu, result.prior.sigma)
    # Exact expected cost over theta ~ P0 and E ~ D: ~0.80 at Veer20's init, optimum ~0.03.
    assert before > 0.75
    assert after < 0.10
    assert np.linalg.norm(result.prior.mu - TARGET) < 0.15 * np.linalg.norm(TARGET)
    assert result.prior.sigma.max() < 0.5
    h = result.history
    assert len(h.mean_cost) == 100 and np.mean(h.mean_cost[-10:]) < 0.25 * h.mean_cost[0]

    path = result.save(tmp_path / "prior")
    prior = load_prior(path)
    np.testing.assert_array_equal(prior.mu, result.prior.mu)
    np.testing.assert_array_equal(prior.sigma, result.prior.sigma)
    sidecar = json.loads(path.with_suffix(".json").read_text())
    assert sidecar["env_seeds"]["count"] == 8 and sidecar["config"]["seed"] == 3
    assert prior.sample(40, seed=0).shape == (40, q)
    h.save(tmp_path / "curve.json")
    assert ESHistory.from_dict(json.loads((tmp_path / "curve.json").read_text())) == h
    png = plot_cost_curve(h, tmp_path / "curve.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


class _Interrupting(InProcessBackend):
    """Raises on the given evaluation call, like a killed job."""

    def __init__(self, fail_on_call: int):
        super().__init__()
        self.calls, self.fail_on_call = 0, fail_on_call

    def evaluate(self, factory, theta, env_seeds):
        self.calls += 1
        if self.calls == self.fail_on_call:
            raise KeyboardInterrupt
        return super().evaluate(factory, theta, env_seeds)


def test_resume_reproduces_uninterrupted_run(tmp_path):
    config = ESConfig(
        iterations=10, num_pairs=4, learning_rate=0.05, envs_per_iteration=5, checkpoint_every=3
    )
    seeds, q = np.arange(20, 32), TARGET.size
    full = train_prior(COST, q, seeds, config, backend=InProcessBackend(), progress=False)

    ckpt = tmp_path / "es.pt"
    with pytest.raises(KeyboardInterrupt):
        train_prior(COST, q, seeds, config, _Interrupting(8), ckpt, progress=False)
    assert load_checkpoint(ckpt)["iteration"] == 6
    resumed = train_prior(
        COST, q, seeds, config, InProcessBackend(), ckpt, resume=True, progress=False
    )
    np.testing.assert_array_equal(resumed.prior.mu, full.prior.mu)
    np.testing.assert_array_equal(resumed.prior.sigma, full.prior.sigma)
    assert resumed.history == full.history
    assert load_checkpoint(ckpt)["iteration"] == 10

    with pytest.raises(ValueError, match="learning_rate"):
        other = ESConfig(**{**config.__dict__, "learning_rate": 0.01})
        train_prior(COST, q, seeds, other, InProcessBackend(), ckpt, resume=True, progress=False)
    with pytest.raises(ValueError, match="different env_seeds"):
        train_prior(COST, q, seeds + 1, config, InProcessBackend(), ckpt, resume=True)


@pytest.mark.parametrize(
    "kwargs,field",
    [
        ({"num_pairs": 0}, "num_pairs"),
        ({"learning_rate": -1.0}, "learning_rate"),
        ({"init_sigma": 0.0}, "init_sigma"),
        ({"iterations": 2.5}, "iterations"),
        ({"checkpoint_every": 0}, "checkpoint_every"),
        ({"betas": (0.9, 1.0)}, "betas"),
        ({"envs_per_iteration": 0}, "envs_per_iteration"),
    ],
)
def test_bad_config_raises(kwargs, field):
    with pytest.raises(ValueError, match=f"ESConfig.{field}"):
        ESConfig(**kwargs)


def test_bad_arguments_raise():
    backend = InProcessBackend()
    with pytest.raises(ValueError, match="envs_per_iteration=9 exceeds"):
        train_prior(COST, 6, np.arange(8), ESConfig(envs_per_iteration=9), backend)
    with pytest.raises(ValueError, match="duplicates"):
        train_prior(COST, 6, np.array([1, 1]), ESConfig(), backend)
    with pytest.raises(ValueError, match="checkpoint_path"):
        train_prior(COST, 6, np.arange(8), ESConfig(), backend, resume=True)
    with pytest.raises(ValueError, match="num_params"):
        train_prior(COST, 0, np.arange(8), ESConfig(), backend)


def test_init_mean_starts_es_there_and_guards_resume(tmp_path):
    """ES from a given mean (a cloned expert) starts there: the first population is centred on
    it, and a checkpoint made from one mean refuses to resume from another."""
    config = ESConfig(iterations=4, num_pairs=3, learning_rate=0.05, checkpoint_every=2)
    q, seeds = TARGET.size, np.arange(6)
    start = TARGET + 0.1
    ckpt = tmp_path / "es.pt"
    near = train_prior(
        COST, q, seeds, config, InProcessBackend(), ckpt, progress=False, init_mean=start
    )
    far = train_prior(COST, q, seeds, config, InProcessBackend(), progress=False)
    # Started near the optimum, the population's cost is already low; from zeros it is not.
    assert near.history.mean_cost[0] < far.history.mean_cost[0]
    assert np.linalg.norm(near.prior.mu - start) <= 4 * 0.05 * np.sqrt(q) + 1e-12
    with pytest.raises(ValueError, match="different init_mean"):
        train_prior(
            COST,
            q,
            seeds,
            config,
            InProcessBackend(),
            ckpt,
            resume=True,
            progress=False,
            init_mean=start + 1.0,
        )
    with pytest.raises(ValueError, match="init_mean must be 6 finite"):
        train_prior(COST, q, seeds, config, InProcessBackend(), init_mean=np.full(q, np.nan))
