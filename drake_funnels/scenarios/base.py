"""The scenario interface: what a task gives the planner, the costs, the expert, the evaluation
and the pipeline.

A *scenario* is a family of environments drawn from integer seeds (traffic on a road, trees in
a forest), the robot that moves through them and the two costs of a planned primitive
sequence. The generic stages use nothing else of it::

    scenario = HighwayScenario()
    batch = scenario.environments(range(100))
    library = scenario.robot.primitive_library()
    plan = planner.plan(scores, scenario, batch, library, funnels)
    C = scenario.funnel_sequence_cost(plan, batch, funnels).cost

The learning backends get the scenario inside a picklable cost factory
(``learning.policy_costs.PolicyCostFactory``), so a scenario must pickle: a frozen dataclass
of its settings, with the robot as a property, not a field.

Poses. Primitives are placed by translation (``planning.planner``): a *pose* is the first
three state components in the scenario's world frame (the car: x [m], y [m], heading [rad];
a drone: x, y, z [m]) and an *anchor* is the pose of a primitive's local frame; a state (n,
the robot's) is placed by adding the anchor to its first three components. A scenario's costs
read the robot's motion from the funnels' boxes and the rollouts' states in that frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:  # annotations only: importing this interface imports neither Drake nor torch
    from pydrake.systems.framework import Diagram

    from drake_funnels.funnels.library import FunnelLibrary
    from drake_funnels.funnels.problem import DisturbanceBox, FunnelProblem
    from drake_funnels.planning.costs import CostResult
    from drake_funnels.planning.plans import Plan
    from drake_funnels.planning.rollout_model import RolloutModel
    from drake_funnels.primitives.base import MotionPrimitive, PrimitiveLibrary
    from drake_funnels.rollouts.disturbances import PiecewiseConstantDisturbance


class Robot(Protocol):
    """A robot module (``drake_funnels.robots.car``, ``drake_funnels.robots.drone``)."""

    def primitive_library(self) -> PrimitiveLibrary:
        """The primitives, in the policy's score order."""
        ...

    def closed_loop(
        self, primitive: MotionPrimitive, *, reference_as_input: bool = False
    ) -> Diagram:
        """The closed loop tracking ``primitive``: a Diagram with input port "w" and output
        port "x" (and the reference as input port "r" with ``reference_as_input``)."""
        ...

    def funnel_problem(self, primitive: MotionPrimitive | None = None) -> FunnelProblem:
        """The funnel problem of ``primitive``: it owns the admissible disturbance box."""
        ...

    def funnel_library(self, *, progress: bool = False) -> FunnelLibrary:
        """The robot's default composable funnel library (cached on disk)."""
        ...


class EnvironmentBatch(Protocol):
    """N environments of one scenario, each drawn from an integer seed."""

    @property
    def seeds(self) -> np.ndarray:
        """(N,) the seed of each environment."""
        ...

    def __len__(self) -> int: ...


@dataclass(frozen=True, eq=False)
class DecisionLattice:
    """The decision states of ``observe="nominal"`` plans (the hindsight expert's states).

    A nominal plan decides at its anchors. When every primitive advances equally and moves
    sideways by a whole number of *slots*, the anchors of K decisions form a lattice: at
    decision m the robot is in one of L slots, and primitive j takes slot l to ``l +
    shifts[j]``; a move out of ``0 .. L-1`` leaves the lattice (nothing after it counts).

    Attributes:
        anchors: (K, L, 3) the anchor of decision m in slot l (world frame, module doc).
        shifts: (J,) the slots each primitive moves, in library order.
        start_slots: (N,) each environment's slot at the first decision.
    """

    anchors: np.ndarray
    shifts: np.ndarray
    start_slots: np.ndarray

    def __post_init__(self):
        anchors = np.asarray(self.anchors, dtype=float)
        if anchors.ndim != 3 or anchors.shape[-1] != 3:
            raise ValueError(f"DecisionLattice.anchors must be (K, L, 3), got {anchors.shape}")
        shifts = np.asarray(self.shifts)
        starts = np.asarray(self.start_slots)
        for name, value in (("shifts", shifts), ("start_slots", starts)):
            if value.ndim != 1 or not np.issubdtype(value.dtype, np.integer):
                raise ValueError(f"DecisionLattice.{name} must be a 1-d integer array")
        if starts.size and (starts.min() < 0 or starts.max() >= anchors.shape[1]):
            raise ValueError(
                f"DecisionLattice.start_slots must lie in [0, {anchors.shape[1]}), got {starts}"
            )
        object.__setattr__(self, "anchors", anchors)
        object.__setattr__(self, "shifts", shifts)
        object.__setattr__(self, "start_slots", starts)

    @property
    def num_decisions(self) -> int:
        """K."""
        return self.anchors.shape[0]

    @property
    def num_slots(self) -> int:
        """L."""
        return self.anchors.shape[1]


@runtime_checkable
class Scenario(Protocol):
    """A task the generic planner, costs, hindsight expert, evaluation and pipeline run on.

    Costs are ``1 - k/K`` (k: primitives executed before the first that fails); a scenario
    says what failing means, for a funnel (its boxes) and for a rollout (its states), and
    implements both costs with the drivers of ``planning.costs``.
    """

    @property
    def name(self) -> str:
        """The scenario's name on the command line (``--scenario``)."""
        ...

    @property
    def robot(self) -> Robot:
        """The robot whose primitives, funnels and rollouts the stages use."""
        ...

    @property
    def disturbance_box(self) -> DisturbanceBox:
        """The admissible disturbance box (of the robot's funnel problem)."""
        ...

    @property
    def policy_architecture(self):
        """The policy network the scenario's observations feed (``learning.policy``: the
        highway's MLP, ``learning.vision_policy``: the forest's depth-image network)."""
        ...

    @property
    def num_decisions(self) -> int:
        """The horizon: at most this many primitives per episode."""
        ...

    @property
    def decision_period(self) -> float:
        """T, the duration of every primitive [s]; decision m happens at ``m T``."""
        ...

    def environments(self, seeds: Sequence[int] | np.ndarray) -> EnvironmentBatch:
        """One environment per seed (a deterministic function of the seed)."""
        ...

    def start_poses(self, batch: EnvironmentBatch) -> np.ndarray:
        """(N, 3) the anchor of each environment's first primitive."""
        ...

    def observe(self, batch: EnvironmentBatch, poses: np.ndarray, t: float) -> np.ndarray:
        """What the policy sees: observations (P, N, d) at time t [s] from poses (P, N, 3)."""
        ...

    def funnel_sequence_cost(
        self, plan: Plan, batch: EnvironmentBatch, funnels, prune: bool = True
    ) -> CostResult:
        """``C(pi, E)`` of every sequence of ``plan``: a primitive fails where its funnel,
        placed at its anchor, may fail (``prune=False``: every primitive is tested and
        ``CostResult.failed`` returned)."""
        ...

    def rollout_cost(
        self,
        plan: Plan,
        batch: EnvironmentBatch,
        rollouts: RolloutModel,
        disturbance: PiecewiseConstantDisturbance,
    ) -> CostResult:
        """``c(pi, E, w)`` (P, N, D) of ``plan`` rolled out under D disturbance signals."""
        ...

    def decision_lattice(
        self, batch: EnvironmentBatch, library: PrimitiveLibrary, num_decisions: int
    ) -> DecisionLattice:
        """The decision states of nominal plans over ``library`` in ``batch``; raises where
        the primitives do not move on a lattice."""
        ...
