"""The sizes of a pipeline run per scenario: ``tiny`` (tests), ``small`` (``make demo``, a few
minutes), ``paper`` (the paper's Table I for the highway, Table II for the forest)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from drake_funnels.learning.es import ESConfig
from drake_funnels.learning.evaluation import EvaluationConfig
from drake_funnels.learning.expert import CloneConfig
from drake_funnels.learning.seeds import SeedPlan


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


#: The highway's sizes of each of ``names.SCALE_NAMES``.
SCALES: dict[str, PipelineScale] = {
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
    # The README's main job (make demo): about 6 minutes on 2 cores.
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


#: The forest's evaluation: the funnel-sequence cost and rollouts without, with uniform,
#: bang-bang and adversarial disturbances (the 2^6 constant corners are left out: 64 rollouts per
#: environment).
FOREST_KINDS = ("funnel", "funnel_expected", "none", "uniform", "bang_bang", "adversarial")

#: The forest's sizes (K = 14 primitives of 1 m).
FOREST_SCALES: dict[str, PipelineScale] = {
    "tiny": PipelineScale(
        n_prior=8,
        n_bound=24,
        n_test=12,
        m=3,
        delta=0.05,
        K=14,
        es=ESConfig(
            iterations=2, num_pairs=2, learning_rate=1e-3, init_sigma=5e-3, checkpoint_every=1
        ),
        evaluation=EvaluationConfig(kinds=FOREST_KINDS, num_signals=1, group_size=10**6),
        clone=CloneConfig(
            epochs=2, batch_size=256, lattice_states="reachable", max_states_per_decision=4
        ),
    ),
    "small": PipelineScale(
        n_prior=100,
        n_bound=300,
        n_test=200,
        m=10,
        delta=0.01,
        K=14,
        es=ESConfig(
            iterations=8,
            num_pairs=5,
            learning_rate=1e-3,
            init_sigma=5e-3,
            envs_per_iteration=50,
            checkpoint_every=2,
        ),
        evaluation=EvaluationConfig(kinds=FOREST_KINDS, num_signals=1, group_size=10**6),
        clone=CloneConfig(
            epochs=30,
            batch_size=512,
            lattice_states="reachable",
            max_states_per_decision=4,
            dagger_rounds=2,
        ),
    ),
    # The paper's Table II sizes (N = 4000, m = 40, delta = 0.01, K = 14).
    "paper": PipelineScale(
        n_prior=1000,
        n_bound=4000,
        n_test=10000,
        m=40,
        delta=0.01,
        K=14,
        es=ESConfig(
            iterations=30,
            num_pairs=20,
            learning_rate=1e-3,
            init_sigma=5e-3,
            envs_per_iteration=200,
            checkpoint_every=2,
        ),
        evaluation=EvaluationConfig(kinds=FOREST_KINDS, num_signals=1, group_size=2500),
        clone=CloneConfig(
            epochs=60,
            batch_size=1024,
            lattice_states="reachable",
            max_states_per_decision=4,
            dagger_rounds=2,
        ),
    ),
}

#: The sizes of each scenario (``names.SCENARIO_NAMES``) by scale name.
SCENARIO_SCALES: dict[str, dict[str, PipelineScale]] = {"highway": SCALES, "forest": FOREST_SCALES}


def scale_of(scenario: str, scale: str) -> PipelineScale:
    """The sizes ``scale`` of the scenario named ``scenario``."""
    if scenario not in SCENARIO_SCALES:
        raise ValueError(f"unknown scenario {scenario!r}; choose from {sorted(SCENARIO_SCALES)}")
    scales = SCENARIO_SCALES[scenario]
    if scale not in scales:
        raise ValueError(f"unknown scale {scale!r}; choose from {sorted(scales)}")
    return scales[scale]


def from_scratch_scale(scale: PipelineScale) -> PipelineScale:
    """The same sizes with ES from Veer et al.'s initialisation (``mu = 0``, ``sigma = 2``,
    Adam step 0.05) and no expert: the baseline the expert's prior is measured against."""
    es = dataclasses.replace(scale.es, init_mu=0.0, init_sigma=2.0, learning_rate=0.05)
    return dataclasses.replace(scale, es=es, clone=None)
