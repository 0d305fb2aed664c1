"""Funnel-sequence costs of policy populations in a scenario: the evaluator the learning
backends call (paper Sec. VI-A).

:class:`PolicyCostFactory` is the picklable factory of the evaluation backends
(:mod:`drake_funnels.learning.backends`); the :class:`PolicyCostEvaluator` it builds turns
``(P, q)`` policy weights and ``(N,)`` environment seeds into the ``(P, N)`` matrix of
funnel-sequence costs ``C(pi, E) = 1 - k/K``: it draws the environments with
``scenario.environments``, plans every policy in every environment with
``planner.plan(observe="nominal")`` (the population's scores, batched) and scores the plans with
``scenario.funnel_sequence_cost``. Entry ``(i, j)`` depends only on ``theta[i]`` and seed ``j``.
Any ``drake_funnels.scenarios.base.Scenario`` plugs in; nothing here knows the task.

Funnels: ``funnels=True`` plans over a composable funnel library (sound: the cost bounds every
rollout under every disturbance in the library's box); ``funnels=False`` is the paper's
ablation, planning over zero-width boxes around the nominal trajectories
(``planner.NominalBoxFunnels``): its cost is the cost of the undisturbed nominal sequence and
bounds nothing under disturbances.

Heavy objects (the funnel library, the twin's rollout models) are loaded once per process and
shared by every evaluator built there (:func:`load_funnels`, :func:`load_rollout_model`).
"""

from __future__ import annotations

import functools
import hashlib
import json
import multiprocessing
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from drake_funnels.funnels.library import FunnelLibrary
from drake_funnels.funnels.problem import DisturbanceBox
from drake_funnels.learning import policy
from drake_funnels.planning import planner
from drake_funnels.planning.plans import Plan
from drake_funnels.planning.rollout_model import RolloutModel
from drake_funnels.rollouts.twin import DEFAULT_STEP
from drake_funnels.scenarios.base import EnvironmentBatch, Robot, Scenario

#: ``funnel_method`` recorded for the ablation's zero-width funnels.
NOMINAL_METHOD = "nominal (zero-width boxes: no funnels)"


@functools.lru_cache(maxsize=4)
def load_funnels(robot: Robot, funnel_dir: str | None, funnels: bool = True):
    """The funnel library planned over: ``FunnelLibrary.load(funnel_dir)`` (hash-checked), or
    ``robot.funnel_library()`` when ``funnel_dir`` is None; zero-width nominal boxes around
    ``robot.primitive_library()`` (every state component) when ``funnels`` is False. Cached
    per process."""
    if not funnels:
        return planner.NominalBoxFunnels(robot.primitive_library(), 0.0)
    if funnel_dir is None:
        return robot.funnel_library()
    return FunnelLibrary.load(Path(funnel_dir))


@functools.lru_cache(maxsize=2)
def load_rollout_model(robot: Robot) -> RolloutModel:
    """The batched-twin ``RolloutModel`` of the robot's primitives at the robot's
    ``TWIN_STEP`` if it has one (else the twin's default), ~1.5 s to build for the car; cached
    per process."""
    step = getattr(robot, "TWIN_STEP", DEFAULT_STEP)
    return RolloutModel.build(robot.primitive_library(), robot.closed_loop, step)


def funnels_hash(funnels, names) -> str:
    """``funnels.hash()`` for a ``FunnelLibrary``; for any other library with ``[name]`` the
    same recipe over the funnels' time grids, interval boxes, inlets and outlets."""
    if hasattr(funnels, "hash"):
        return funnels.hash()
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
        torch.set_num_threads(1)


@dataclass(frozen=True)
class PolicyCostFactory:
    """Builds a :class:`PolicyCostEvaluator` (picklable: the scenario's settings and paths).

    Attributes:
        scenario: the task (a picklable ``Scenario``, e.g. ``HighwayScenario()``).
        funnel_dir: a saved ``FunnelLibrary`` directory (the pipeline's ``funnels`` stage);
            None uses ``scenario.robot.funnel_library()``.
        funnels: False plans over zero-width nominal boxes (the paper's "without funnels").
        K: decisions per episode (default: the scenario's horizon).
        arch: the policy architecture the weights are for (default: the scenario's
            ``policy_architecture``).
        env_chunk: environments planned at once (bounds memory, not the result).
    """

    scenario: Scenario
    funnel_dir: str | None = None
    funnels: bool = True
    K: int | None = None
    arch: policy.PolicyArchitecture | None = None
    env_chunk: int = 1000

    def __post_init__(self):
        if self.funnel_dir is not None:
            object.__setattr__(self, "funnel_dir", str(self.funnel_dir))
        if self.arch is None:
            object.__setattr__(self, "arch", self.scenario.policy_architecture)
        horizon = self.scenario.num_decisions
        if self.K is None:
            object.__setattr__(self, "K", horizon)
        if not (isinstance(self.K, int) and 1 <= self.K <= horizon):
            raise ValueError(f"K must be an integer in [1, {horizon}], got {self.K!r}")
        if not (isinstance(self.env_chunk, int) and self.env_chunk >= 1):
            raise ValueError(f"env_chunk must be an integer >= 1, got {self.env_chunk!r}")

    @property
    def funnel_method(self) -> str:
        if not self.funnels:
            return NOMINAL_METHOD
        return load_funnels(self.scenario.robot, self.funnel_dir, True).method

    def __call__(self) -> PolicyCostEvaluator:
        _single_thread_in_workers()
        return PolicyCostEvaluator(self)


class PolicyCostEvaluator:
    """``costs(theta (P, q), env_seeds (N,)) -> (P, N)`` funnel-sequence costs in [0, 1].

    Attributes:
        scenario, library, funnels, names: the task, the robot's primitives (score order),
            the funnel library planned over and the primitives' names.
    """

    def __init__(self, factory: PolicyCostFactory):
        self.factory = factory
        self.scenario = factory.scenario
        robot = self.scenario.robot
        self.library = robot.primitive_library()
        self.funnels = load_funnels(robot, factory.funnel_dir, factory.funnels)
        self.names = tuple(p.name for p in self.library)

    @property
    def disturbance_box(self) -> DisturbanceBox:
        """The box rollouts are disturbed in: the funnel library's (what its funnels hold
        for), and the scenario's admissible box for the ablation's zero-width boxes."""
        return self.funnels.disturbance if self.factory.funnels else self.scenario.disturbance_box

    def batch(self, env_seeds) -> EnvironmentBatch:
        return self.scenario.environments(np.asarray(env_seeds, dtype=np.int64))

    def plan(
        self, theta: np.ndarray, batch: EnvironmentBatch, assignment: np.ndarray | None = None
    ) -> Plan:
        """The ``observe="nominal"`` plan of policies ``theta`` (P, q) in ``batch``; with
        ``assignment`` (N,) a plan of one sequence per environment, environment n following
        policy ``theta[assignment[n]]`` (a (1, N, K) plan)."""
        theta = np.asarray(theta, dtype=float)
        if assignment is None:
            fn = functools.partial(policy.scores, theta, arch=self.factory.arch)
        else:
            fn = functools.partial(
                _assigned_scores,
                theta,
                _check_assignment(assignment, theta, batch),
                self.factory.arch,
            )
        return planner.plan(fn, self.scenario, batch, self.library, self.funnels, K=self.factory.K)

    def costs(self, theta: np.ndarray, env_seeds: np.ndarray) -> np.ndarray:
        theta = np.asarray(theta, dtype=float)
        seeds = np.asarray(env_seeds, dtype=np.int64)
        out = np.empty((theta.shape[0], seeds.size))
        step = self.factory.env_chunk
        for s in range(0, seeds.size, step):
            batch = self.batch(seeds[s : s + step])
            out[:, s : s + step] = self.scenario.funnel_sequence_cost(
                self.plan(theta, batch), batch, self.funnels
            ).cost
        return out

    def assigned_costs(self, theta, assignment, env_seeds) -> np.ndarray:
        """(N,) the funnel-sequence cost of each environment under its own policy
        ``theta[assignment[n]]`` (one plan for all of them)."""
        theta = np.asarray(theta, dtype=float)
        seeds = np.asarray(env_seeds, dtype=np.int64)
        assignment = np.asarray(assignment)
        out = np.empty(seeds.size)
        step = self.factory.env_chunk
        for s in range(0, seeds.size, step):
            batch = self.batch(seeds[s : s + step])
            plan = self.plan(theta, batch, assignment[s : s + step])
            out[s : s + step] = self.scenario.funnel_sequence_cost(plan, batch, self.funnels).cost[
                0
            ]
        return out


def _check_assignment(assignment, theta: np.ndarray, batch) -> np.ndarray:
    a = np.asarray(assignment)
    if a.shape != (len(batch),) or not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"assignment must be ({len(batch)},) integers, got {a.shape} {a.dtype}")
    if a.size and (a.min() < 0 or a.max() >= theta.shape[0]):
        raise ValueError(
            f"assignment must index the {theta.shape[0]} policies, got {a.min()}..{a.max()}"
        )
    return a


def _assigned_scores(theta, assignment, arch, obs) -> np.ndarray:
    """Scores (1, N, J) of environment n by policy ``theta[assignment[n]]`` from observations
    (N, d) or (1, N, d)."""
    o = np.asarray(obs)
    o = o if o.ndim == 3 else o[None]
    out = np.empty((1, o.shape[1], arch.num_scores))
    for i in np.unique(assignment):
        cols = np.flatnonzero(assignment == i)
        out[0, cols] = policy.scores(theta[i : i + 1], o[:, cols], arch)[0]
    return out
