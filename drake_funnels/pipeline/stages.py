"""The pipeline's stages on any scenario: funnels -> prior -> bound -> evaluate -> report (paper
Sec. VI-A, Table I).

Stages (each writes files the next one reads, ``layout``; ``.npz`` arrays with ``.json``
sidecars):

- ``funnels``: the robot's composable funnel library (``scenario.robot.funnel_library()``),
  saved under ``OUT/funnel_library`` with ``OUT/funnel_library.json`` (hash, method,
  composability, disturbance box).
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
- ``report``: pages to watch (``drake_funnels.visualization.scenes.posterior_scenes``): the
  posterior's most likely policy in a test environment whose funnels all pass and in one
  where C counts a failure, each with rollouts without and with disturbance, as
  self-contained Meshcat HTML under ``OUT/<variant>/scenes/``.

Variants: ``funnels`` (the method) and ``nominal`` (the paper's ablation: trained and certified
with zero-width funnels, i.e. nominal trajectories; its bound covers only the undisturbed
nominal cost). Each variant has its own bound log. Seeds: one ``SeedPlan`` (prior, bound, test
ranges laid end to end, disjoint) shared by both, stored in ``OUT/seeds.json`` with the
scenario and the scale; an output folder made for another scenario or scale is refused.

Resume: a stage whose outputs exist is skipped unless forced (``run(force=...)``); an
interrupted prior stage continues from its checkpoint. ``OUT/timings.json`` holds the seconds
of every stage that ran and ``OUT/summary.json`` the table.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from drake_funnels.learning import policy
from drake_funnels.learning.bound_log import BoundLog
from drake_funnels.learning.certificate import Certificate, compute_certificate, hash_file_tree
from drake_funnels.learning.es import load_prior, plot_cost_curve, train_prior
from drake_funnels.learning.evaluation import evaluate_posterior
from drake_funnels.learning.expert import behaviour_clone, dagger_dataset, expert_dataset
from drake_funnels.learning.policy_costs import PolicyCostFactory, funnels_hash, load_funnels
from drake_funnels.pipeline import report
from drake_funnels.pipeline.layout import OutputLayout
from drake_funnels.pipeline.names import STAGES, VARIANTS
from drake_funnels.pipeline.scales import from_scratch_scale, scale_of
from drake_funnels.scenarios.base import Scenario
from drake_funnels.visualization.scenes import posterior_scenes


class Pipeline:
    """The stages of one scenario over one output folder (module docstring).

    Args:
        out: the output folder.
        scenario: the task (e.g. ``HighwayScenario()``).
        scale: a scale name of the scenario (``scales.SCENARIO_SCALES``).
        backend: the evaluation backend (``learning.backends``).
        variants: a subset of ``VARIANTS``.
        progress: progress bars.
        from_scratch: ES from Veer et al.'s initialisation, no expert (``from_scratch_scale``).
    """

    def __init__(
        self,
        out: str | Path,
        scenario: Scenario,
        scale: str,
        backend,
        variants=VARIANTS,
        progress: bool = True,
        from_scratch: bool = False,
    ):
        self.layout = OutputLayout(out)
        self.out = self.layout.out
        self.scenario = scenario
        self.scale_name = scale + ("+es-from-scratch" if from_scratch else "")
        sizes = scale_of(scenario.name, scale)
        self.scale = from_scratch_scale(sizes) if from_scratch else sizes
        self.backend = backend
        self.variants = tuple(variants)
        self.progress = progress
        self.seeds = self.scale.seed_plan()
        timings = self.out / "timings.json"
        self.timings = json.loads(timings.read_text()) if timings.exists() else {}
        self.layout.check_record(self.record())

    def record(self) -> dict:
        """What ``OUT/seeds.json`` holds: the scenario, the scale and the seed plan."""
        return {
            "scenario": self.scenario.name,
            "scale": self.scale_name,
            "seed_plan": self.seeds.to_dict(),
        }

    def factory(self, variant: str) -> PolicyCostFactory:
        """The cost evaluator factory of ``variant`` (plans over the saved funnel library, or
        over zero-width boxes for ``nominal``)."""
        return PolicyCostFactory(
            self.scenario,
            funnel_dir=str(self.layout.funnel_dir),
            funnels=variant == "funnels",
            K=self.scale.K,
        )

    def _banner(self, stage: str, variant: str | None) -> str:
        s = self.scale
        sizes = {
            "funnels": f"the robot's funnel library, scenario {self.scenario.name}",
            "prior": f"ES, {s.es.iterations} iterations x {2 * s.es.num_pairs} policies on "
            f"{s.n_prior} environments"
            + (", from the expert's clone" if s.clone is not None else ""),
            "bound": f"N = {s.n_bound} environments x m = {s.m} policies",
            "evaluate": f"{s.n_test} test environments",
            "report": "Meshcat pages of the posterior on test environments",
        }[stage]
        of = "" if variant is None else f", variant {variant}"
        return f"== stage {stage}{of} ({sizes}) =="

    def run(self, stages=STAGES, force=()) -> dict:
        """Runs ``stages`` in order, skipping those whose outputs exist (unless in ``force``,
        or ``"all"`` is); returns ``{stage[/variant]: "ran" | "skipped"}``. Prints one line
        per stage and variant. Raises ``layout.MissingInputError`` before running anything
        if a stage's input is missing."""
        self.layout.check_inputs(stages, self.variants)
        if not self.layout.record_path.exists():
            report.write_json(self.layout.record_path, self.record())
        status = {}
        for stage in STAGES:
            if stage not in stages:
                continue
            for variant in [None] if stage == "funnels" else self.variants:
                key = stage if variant is None else f"{stage}/{variant}"
                if self.layout.done(stage, variant) and stage not in force and "all" not in force:
                    print(f"{self._banner(stage, variant)} skipped (outputs exist)", flush=True)
                    status[key] = "skipped"
                    continue
                print(self._banner(stage, variant), flush=True)
                start = time.perf_counter()
                getattr(self, f"stage_{stage}")(*([] if variant is None else [variant]))
                self.timings[key] = time.perf_counter() - start
                report.write_json(self.out / "timings.json", self.timings)
                status[key] = "ran"
        self.write_summary()
        return status

    # -- stages -----------------------------------------------------------------------
    def stage_funnels(self) -> None:
        start = time.perf_counter()
        library = self.scenario.robot.funnel_library(progress=self.progress)
        library.check_composable()
        library.save(self.layout.funnel_dir)
        first = next(iter(library))
        report.write_json(
            self.out / "funnel_library.json",
            {
                "stage": "funnels",
                "method": library.method,
                "hash": library.hash(),
                "names": library.names,
                "composability": library.composability_matrix().tolist(),
                "disturbance_bound": library.disturbance.half_widths.tolist(),
                "soundness": first.soundness,
                "seconds": time.perf_counter() - start,
            },
        )

    def expert_mean(self, variant: str) -> np.ndarray | None:
        """The clone of the hindsight expert on S_hat (``OUT/<variant>/expert.npz``, made on
        first use), or None without ``scale.clone``."""
        if self.scale.clone is None:
            return None
        path = self.layout.dir(variant) / "expert.npz"
        if path.exists():
            with np.load(path) as data:
                return data["theta"]
        start = time.perf_counter()
        factory = self.factory(variant)
        prior_seeds = self.seeds.prior.seeds()
        clone = self.scale.clone
        data = expert_dataset(
            factory(),
            prior_seeds,
            self.scale.K,
            clone.lattice_states,
            clone.max_states_per_decision,
            clone.seed,
        )
        obs, optimal = data["obs"], data["optimal"]
        theta, stats = behaviour_clone(
            obs, optimal, arch=factory.arch, config=clone, progress=self.progress
        )
        for _ in range(clone.dagger_rounds):
            extra = dagger_dataset(factory(), prior_seeds, self.scale.K, theta, data["values"])
            obs = np.concatenate([obs, extra["obs"]])
            optimal = np.concatenate([optimal, extra["optimal"]])
            theta, stats = behaviour_clone(
                obs, optimal, arch=factory.arch, config=clone, progress=self.progress
            )
        clone_cost = factory().costs(theta[None], prior_seeds)[0]
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, theta=theta, oracle_cost=data["oracle_cost"], clone_cost=clone_cost)
        report.write_json(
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
        d = self.layout.dir(variant)
        init_mean = self.expert_mean(variant)
        factory = self.factory(variant)
        result = train_prior(
            factory,
            policy.num_parameters(factory.arch),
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
        d = self.layout.dir(variant)
        factory = self.factory(variant)
        prior = load_prior(d / "prior.npz")
        theta = prior.sample(self.scale.m, self.scale.policy_seed)
        seeds = self.seeds.bound.seeds()
        start = time.perf_counter()
        costs = self.backend.evaluate(factory, theta, seeds).T  # N x m
        t_costs = time.perf_counter() - start
        robot = self.scenario.robot
        funnels = load_funnels(robot, factory.funnel_dir, factory.funnels)
        names = [p.name for p in robot.primitive_library()]
        start = time.perf_counter()
        cert = compute_certificate(
            costs,
            self.seeds,
            seeds,
            self.scale.delta,
            BoundLog(d / "bound_log.jsonl"),
            funnel_method=factory.funnel_method,
            funnel_library_hash=funnels_hash(funnels, names),
            disturbance=self.scenario.disturbance_box if factory.funnels else None,
            funnel_disturbance=funnels.disturbance if factory.funnels else None,
            observe="nominal",
            prior_hash=hash_file_tree(d / "prior.npz"),
            policy_seed=self.scale.policy_seed,
        )
        t_posterior = time.perf_counter() - start
        cert.save(d / "certificate.json")
        np.savez(d / "bound.npz", costs=costs, theta=theta, bound_seeds=seeds, p=np.array(cert.p))
        report.write_json(
            d / "bound.json",
            {
                "stage": "bound",
                "variant": variant,
                "scenario": self.scenario.name,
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

    def posterior(self, variant: str) -> tuple[Certificate, np.ndarray]:
        """The bound stage's certificate of ``variant`` and its m policies' weights (m, q)."""
        d = self.layout.dir(variant)
        with np.load(d / "bound.npz") as data:
            return Certificate.load(d / "certificate.json"), data["theta"]

    def stage_evaluate(self, variant: str) -> None:
        d = self.layout.dir(variant)
        cert, theta = self.posterior(variant)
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

    def stage_report(self, variant: str) -> None:
        d = self.layout.dir(variant)
        cert, theta = self.posterior(variant)
        index = posterior_scenes(
            self.factory(variant), theta, np.array(cert.p), self.seeds.test.seeds(), d / "scenes"
        )
        for kind, scene in index["scenes"].items():
            page = d / "scenes" / scene["file"]
            print(f"  {kind}: {page} ({scene['bytes'] / 1e6:.1f} MB)", flush=True)
        for kind in index["missing"]:
            print(f"  no {kind} among the first test environments", flush=True)

    # -- report -----------------------------------------------------------------------
    def summary(self) -> dict:
        """``report.summary`` of this folder, with the scenario's name."""
        s = report.summary(
            self.layout, self.variants, self.scale_name, self.scale, self.seeds, self.timings
        )
        return {"scenario": self.scenario.name, **s}

    def write_summary(self) -> dict:
        s = self.summary()
        report.write_json(self.out / "summary.json", s)
        return s
