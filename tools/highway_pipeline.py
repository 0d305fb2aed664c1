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
interrupted prior stage continues from its checkpoint. A stage whose input files neither exist
nor come from an earlier stage of ``--stages`` stops the run before it starts, naming the files
and the stages to run first. ``OUT/timings.json`` holds the seconds of every stage that ran and
``OUT/summary.json`` the table.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from drake_funnels import cli
from drake_funnels.learning.backends import make_backend
from drake_funnels.learning.bound_log import BoundLog
from drake_funnels.learning.seeds import SeedPlan

if TYPE_CHECKING:
    from drake_funnels.learning.es import ESConfig
    from drake_funnels.learning.evaluation import EvaluationConfig
    from drake_funnels.learning.expert import CloneConfig
    from drake_funnels.learning.highway_costs import HighwayCostFactory

STAGES = ("funnels", "prior", "bound", "evaluate")
VARIANTS = ("funnels", "nominal")
#: The names of :data:`SCALES` (known without building them: ``--help`` imports no torch).
SCALE_NAMES = ("tiny", "small", "paper")
BACKENDS = ("process", "inprocess", "ray")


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


@functools.cache
def scales() -> dict[str, PipelineScale]:
    """The sizes of each of :data:`SCALE_NAMES` (imports torch: ``ESConfig``, ``CloneConfig``);
    also the module attribute ``SCALES``."""
    from drake_funnels.learning.es import ESConfig
    from drake_funnels.learning.evaluation import EvaluationConfig
    from drake_funnels.learning.expert import CloneConfig

    return {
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
        # The README's main job (make demo): about 10 minutes on 2 cores.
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


def __getattr__(name: str):
    if name == "SCALES":  # built on first use: the scales' settings import torch
        return scales()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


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


class MissingInputError(RuntimeError):
    """A stage's input file is missing: the stage that writes it has not run in this output
    folder (and is not among the stages to run)."""


class Pipeline:
    """The stages over one output folder (module docstring)."""

    def __init__(
        self, out: Path, scale: str, backend, variants=VARIANTS, progress=True, from_scratch=False
    ):
        self.out = Path(out)
        self.scale_name = scale + ("+es-from-scratch" if from_scratch else "")
        self.scale = from_scratch_scale(scales()[scale]) if from_scratch else scales()[scale]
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

    def _seed_record(self) -> dict:
        return {"scale": self.scale_name, "seed_plan": self.seeds.to_dict()}

    def _check_seed_plan(self) -> None:
        path = self.out / "seeds.json"
        if path.exists():
            saved = json.loads(path.read_text())
            if saved != self._seed_record():
                raise ValueError(
                    f"{self.out} was made at scale {saved.get('scale')!r} with seeds "
                    f"{saved.get('seed_plan')}; use another --out for scale {self.scale_name!r}"
                )

    def dir(self, variant: str) -> Path:
        return self.out / variant

    @property
    def funnel_dir(self) -> Path:
        return self.out / "funnel_library"

    def factory(self, variant: str) -> HighwayCostFactory:
        from drake_funnels.learning.highway_costs import HighwayCostFactory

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

    def inputs(self, stage: str, variant: str | None) -> list[tuple[Path, str]]:
        """The files ``stage`` reads, each with the stage that writes it."""
        if stage == "funnels":
            return []
        d = self.dir(variant)
        files = {
            "prior": [],
            "bound": [(d / "prior.npz", "prior")],
            "evaluate": [(d / "certificate.json", "bound"), (d / "bound.npz", "bound")],
        }[stage]
        # The ablation plans over zero-width boxes: it reads no funnel library.
        if variant == "funnels":
            files.append((self.funnel_dir / "library.json", "funnels"))
        return files

    def missing_inputs(self, stage: str, variant: str | None, stages=STAGES):
        """The files ``stage`` needs, directly or through the stages that write them, that
        neither exist nor are written by one of ``stages``, each with the stage that writes
        it (those ``stage`` reads first)."""
        inputs = self.inputs(stage, variant)
        missing = [(path, w) for path, w in inputs if not path.exists() and w not in stages]
        for _, writer in list(missing):
            writer_variant = None if writer == "funnels" else variant
            missing += self.missing_inputs(writer, writer_variant, stages)
        return list(dict.fromkeys(missing))

    def check_inputs(self, stages=STAGES) -> None:
        """Raises :class:`MissingInputError` if a stage of ``stages`` would read a file that
        neither exists nor is written by an earlier stage of ``stages``."""
        for stage in STAGES:
            if stage not in stages:
                continue
            for variant in [None] if stage == "funnels" else self.variants:
                missing = self.missing_inputs(stage, variant, stages)
                if not missing:
                    continue
                files = ", ".join(str(path) for path, _ in missing)
                writers = " ".join(s for s in STAGES if s in {w for _, w in missing})
                of = "" if variant is None else f" of variant {variant!r}"
                raise MissingInputError(
                    f"stage {stage!r}{of} needs {files}: run --stages {writers} first "
                    "(or omit --stages to run all)"
                )

    def _banner(self, stage: str, variant: str | None) -> str:
        s = self.scale
        sizes = {
            "funnels": "the car's interval funnel library",
            "prior": f"ES, {s.es.iterations} iterations x {2 * s.es.num_pairs} policies on "
            f"{s.n_prior} environments"
            + (", from the expert's clone" if s.clone is not None else ""),
            "bound": f"N = {s.n_bound} environments x m = {s.m} policies",
            "evaluate": f"{s.n_test} test environments",
        }[stage]
        of = "" if variant is None else f", variant {variant}"
        return f"== stage {stage}{of} ({sizes}) =="

    def run(self, stages=STAGES, force=()) -> dict:
        """Runs ``stages`` in order, skipping those whose outputs exist (unless forced);
        returns ``{stage[/variant]: "ran" | "skipped"}``. Prints one line per stage and
        variant. Raises :class:`MissingInputError` before running anything if a stage's
        input is missing."""
        self.check_inputs(stages)
        if not (self.out / "seeds.json").exists():
            _write_json(self.out / "seeds.json", self._seed_record())
        status = {}
        for stage in STAGES:
            if stage not in stages:
                continue
            for variant in [None] if stage == "funnels" else self.variants:
                key = stage if variant is None else f"{stage}/{variant}"
                done = all(p.exists() for p in self.outputs(stage, variant))
                if done and stage not in force and "all" not in force:
                    print(f"{self._banner(stage, variant)} skipped (outputs exist)", flush=True)
                    status[key] = "skipped"
                    continue
                print(self._banner(stage, variant), flush=True)
                start = time.perf_counter()
                getattr(self, f"stage_{stage}")(*([] if variant is None else [variant]))
                self.timings[key] = time.perf_counter() - start
                _write_json(self.out / "timings.json", self.timings)
                status[key] = "ran"
        self.write_summary()
        return status

    # -- stages -----------------------------------------------------------------------
    def stage_funnels(self) -> None:
        from drake_funnels.robots import car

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
        from drake_funnels.learning.expert import behaviour_clone, expert_dataset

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
        from drake_funnels.learning import policy
        from drake_funnels.learning.es import plot_cost_curve, train_prior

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
            progress_desc=f"ES prior ({variant})",
        )
        result.save(d / "prior.npz")
        result.history.save(d / "cost_curve.json")
        plot_cost_curve(result.history, d / "cost_curve.png")

    def stage_bound(self, variant: str) -> None:
        from drake_funnels.learning.certificate import compute_certificate, hash_file_tree
        from drake_funnels.learning.es import load_prior
        from drake_funnels.learning.highway_costs import (
            NOMINAL_METHOD,
            funnels_hash,
            load_funnels,
        )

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
        from drake_funnels.learning.certificate import Certificate
        from drake_funnels.learning.evaluation import evaluate_posterior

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
    from drake_funnels.robots import car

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
    Adam step 0.05) and no expert: the baseline the expert's prior is measured against."""
    es = dataclasses.replace(scale.es, init_mu=0.0, init_sigma=2.0, learning_rate=0.05)
    return dataclasses.replace(scale, es=es, clone=None)


def build_parser() -> argparse.ArgumentParser:
    """The command line (standard library only: ``--help`` imports neither Drake nor torch)."""
    parser = cli.argument_parser(__doc__)
    parser.add_argument(
        "--scale",
        choices=SCALE_NAMES,
        default="small",
        help="sizes of the run: 'tiny' (seconds per stage, for tests), 'small' (about 10 min "
        "on 2 cores: N = 500, m = 20), 'paper' (Table I: N = 4000, m = 40)",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("out/pipeline_small"),
        help="output folder; one scale per folder, its stages resume from the files there",
    )
    parser.add_argument(
        "--stages",
        nargs="+",
        choices=STAGES,
        default=list(STAGES),
        metavar="STAGE",
        help="stages to run, in the order funnels -> prior -> bound -> evaluate; each reads "
        "the files of the one before",
    )
    parser.add_argument(
        "--variants",
        nargs="+",
        choices=VARIANTS,
        default=list(VARIANTS),
        metavar="VARIANT",
        help="'funnels' (the method) and 'nominal' (the ablation: zero-width funnels)",
    )
    parser.add_argument(
        "--force",
        nargs="*",
        choices=(*STAGES, "all"),
        default=[],
        metavar="STAGE",
        help="rerun these stages (or 'all') even if their outputs exist",
    )
    parser.add_argument(
        "--backend",
        choices=BACKENDS,
        default="process",
        help="where policies are evaluated: a process pool, this process, or ray",
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help="processes of the 'process' and 'ray' backends (default: the CPUs available)",
    )
    parser.add_argument(
        "--no-progress", action="store_true", help="no progress bars (the stage lines stay)"
    )
    parser.add_argument(
        "--es-from-scratch",
        action="store_true",
        help="ES from mu = 0, sigma = 2 without the expert's clone (settles on 'always keep')",
    )
    return parser


def main(argv: list[str] | None = None) -> dict:
    """Runs the command line ``argv`` (default ``sys.argv[1:]``); returns ``{"status":
    Pipeline.run's, "summary": Pipeline.summary's}``. A stage's missing input ends it with a
    one-line message (exit status 2)."""
    parser = build_parser()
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
    except MissingInputError as error:
        parser.exit(2, f"{parser.prog}: {error}\n")
    finally:
        backend.close()
    summary = pipe.write_summary()
    print(json.dumps({"status": status, "timings_s": pipe.timings}, indent=1))
    print(format_table(summary))
    return {"status": status, "summary": summary}


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
