"""Training the PAC-Bayes prior with Evolution Strategies (paper Sec. IV-B, "Training a Prior").

The prior is ``P0 = N(mu, diag(sigma^2))`` over flat policy weights (``q`` numbers, see
:mod:`drake_funnels.learning.policy`), parameterised by ``psi = (mu, log sigma)`` and
initialised as in Veer et al. 2020 (``mu = 0``, ``sigma = 2``). Each iteration estimates the
gradient of the empirical cost ``C_S_hat(P0) = mean_E E_theta[C(pi_theta; E)]`` with ``K``
antithetic pairs ``theta = mu +/- sigma * eps``, ``eps ~ N(0, I)``, by the score function::

    A_i        = mean_E (C(theta_i; E) - b_E),      b_E = mean_i C(theta_i; E)
    grad_mu    = mean_i A_i * eps_i / sigma
    grad_logsd = mean_i A_i * (eps_i^2 - 1)

(``eps_i`` is ``-eps`` for the minus half). ``b_E`` is a per-environment baseline over the
population; because the estimator is linear in the costs it equals subtracting the population
mean of the per-policy costs, and for ``grad_mu`` the antithetic pairs cancel it exactly. The
estimate is handed to ``torch.optim.Adam`` on the leaf tensors ``(mu, log sigma)``.

Reproducibility: iteration ``it`` draws its noise (and its environment minibatch, if
``ESConfig.envs_per_iteration`` is set) from ``np.random.default_rng([seed, it])``, so no
generator state has to be carried; a checkpoint holds ``mu``, ``log sigma``, the Adam state,
the iteration and the cost history, and resuming reproduces an uninterrupted run exactly
(given a cost evaluator that is a deterministic function of ``(theta, env seed)``).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from matplotlib.figure import Figure  # Agg canvas; no pyplot global state
from tqdm.auto import tqdm

from drake_funnels import __version__
from drake_funnels.checks import check_int, is_int, is_real
from drake_funnels.learning.backends import (
    CostEvaluatorFactory,
    EvaluationBackend,
    ProcessPoolBackend,
)

_CHECKPOINT_VERSION = 1
# Fields that may differ between a checkpointed run and its resumption.
_RESUMABLE_FIELDS = ("iterations", "checkpoint_every")


@dataclass(frozen=True)
class ESConfig:
    """ES prior training settings.

    Attributes:
        iterations: total Adam steps (a resumed run continues up to this number).
        num_pairs: antithetic pairs ``K`` per iteration (population ``2K`` policies).
        learning_rate: Adam step size on ``(mu, log sigma)``.
        betas: Adam ``(beta1, beta2)``.
        init_mu: initial mean of every weight.
        init_sigma: initial standard deviation of every weight (Veer et al. 2020: 2).
        min_sigma: lower clamp on ``sigma`` after each step (keeps ``log sigma`` finite).
        envs_per_iteration: if set, each iteration uses a minibatch of this many environments
            drawn without replacement from ``env_seeds``; ``None`` uses all of them.
        seed: seed of the per-iteration noise streams ``default_rng([seed, it])``.
        checkpoint_every: write the checkpoint every this many iterations (and at the end).
    """

    iterations: int = 200
    num_pairs: int = 50
    learning_rate: float = 0.01
    betas: tuple[float, float] = (0.9, 0.999)
    init_mu: float = 0.0
    init_sigma: float = 2.0
    min_sigma: float = 1e-4
    envs_per_iteration: int | None = None
    seed: int = 0
    checkpoint_every: int = 10

    def __post_init__(self) -> None:
        def need(ok: bool, name: str, what: str) -> None:
            if not ok:
                raise ValueError(f"ESConfig.{name} must be {what}, got {getattr(self, name)!r}")

        def integer(name: str, minimum: int, optional: bool = False) -> None:
            v = getattr(self, name)
            if optional and v is None:
                return
            what = f"None or an int >= {minimum}" if optional else f"an int >= {minimum}"
            need(is_int(v) and v >= minimum, name, what)
            object.__setattr__(self, name, int(v))

        def real(name: str) -> float:
            v = getattr(self, name)
            if not is_real(v):
                raise TypeError(f"ESConfig.{name} must be a real number, got {v!r}")
            return float(v)

        integer("iterations", 0)
        integer("num_pairs", 1)
        lr = real("learning_rate")
        need(math.isfinite(lr) and lr > 0, "learning_rate", "positive and finite")
        betas = self.betas
        need(
            hasattr(betas, "__len__")
            and not isinstance(betas, str | bytes)
            and len(betas) == 2
            and all(is_real(b) and 0.0 <= b < 1.0 for b in betas),
            "betas",
            "two numbers in [0, 1)",
        )
        need(math.isfinite(real("init_mu")), "init_mu", "finite")
        init_sigma = real("init_sigma")
        need(math.isfinite(init_sigma) and init_sigma > 0, "init_sigma", "positive and finite")
        min_sigma = real("min_sigma")
        need(
            math.isfinite(min_sigma) and 0 < min_sigma <= init_sigma,
            "min_sigma",
            "in (0, init_sigma]",
        )
        integer("envs_per_iteration", 1, optional=True)
        integer("seed", 0)
        integer("checkpoint_every", 1)
        object.__setattr__(self, "betas", tuple(float(b) for b in self.betas))


@dataclass(frozen=True)
class GaussianPrior:
    """``N(mu, diag(sigma^2))`` over flat policy weights; ``mu``, ``sigma`` of shape ``(q,)``."""

    mu: np.ndarray
    sigma: np.ndarray

    def __post_init__(self) -> None:
        mu = np.asarray(self.mu, dtype=float)
        sigma = np.asarray(self.sigma, dtype=float)
        if mu.ndim != 1 or sigma.shape != mu.shape:
            raise ValueError(
                f"mu and sigma must be equal 1-D shapes, got {mu.shape}, {sigma.shape}"
            )
        bad = ~np.isfinite(mu)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(f"GaussianPrior.mu must be finite, got mu[{i}] = {float(mu[i])!r}")
        bad = ~(np.isfinite(sigma) & (sigma > 0))
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"GaussianPrior.sigma must be positive and finite, got sigma[{i}] = "
                f"{float(sigma[i])!r}"
            )
        object.__setattr__(self, "mu", mu)
        object.__setattr__(self, "sigma", sigma)

    @property
    def num_params(self) -> int:
        return self.mu.size

    def sample(self, num: int, seed: int | np.random.Generator) -> np.ndarray:
        """``(num, q)`` i.i.d. weight vectors (e.g. the ``m`` policies of the PAC-Bayes step)."""
        if not (is_int(num) and num >= 0):
            raise ValueError(f"GaussianPrior.sample: num must be an integer >= 0, got {num!r}")
        rng = np.random.default_rng(seed)
        return self.mu + self.sigma * rng.standard_normal((num, self.num_params))


@dataclass
class ESHistory:
    """Per-iteration statistics of the sampled population (one entry per iteration).

    ``mean_cost`` is the Monte-Carlo estimate of the empirical cost of the prior *before* that
    iteration's update (mean over the ``2K`` policies and the environments used);
    ``std_cost`` / ``min_cost`` are over the per-policy mean costs; ``mean_sigma`` is the
    mean of ``sigma`` before the update.
    """

    iteration: list[int] = field(default_factory=list)
    mean_cost: list[float] = field(default_factory=list)
    std_cost: list[float] = field(default_factory=list)
    min_cost: list[float] = field(default_factory=list)
    mean_sigma: list[float] = field(default_factory=list)

    def append(self, it: int, costs: np.ndarray, sigma: np.ndarray) -> None:
        per_policy = costs.mean(axis=1)
        self.iteration.append(int(it))
        self.mean_cost.append(float(costs.mean()))
        self.std_cost.append(float(per_policy.std()))
        self.min_cost.append(float(per_policy.min()))
        self.mean_sigma.append(float(sigma.mean()))

    def to_dict(self) -> dict[str, list]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ESHistory:
        return cls(**{k: list(v) for k, v in d.items()})

    def save(self, path: str | os.PathLike) -> Path:
        """Write the cost curve: ``.json`` (default) or ``.npz`` by suffix."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.suffix == ".npz":
            np.savez(path, **{k: np.asarray(v) for k, v in self.to_dict().items()})
        else:
            path.write_text(json.dumps(self.to_dict(), indent=1))
        return path


@dataclass
class ESResult:
    """Trained prior, its cost history, and what produced it."""

    prior: GaussianPrior
    history: ESHistory
    config: ESConfig
    env_seeds: np.ndarray

    def save(self, path: str | os.PathLike) -> Path:
        """Write ``path`` (``.npz``: mu, sigma, env_seeds, history) and a ``.json`` sidecar."""
        path = Path(path).with_suffix(".npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        hist = {f"history_{k}": np.asarray(v) for k, v in self.history.to_dict().items()}
        np.savez(path, mu=self.prior.mu, sigma=self.prior.sigma, env_seeds=self.env_seeds, **hist)
        sidecar = {
            "stage": "es_prior",
            "config": asdict(self.config),
            "num_params": self.prior.num_params,
            "env_seeds": _seed_summary(self.env_seeds),
            "final_mean_cost": self.history.mean_cost[-1] if self.history.mean_cost else None,
            "versions": _versions(),
        }
        path.with_suffix(".json").write_text(json.dumps(sidecar, indent=1))
        return path


def load_prior(path: str | os.PathLike) -> GaussianPrior:
    """Read the prior written by :meth:`ESResult.save`."""
    with np.load(Path(path).with_suffix(".npz")) as data:
        return GaussianPrior(mu=data["mu"], sigma=data["sigma"])


def _versions() -> dict[str, str]:
    return {
        "drake_funnels": __version__,
        "numpy": np.__version__,
        "torch": torch.__version__,
    }


def _seed_summary(seeds: np.ndarray) -> dict:
    return {
        "count": int(seeds.size),
        "min": int(seeds.min()),
        "max": int(seeds.max()),
        "sha256": hashlib.sha256(np.ascontiguousarray(seeds, dtype=np.int64).tobytes()).hexdigest(),
    }


def es_gradient(
    costs: np.ndarray, eps: np.ndarray, sigma: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Antithetic score-function gradient of the expected cost.

    Args:
        costs: ``(2K, N)``; rows ``0..K-1`` for ``mu + sigma * eps``, rows ``K..2K-1`` for
            ``mu - sigma * eps``.
        eps: ``(K, q)`` standard normal noise.
        sigma: ``(q,)`` current standard deviations.

    Returns:
        ``(grad_mu, grad_log_sigma)``, each ``(q,)``.
    """
    k = eps.shape[0]
    if costs.ndim != 2 or costs.shape[0] != 2 * k:
        raise ValueError(f"costs must have shape (2K={2 * k}, N), got {costs.shape}")
    adv = (costs - costs.mean(axis=0, keepdims=True)).mean(axis=1)  # per-environment baseline
    a_plus, a_minus = adv[:k, None], adv[k:, None]
    grad_mu = ((a_plus - a_minus) * eps).sum(axis=0) / (2 * k) / sigma
    grad_log_sigma = ((a_plus + a_minus) * (eps**2 - 1.0)).sum(axis=0) / (2 * k)
    return grad_mu, grad_log_sigma


def _seeds_sha(seeds: np.ndarray) -> str:
    return _seed_summary(seeds)["sha256"]


def _save_checkpoint(path: Path, state: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | os.PathLike) -> dict:
    """The checkpoint dict: mu, log_sigma, optimizer, iteration, history, config, ..."""
    state = torch.load(Path(path), weights_only=True)
    if state.get("version") != _CHECKPOINT_VERSION:
        raise ValueError(f"{path}: unsupported checkpoint version {state.get('version')!r}")
    return state


def _checked_seeds(env_seeds, config: ESConfig) -> np.ndarray:
    """``env_seeds`` as int64; raises unless they are distinct integers, at least
    ``config.envs_per_iteration`` of them."""
    seeds = np.asarray(env_seeds)
    if seeds.ndim != 1 or seeds.size == 0 or not np.issubdtype(seeds.dtype, np.integer):
        raise ValueError(f"env_seeds must be a non-empty 1-D integer array, got {seeds!r}")
    if np.unique(seeds).size != seeds.size:
        raise ValueError("env_seeds contains duplicates")
    if config.envs_per_iteration is not None and config.envs_per_iteration > seeds.size:
        raise ValueError(
            f"envs_per_iteration={config.envs_per_iteration} exceeds the {seeds.size} env_seeds"
        )
    return seeds.astype(np.int64)


def _start_mean(init_mean, q: int, config: ESConfig) -> np.ndarray:
    """The initial ``mu`` (q,): ``init_mean``, or ``config.init_mu`` everywhere."""
    if init_mean is None:
        return np.full(q, config.init_mu)
    start_mu = np.asarray(init_mean, dtype=np.float64)
    if start_mu.shape != (q,) or not np.all(np.isfinite(start_mu)):
        raise ValueError(
            f"init_mean must be {q} finite numbers (num_params), got shape {start_mu.shape}"
        )
    return start_mu


def _es_step(it, factory, backend, seeds, config: ESConfig, mu, log_sigma, opt, history):
    """Iteration ``it``: the antithetic population's costs (recorded in ``history``), the
    gradient estimate and one Adam step on ``(mu, log sigma)``; returns the iteration's sigma."""
    rng = np.random.default_rng([config.seed, it])
    eps = rng.standard_normal((config.num_pairs, mu.shape[0]))
    batch = seeds
    if config.envs_per_iteration is not None:
        batch = rng.choice(seeds, size=config.envs_per_iteration, replace=False)
    m = mu.detach().numpy()
    sigma = np.exp(log_sigma.detach().numpy())
    theta = np.concatenate([m + sigma * eps, m - sigma * eps])
    costs = np.asarray(backend.evaluate(factory, theta, batch))
    g_mu, g_log_sigma = es_gradient(costs, eps, sigma)
    history.append(it, costs, sigma)

    mu.grad = torch.from_numpy(g_mu)
    log_sigma.grad = torch.from_numpy(g_log_sigma)
    opt.step()
    with torch.no_grad():
        log_sigma.clamp_(min=math.log(config.min_sigma))
    return sigma


def train_prior(
    factory: CostEvaluatorFactory,
    num_params: int,
    env_seeds: np.ndarray,
    config: ESConfig | None = None,
    backend: EvaluationBackend | None = None,
    checkpoint_path: str | os.PathLike | None = None,
    resume: bool = False,
    progress: bool = True,
    init_mean: np.ndarray | None = None,
    progress_desc: str | None = None,
) -> ESResult:
    """Train ``P0`` by ES on the environments ``env_seeds`` (the prior's set ``S_hat``).

    Args:
        factory: picklable cost evaluator factory (see :mod:`.backends`); costs in ``[0, 1]``.
        num_params: ``q``, the policy weight count (``policy.num_parameters(arch)``).
        env_seeds: ``(N,)`` integer seeds of ``S_hat`` (disjoint from the bound's set ``S``).
        config: :class:`ESConfig` (defaults if ``None``).
        backend: evaluation backend; ``None`` starts a :class:`ProcessPoolBackend` and closes
            it on return. A backend passed in is left open.
        checkpoint_path: checkpoint file (``torch.save`` format), written every
            ``config.checkpoint_every`` iterations and at the end; ``None`` disables it.
        resume: continue from ``checkpoint_path`` if that file exists (else start afresh).
            Its config must equal ``config`` up to ``iterations`` and ``checkpoint_every``,
            and its environments and ``num_params`` must match.
        progress: show a tqdm progress bar.
        init_mean: ``(q,)`` initial ``mu`` (e.g. a policy cloned from an expert on the same
            ``S_hat``, :mod:`.expert`) instead of ``config.init_mu`` everywhere. A resumed run
            must have started from the same one.
        progress_desc: the progress bar's label (default "ES prior").
    """
    config = ESConfig() if config is None else config
    q = check_int("num_params", num_params, 1)
    seeds = _checked_seeds(env_seeds, config)
    if resume and checkpoint_path is None:
        raise ValueError("resume=True needs a checkpoint_path")
    start_mu = _start_mean(init_mean, q, config)
    start_sha = hashlib.sha256(np.ascontiguousarray(start_mu).tobytes()).hexdigest()

    mu = torch.tensor(start_mu, dtype=torch.float64, requires_grad=True)
    log_sigma = torch.full(
        (q,), math.log(config.init_sigma), dtype=torch.float64, requires_grad=True
    )
    opt = torch.optim.Adam([mu, log_sigma], lr=config.learning_rate, betas=config.betas)
    history = ESHistory()
    start = 0

    ckpt = Path(checkpoint_path) if checkpoint_path is not None else None
    if resume and ckpt is not None and ckpt.exists():
        state = load_checkpoint(ckpt)
        _check_resumable(state, config, q, seeds, ckpt)
        if state.get("init_mean_sha256", start_sha) != start_sha:
            raise ValueError(f"{ckpt}: checkpoint started from a different init_mean")
        with torch.no_grad():
            mu.copy_(state["mu"])
            log_sigma.copy_(state["log_sigma"])
        opt.load_state_dict(state["optimizer"])
        history = ESHistory.from_dict(state["history"])
        start = int(state["iteration"])

    def checkpoint(iteration: int) -> None:
        if ckpt is None:
            return
        _save_checkpoint(
            ckpt,
            {
                "version": _CHECKPOINT_VERSION,
                "iteration": iteration,
                "mu": mu.detach().clone(),
                "log_sigma": log_sigma.detach().clone(),
                "optimizer": opt.state_dict(),
                "history": history.to_dict(),
                "config": asdict(config),
                "num_params": q,
                "env_seeds_sha256": _seeds_sha(seeds),
                "init_mean_sha256": start_sha,
                # No generator state: iteration `it` uses np.random.default_rng([seed, it]).
                "rng": {"scheme": "numpy default_rng([seed, iteration])", "seed": config.seed},
            },
        )

    own_backend = backend is None
    backend = ProcessPoolBackend() if own_backend else backend
    try:
        bar = tqdm(
            range(start, config.iterations),
            initial=start,
            total=config.iterations,
            disable=not progress,
            desc=progress_desc or "ES prior",
            unit="iteration",
        )
        for it in bar:
            sigma = _es_step(it, factory, backend, seeds, config, mu, log_sigma, opt, history)
            bar.set_postfix(cost=f"{history.mean_cost[-1]:.3f}", sigma=f"{sigma.mean():.3g}")
            if (it + 1) % config.checkpoint_every == 0 or it + 1 == config.iterations:
                checkpoint(it + 1)
        bar.close()
    finally:
        if own_backend:
            backend.close()

    prior = GaussianPrior(mu=mu.detach().numpy().copy(), sigma=log_sigma.detach().exp().numpy())
    return ESResult(prior=prior, history=history, config=config, env_seeds=seeds)


def _check_resumable(state: dict, config: ESConfig, q: int, seeds: np.ndarray, path: Path) -> None:
    saved = dict(state["config"])
    now = asdict(config)
    saved["betas"] = tuple(saved["betas"])
    diff = [f for f in now if f not in _RESUMABLE_FIELDS and saved.get(f) != now[f]]
    if diff:
        raise ValueError(
            f"{path}: checkpoint config differs in {diff} "
            f"({[saved.get(f) for f in diff]} vs {[now[f] for f in diff]})"
        )
    if state["num_params"] != q:
        raise ValueError(f"{path}: checkpoint has num_params={state['num_params']}, not {q}")
    if state["env_seeds_sha256"] != _seeds_sha(seeds):
        raise ValueError(f"{path}: checkpoint was trained on different env_seeds")
    if state["iteration"] > config.iterations:
        raise ValueError(
            f"{path}: checkpoint is at iteration {state['iteration']} > "
            f"config.iterations={config.iterations}"
        )


def plot_cost_curve(history: ESHistory, path: str | os.PathLike) -> Path:
    """Plot the ES cost curve (mean +/- std over policies, and the best policy) to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    it = np.asarray(history.iteration)
    mean = np.asarray(history.mean_cost)
    std = np.asarray(history.std_cost)
    fig = Figure(figsize=(5.0, 3.2), layout="constrained")
    ax = fig.add_subplot()
    ax.plot(it, mean, label="population mean")
    ax.fill_between(it, mean - std, mean + std, alpha=0.25, label="+/- std over policies")
    ax.plot(it, history.min_cost, lw=0.8, ls="--", label="best policy")
    ax.set_xlabel("ES iteration")
    ax.set_ylabel(r"empirical cost on $\hat S$")
    ax.set_ylim(bottom=0.0)
    ax.legend(loc="upper right", fontsize="small")
    fig.savefig(path, dpi=120)
    return path
