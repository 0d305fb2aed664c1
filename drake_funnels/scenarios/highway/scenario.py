"""The highway as a ``Scenario`` (``drake_funnels.scenarios.base``): the car in exact traffic.

    scenario = HighwayScenario()                      # HighwayScenarioConfig() traffic
    batch = scenario.environments(range(100))         # a HighwayBatch
    funnels = car.funnel_library()
    plan = planner.plan(scores, scenario, batch, car.primitive_library(), funnels)
    C = scenario.funnel_sequence_cost(plan, batch, funnels).cost

The robot is ``drake_funnels.robots.car``; a pose is the car's (x [m], y [m], heading [rad]) in
the road frame, and the policy sees ``nearest_vehicle_observation`` from the pose's (x, y).
Under ``observe="nominal"`` every decision is made at a lane centre at a fixed station (each
primitive advances the same distance and moves by a whole number of lanes): the lanes are
the slots of the decision lattice.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from drake_funnels.funnels.problem import DisturbanceBox
from drake_funnels.learning import policy
from drake_funnels.planning.costs import CostResult
from drake_funnels.planning.plans import Plan
from drake_funnels.planning.rollout_model import RolloutModel, end_displacements
from drake_funnels.primitives.base import MotionPrimitive
from drake_funnels.robots import car
from drake_funnels.rollouts.disturbances import PiecewiseConstantDisturbance
from drake_funnels.scenarios.base import DecisionLattice
from drake_funnels.scenarios.highway import costs
from drake_funnels.scenarios.highway.observations import observe_vehicles
from drake_funnels.scenarios.highway.traffic import HighwayBatch, HighwayScenarioConfig


@functools.cache
def _car_disturbance_box() -> DisturbanceBox:
    """The admissible box of the car's funnel problem (built once per process)."""
    return car.funnel_problem().disturbance


@dataclass(frozen=True)
class HighwayScenario:
    """The paper's highway task (Sec. VI-A) for the generic planner, costs and stages.

    Attributes:
        config: the traffic and the horizon; every batch this scenario takes must have been
            drawn with it (``environments``).
    """

    config: HighwayScenarioConfig = field(default_factory=HighwayScenarioConfig)

    name: ClassVar[str] = "highway"

    @property
    def robot(self):
        """``drake_funnels.robots.car``."""
        return car

    @property
    def disturbance_box(self) -> DisturbanceBox:
        """The car's admissible disturbance box (its funnel problem's)."""
        return _car_disturbance_box()

    @property
    def policy_architecture(self) -> policy.PolicyArchitecture:
        """The paper's 1,043-parameter MLP on the 10-number observation."""
        return policy.DEFAULT_ARCHITECTURE

    @property
    def num_decisions(self) -> int:
        return self.config.num_primitives

    @property
    def decision_period(self) -> float:
        return self.config.primitive_duration

    def environments(self, seeds) -> HighwayBatch:
        """``HighwayBatch.from_seeds(seeds, self.config)``."""
        return HighwayBatch.from_seeds(seeds, self.config)

    def _check_batch(self, batch) -> HighwayBatch:
        if not isinstance(batch, HighwayBatch):
            raise TypeError(f"batch must be a HighwayBatch, got {type(batch).__name__}")
        if batch.config != self.config:
            raise ValueError(
                "batch was drawn for another HighwayScenarioConfig than this scenario's: use "
                "HighwayScenario(batch.config)"
            )
        return batch

    def start_poses(self, batch: HighwayBatch) -> np.ndarray:
        """(N, 3): x = 0 on the centre of the start lane, heading 0."""
        n = len(self._check_batch(batch))
        return np.stack([np.zeros(n), batch.ego_start_xy[:, 1], np.zeros(n)], -1)

    def observe(self, batch: HighwayBatch, poses: np.ndarray, t: float) -> np.ndarray:
        """``observe_vehicles`` (P, N, 2 num_observed) from the (x, y) of poses (P, N, 3)."""
        poses = np.asarray(poses, dtype=float)
        if poses.ndim != 3 or poses.shape[-1] != 3:
            raise ValueError(f"poses must have shape (P, N, 3), got {poses.shape}")
        return observe_vehicles(self._check_batch(batch), poses[..., :2], t)

    def funnel_sequence_cost(
        self, plan: Plan, batch: HighwayBatch, funnels, prune: bool = True
    ) -> CostResult:
        """``costs.funnel_sequence_cost``."""
        return costs.funnel_sequence_cost(plan, self._check_batch(batch), funnels, prune=prune)

    def rollout_cost(
        self,
        plan: Plan,
        batch: HighwayBatch,
        rollouts: RolloutModel,
        disturbance: PiecewiseConstantDisturbance,
    ) -> CostResult:
        """``costs.rollout_cost``."""
        return costs.rollout_cost(plan, self._check_batch(batch), rollouts, disturbance)

    def decision_lattice(
        self, batch: HighwayBatch, library: Sequence[MotionPrimitive], num_decisions: int
    ) -> DecisionLattice:
        """Slot l is lane l: decision m is anchored at x = m * dx (dx: every primitive's
        advance) on the centre of lane l; raises unless every primitive advances equally,
        keeps its heading and moves by a whole number of lanes."""
        config = self.config
        disp = end_displacements(library)
        steps = disp[:, 1] / config.lane_width
        if (
            np.ptp(disp[:, 0]) > 1e-9
            or np.any(np.abs(disp[:, 2]) > 0)
            or np.any(np.abs(steps - np.round(steps)) > 1e-9)
        ):
            raise ValueError(
                "the hindsight expert needs primitives that advance equally, keep their heading "
                f"and move by whole lanes; end displacements are {disp.tolist()}"
            )
        anchors = np.zeros((num_decisions, config.num_lanes, 3))
        anchors[..., 0] = float(disp[0, 0]) * np.arange(num_decisions)[:, None]
        anchors[..., 1] = config.lane_width * np.arange(config.num_lanes)
        return DecisionLattice(
            anchors=anchors,
            shifts=np.round(steps).astype(int),
            start_slots=self._check_batch(batch).ego_lane,
        )
