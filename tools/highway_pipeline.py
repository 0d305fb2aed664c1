"""The car pipeline end to end: funnels -> prior -> bound -> evaluate (paper Sec. VI-A, Table I).

    .venv/bin/python tools/highway_pipeline.py --scale small --out out/pipeline_small
    .venv/bin/python tools/highway_pipeline.py --scale paper --out out/paper

Stages (each writes files the next one reads; ``.npz`` arrays with ``.json`` sidecars):

- ``funnels``: the composable interval funnel library (``car.funnel_library()``), saved under
  ``OUT/funnel_library`` with ``OUT/funnel_library.json`` (hash, method, composability).
- ``prior``: per variant, the ES prior ``N(mu, diag sigma^2)`` trained on the prior seeds S_hat
  (``OUT/<variant>/prior.npz``, a checkpoint to resume from, the cost curve ``.json``/``.png``).
  With ``clone`` set (the default at every scale) ES starts from a policy cloned from the
  hindsight expert on S_hat (``drake_funnels.learning.expert``; ``OUT/<variant>/expert.npz``
  and ``.json``: the clone's weights, the expert's cost on S_hat, the cloning statistics):
  ES from Veer et al.'s ``mu = 0``, ``sigma = 2`` settles on "always keep the lane".
- ``bound``: m policies drawn from the prior (recorded seed), their N x m funnel-sequence cost
  matrix on the bound seeds S, the PAC-Bayes posterior and ``certificate.json``; every bound
  is logged in ``bound_log.jsonl`` (delta is split over the bounds logged there).
- ``evaluate``: the posterior on the test seeds without and with disturbances
  (``drake_funnels.learning.evaluation``), with Hoeffding intervals, beside the bound.

Variants: ``funnels`` (the method) and ``nominal`` (the paper's ablation: trained and certified
with zero-width funnels, i.e. nominal trajectories; its bound covers only the undisturbed
nominal cost). Each variant has its own bound log. Seeds: one ``SeedPlan`` (prior, bound, test
ranges laid end to end, disjoint) shared by both, stored in ``OUT/seeds.json``; an output
folder made at another scale is refused.

Resume: a stage whose outputs exist is skipped unless ``--force`` names it (or ``all``); an
interrupted prior stage continues from its checkpoint. ``OUT/timings.json`` holds the seconds
of every stage that ran and ``OUT/summary.json`` the table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from drake_funnels.learning import policy
from drake_funnels.learning.backends import make_backend
from drake_funnels.learning.bound_log import BoundLog
from drake_funnels.learning.certificate import Certificate, compute_certificate, hash_file_tree
from drake_funnels.learning.es import ESConfig, load_prior, plot_cost_curve, train_prior
from drake_funnels.learning.evaluation import EvaluationConfig, evaluate_posterior
from drake_funnels.learning.expert import CloneConfig, behaviour_clone, expert_dataset
from drake_funnels.learning.highway_costs import (
    NOMINAL_METHOD,
    HighwayCostFactory,
    funnels_hash,
    load_funnels,
)
from drake_funnels.learning.seeds import SeedPlan

STAGES = ("funnels", "prior", "bound", "evaluate")
VARIANTS = ("funnels", "nominal")


@dataclass(frozen=True)
class PipelineScale:
    """Sizes of one run.

    Attributes:
        n_prior, n_bound, n_test: environments of S_hat, S and the test set.
        m: policies drawn from the prior for the bound.
        delta: total confidence parameter of each variant's bound log.
        K: decisions per episode.
        es: ES settings of the prior.
        evaluation: settings of the test-set evaluation.
        policy_seed: draws the m policies.
        clone: behaviour cloning of the hindsight expert that initialises ES's mean (None:
            ES from ``es.init_mu``, Veer et al.'s recipe).
    """

    n_prior: int
    n_bound: int
    n_test: int
    m: int
    delta: float
    K: int
    es: ESConfig
    evaluation: EvaluationConfig
    policy_seed: int = 0
    clone: CloneConfig | None = None

    def seed_plan(self) -> SeedPlan:
        return SeedPlan.default(self.n_prior, self.n_bound, self.n_test)


SCALES = {
    # For tests and the notebook under test: seconds per stage.
    "tiny": PipelineScale(
        n_prior=12,
        n_bound=40,
        n_test=24,
        m=4,
        delta=0.05,
        K=10,
        es=ESConfig(
            iterations=2, num_pairs=3, learning_rate=1e-3, init_sigma=5e-3, checkpoint_every=1
        ),
        evaluation=EvaluationConfig(num_signals=1, group_size=10**6),
        clone=CloneConfig(epochs=2, batch_size=256),
    ),
    # The README's main job: a few minutes on 2 cores.
    "small": PipelineScale(
        n_prior=200,
        n_bound=500,
        n_test=500,
        m=20,
        delta=0.01,
        K=10,
        es=ESConfig(
            iterations=20,
            num_pairs=10,
            learning_rate=1e-3,
            init_sigma=5e-3,
            envs_per_iteration=100,
            checkpoint_every=5,
        ),
        evaluation=EvaluationConfig(num_signals=2, group_size=10**6),
        clone=CloneConfig(epochs=100, batch_size=1024),
    ),
    # The paper's Table I sizes (N = 4000, m = 40, delta = 0.01, K = 10).
    "paper": PipelineScale(
        n_prior=1000,
        n_bound=4000,
        n_test=10000,
        m=40,
        delta=0.01,
        K=10,
        es=ESConfig(
            iterations=50,
            num_pairs=25,
            learning_rate=1e-3,
            init_sigma=5e-3,
            envs_per_iteration=500,
            checkpoint_every=5,
        ),
        evaluation=EvaluationConfig(num_signals=2, group_size=2500),
        clone=CloneConfig(epochs=200, batch_size=2048),
    ),
}


def _write_json(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1, default=_jsonable))


def _jsonable(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if dataclasses.is_dataclass(x):
        return asdict(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


class Pipeline:
    """The stages over one output folder (module docstring)."""

    def __init__(
        self, out: Path, scale: str, backend, variants=VARIANTS, progress=True, from_scratch=False
    ):
        self.out = Path(out)
        self.scale_name = scale + ("+es-from-scratch" if from_scratch else "")
        self.scale = from_scratch_scale(SCALES[scale]) if from_scratch else SCALES[scale]
        self.backend = backend
        self.variants = tuple(variants)
        self.progress = progress
        self.seeds = self.scale.seed_plan()
        self.timings = self._read(self.out / "timings.json", {})
        self._check_seed_plan()

    # -- bookkeeping ------------------------------------------------------------------
    @staticmethod
    def _read(path: Path, default):
        return json.loads(path.read_text()) if path.exists() else default

    def _check_seed_plan(self) -> None:
        path = self.out / "seeds.json"
        record = {"scale": self.scale_name, "seed_plan": self.seeds.to_dict()}
        if path.exists():
            saved = json.loads(path.read_text())
            if saved != record:
                raise ValueError(
                    f"{self.out} was made at scale {saved.get('scale')!r} with seeds "
                    f"{saved.get('seed_plan')}; use another --out for scale {self.scale_name!r}"
                )
        else:
            _write_json(path, record)

    def dir(self, variant: str) -> Path:
        return self.out / variant

    @property
    def funnel_dir(self) -> Path:
        return self.out / "funnel_library"

    def factory(self, variant: str) -> HighwayCostFactory:
        return HighwayCostFactory(
            funnel_dir=str(self.funnel_dir), funnels=variant == "funnels", K=self.scale.K
        )

    def outputs(self, stage: str, variant: str | None) -> list[Path]:
        if stage == "funnels":
            return [self.funnel_dir / "library.json", self.out / "funnel_library.json"]
        d = self.dir(variant)
        return {
            "prior": [d / "prior.npz", d / "prior.json", d / "cost_curve.json"],
            "bound": [d / "bound.npz", d / "bound.json", d / "certificate.json"],
            "evaluate": [d / "evaluation.npz", d / "evaluation.json"],
        }[stage]

    def run(self, stages=STAGES, force=()) -> dict:
        """Runs ``stages`` in order, skipping those whose outputs exist (unless forced);
        returns ``{stage[/variant]: "ran" | "skipped"}``."""
        status = {}
        for stage in STAGES:
            if stage not in stages:
                continue
            for variant in [None] if stage == "funnels" else self.variants:
                key = stage if variant is None else f"{stage}/{variant}"
                done = all(p.exists() for p in self.outputs(stage, variant))
                if done and stage not in force and "all" not in force:
                    status[key] = "skipped"
                    continue
                start = time.perf_counter()
                getattr(self, f"stage_{stage}")(*([] if variant is None else [variant]))
                self.timings[key] = time.perf_counter() - start
                _write_json(self.out / "timings.json", self.timings)
                status[key] = "ran"
        self.write_summary()
        return status

    # -- stages -----------------------------------------------------------------------
    def stage_funnels(self) -> None:
        from drake_funnels import car

        start = time.perf_counter()
        library = car.funnel_library(progress=self.progress)
        library.check_composable()
        library.save(self.funnel_dir)
        first = next(iter(library))
        _write_json(
            self.out / "funnel_library.json",
            {
                "stage": "funnels",
                "method": library.method,
                "hash": library.hash(),
                "names": library.names,
                "composability": library.composability_matrix().tolist(),
                "disturbance_bound": car.DISTURBANCE_BOUND.tolist(),
                "soundness": first.soundness,
                "seconds": time.perf_counter() - start,
            },
        )

    def expert_mean(self, variant: str) -> np.ndarray | None:
        """The clone of the hindsight expert on S_hat (``OUT/<variant>/expert.npz``, made on
        first use), or None without ``scale.clone``."""
        if self.scale.clone is None:
            return None
        path = self.dir(variant) / "expert.npz"
        if path.exists():
            with np.load(path) as data:
                return data["theta"]
        start = time.perf_counter()
        factory = self.factory(variant)
        prior_seeds = self.seeds.prior.seeds()
        data = expert_dataset(factory(), prior_seeds, self.scale.K)
        theta, stats = behaviour_clone(
            data["obs"], data["optimal"], config=self.scale.clone, progress=self.progress
        )
        clone_cost = factory().costs(theta[None], prior_seeds)[0]
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, theta=theta, oracle_cost=data["oracle_cost"], clone_cost=clone_cost)
        _write_json(
            path.with_suffix(".json"),
            {
                "stage": "expert",
                "what": "hindsight expert (dynamic programming over funnel costs) on the prior "
                "seeds S_hat, cloned into the policy network; ES starts from the clone",
                "prior_seeds": self.seeds.prior.to_dict(),
                "expert_cost_S_hat": float(data["oracle_cost"].mean()),
                "clone_cost_S_hat": float(clone_cost.mean()),
                "clone": asdict(self.scale.clone),
                **stats,
                "seconds": time.perf_counter() - start,
            },
        )
        return theta

    def stage_prior(self, variant: str) -> None:
        d = self.dir(variant)
        init_mean = self.expert_mean(variant)
        result = train_prior(
            self.factory(variant),
            policy.num_parameters(),
            self.seeds.prior.seeds(),
            self.scale.es,
            backend=self.backend,
            checkpoint_path=d / "prior_checkpoint.pt",
            resume=True,
            progress=self.progress,
            init_mean=init_mean,
        )
        result.save(d / "prior.npz")
        result.history.save(d / "cost_curve.json")
        plot_cost_curve(result.history, d / "cost_curve.png")

    def stage_bound(self, variant: str) -> None:
        d = self.dir(variant)
        factory = self.factory(variant)
        prior = load_prior(d / "prior.npz")
        theta = prior.sample(self.scale.m, self.scale.policy_seed)
        seeds = self.seeds.bound.seeds()
        start = time.perf_counter()
        costs = self.backend.evaluate(factory, theta, seeds).T  # N x m
        t_costs = time.perf_counter() - start
        funnels = load_funnels(factory.funnel_dir, factory.funnels)
        names = [p.name for p in _primitives()]
        method = funnels.method if factory.funnels else NOMINAL_METHOD
        start = time.perf_counter()
        cert = compute_certificate(
            costs,
            self.seeds,
            seeds,
            self.scale.delta,
            BoundLog(d / "bound_log.jsonl"),
            funnel_method=method,
            funnel_library_hash=funnels_hash(funnels, names),
            observe="nominal",
            prior_hash=hash_file_tree(d / "prior.npz"),
            policy_seed=self.scale.policy_seed,
        )
        t_posterior = time.perf_counter() - start
        cert.save(d / "certificate.json")
        np.savez(d / "bound.npz", costs=costs, theta=theta, bound_seeds=seeds, p=np.array(cert.p))
        _write_json(
            d / "bound.json",
            {
                "stage": "bound",
                "variant": variant,
                "factory": asdict(factory),
                "n": int(costs.shape[0]),
                "m": int(costs.shape[1]),
                "policy_seed": self.scale.policy_seed,
                "policy_costs": costs.mean(axis=0),
                "cost_matrix_seconds": t_costs,
                "posterior_seconds": t_posterior,
                "quadratic_bound": cert.quadratic_bound,
                "kl_inverse_bound": cert.kl_inverse_bound,
                "emp_cost": cert.emp_cost,
                "kl": cert.kl,
                "n_bounds": cert.n_bounds,
            },
        )

    def stage_evaluate(self, variant: str) -> None:
        d = self.dir(variant)
        cert = Certificate.load(d / "certificate.json")
        with np.load(d / "bound.npz") as data:
            theta = data["theta"]
        result = evaluate_posterior(
            self.factory(variant),
            theta,
            np.array(cert.p),
            self.seeds.test.seeds(),
            self.backend,
            self.scale.evaluation,
            progress=self.progress,
        )
        result.extra = {
            "variant": variant,
            "quadratic_bound": cert.quadratic_bound,
            "kl_inverse_bound": cert.kl_inverse_bound,
            "emp_cost": cert.emp_cost,
            "funnel_method": cert.funnel_method,
        }
        result.save(d / "evaluation.npz")

    # -- report -----------------------------------------------------------------------
    def summary(self) -> dict:
        rows = {}
        for variant in self.variants:
            d = self.dir(variant)
            if not (d / "evaluation.json").exists():
                continue
            ev = json.loads((d / "evaluation.json").read_text())
            cert = json.loads((d / "certificate.json").read_text())
            rows[variant] = {
                "bound_quadratic": cert["quadratic_bound"],
                "bound_kl_inverse": cert["kl_inverse_bound"],
                "emp_cost_S": cert["emp_cost"],
                "kl": cert["kl"],
                "test": {
                    k: {x: v[x] for x in ("mean", "ci_lo", "ci_hi")}
                    for k, v in ev["summary"].items()
                },
                "rollout_cost_above_funnel_cost": ev["rollout_cost_above_funnel_cost"],
            }
        return {
            "scale": self.scale_name,
            "sizes": {
                "n_prior": self.scale.n_prior,
                "N": self.scale.n_bound,
                "n_test": self.scale.n_test,
                "m": self.scale.m,
                "delta": self.scale.delta,
                "K": self.scale.K,
            },
            "seed_plan": self.seeds.to_dict(),
            "rows": rows,
            "timings_s": self.timings,
        }

    def write_summary(self) -> dict:
        s = self.summary()
        _write_json(self.out / "summary.json", s)
        return s


def _primitives():
    from drake_funnels import car

    return car.primitive_library()


def format_table(summary: dict) -> str:
    """The Table I style rows: bound, test costs without/with disturbances (percent)."""
    head = (
        f"{'variant':<9} {'bound':>7} {'kl-inv':>7} {'C_S':>7} {'C test':>7} "
        f"{'c none':>7} {'uniform':>7} {'bang':>7} {'corners':>7}"
    )
    lines = [head]
    for variant, r in summary["rows"].items():
        t = r["test"]

        def pct(k, t=t):
            return f"{100 * t[k]['mean']:6.2f}%" if k in t else "      -"

        lines.append(
            f"{variant:<9} {100 * r['bound_quadratic']:6.2f}% {100 * r['bound_kl_inverse']:6.2f}% "
            f"{100 * r['emp_cost_S']:6.2f}% {pct('funnel')} {pct('none')} {pct('uniform')} "
            f"{pct('bang_bang')} {pct('corners')}"
        )
    return "\n".join(lines)


def from_scratch_scale(scale: PipelineScale) -> PipelineScale:
    """The same sizes with ES from Veer et al.'s initialisation (``mu = 0``, ``sigma = 2``,
    Adam step 0.05) and no expert: the earlier sessions' prior, kept to measure against."""
    es = dataclasses.replace(scale.es, init_mu=0.0, init_sigma=2.0, learning_rate=0.05)
    return dataclasses.replace(scale, es=es, clone=None)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scale", choices=sorted(SCALES), default="small")
    parser.add_argument("--out", type=Path, default=Path("out/pipeline_small"))
    parser.add_argument("--stages", nargs="+", choices=STAGES, default=list(STAGES))
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    parser.add_argument(
        "--force", nargs="*", choices=(*STAGES, "all"), default=[], help="rerun these stages"
    )
    parser.add_argument("--backend", choices=("process", "inprocess", "ray"), default="process")
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument(
        "--es-from-scratch",
        action="store_true",
        help="ES from mu = 0, sigma = 2 without the expert's clone (settles on 'always keep')",
    )
    args = parser.parse_args(argv)

    backend = make_backend(args.backend, args.workers)
    try:
        pipe = Pipeline(
            args.out,
            args.scale,
            backend,
            args.variants,
            not args.no_progress,
            from_scratch=args.es_from_scratch,
        )
        status = pipe.run(args.stages, args.force)
    finally:
        backend.close()
    summary = pipe.write_summary()
    print(json.dumps({"status": status, "timings_s": pipe.timings}, indent=1))
    print(format_table(summary))
    return {"status": status, "summary": summary}


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
