"""The obstacle field as a ``Scenario`` (``drake_funnels.scenarios.base``): the drone through
50 trees with a depth camera (paper Sec. VI-B, Table II).

    scenario = ForestScenario()                       # ForestConfig(), whole-box primitives
    batch = scenario.environments(range(100))         # a ForestBatch
    funnels = scenario.robot.funnel_library()
    plan = planner.plan(scores, scenario, batch, scenario.robot.primitive_library(), funnels)
    C = scenario.funnel_sequence_cost(plan, batch, funnels).cost

The robot is a ``robots.drone_robot.DroneRobot`` (default: ``DroneRobot.whole_box()``, the seven
turns of at most 0.24 m certified at the paper's whole disturbance box); a pose is the drone's
position (x, y, z) [m] in the forest's world frame (``field``), and the policy sees the depth
image (``camera``) taken at the pose with level attitude, flattened to ``H * W`` numbers in
[0, 1]. With ``observe="nominal"`` every decision happens at the nominal start of a primitive,
which is level: the image is the one the drone would take there. Under ``observe="actual"``
the image is taken at the actual position, still level (an approximation of the camera's
attitude: not used by the pipeline).

Decision lattice: every primitive advances 1 m along +y and moves sideways by a multiple of one
*spacing* (0.08 m for the whole-box turns); the slots are the lateral offsets
``(l - l0) * spacing`` between the walls, ``l0`` the start's slot.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from drake_funnels.funnels.problem import DisturbanceBox
from drake_funnels.learning.vision_policy import VisionPolicyArchitecture
from drake_funnels.planning.costs import CostResult
from drake_funnels.planning.plans import Plan
from drake_funnels.planning.rollout_model import RolloutModel, end_displacements
from drake_funnels.primitives.base import MotionPrimitive
from drake_funnels.robots.drone_robot import DroneRobot
from drake_funnels.rollouts.disturbances import PiecewiseConstantDisturbance
from drake_funnels.scenarios.base import DecisionLattice
from drake_funnels.scenarios.forest import adversarial, costs
from drake_funnels.scenarios.forest.camera import CameraConfig, render_depth
from drake_funnels.scenarios.forest.field import ForestBatch, ForestConfig


@dataclass(frozen=True)
class ForestScenario:
    """The paper's forest task (Sec. VI-B) for the generic planner, costs and stages.

    Attributes:
        config: the field; every batch this scenario takes must have been drawn with it.
        camera: the depth camera.
        robot: the drone and the disturbance box its funnels hold for.
        horizon: K, primitives per episode (the paper's 14: one per metre of the field).
        architecture: the policy network on the depth image.
    """

    config: ForestConfig = field(default_factory=ForestConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    robot: DroneRobot = field(default_factory=DroneRobot.whole_box)
    horizon: int = 14
    architecture: VisionPolicyArchitecture = field(default_factory=VisionPolicyArchitecture)

    name: ClassVar[str] = "forest"

    def __post_init__(self):
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, int) or self.horizon < 1:
            raise ValueError(
                f"ForestScenario.horizon must be an integer >= 1, got {self.horizon!r}"
            )
        size = self.camera.width * self.camera.height
        if self.architecture.obs_dim != size:
            raise ValueError(
                f"the policy takes {self.architecture.obs_dim} numbers, the camera gives "
                f"{self.camera.width} x {self.camera.height} = {size}"
            )

    @property
    def disturbance_box(self) -> DisturbanceBox:
        """The box the drone's funnels hold for (the paper's whole box by default)."""
        return self.robot.disturbance

    @property
    def policy_architecture(self) -> VisionPolicyArchitecture:
        return self.architecture

    @property
    def num_decisions(self) -> int:
        return self.horizon

    @property
    def decision_period(self) -> float:
        return _primitive_duration(self.robot)

    def environments(self, seeds) -> ForestBatch:
        """``ForestBatch.from_seeds(seeds, self.config)``."""
        return ForestBatch.from_seeds(seeds, self.config)

    def _check_batch(self, batch) -> ForestBatch:
        if not isinstance(batch, ForestBatch):
            raise TypeError(f"batch must be a ForestBatch, got {type(batch).__name__}")
        if batch.config != self.config:
            raise ValueError(
                "batch was drawn for another ForestConfig than this scenario's: use "
                "ForestScenario(batch.config)"
            )
        return batch

    def start_poses(self, batch: ForestBatch) -> np.ndarray:
        """(N, 3): the field's start position."""
        n = len(self._check_batch(batch))
        return np.broadcast_to(np.asarray(self.config.start), (n, 3)).copy()

    def observe(self, batch: ForestBatch, poses: np.ndarray, t: float) -> np.ndarray:
        """Depth images (P, N, H * W) in [0, 1] from the positions ``poses`` (P, N, 3); each
        distinct (environment, position) is rendered once."""
        batch = self._check_batch(batch)
        poses = np.asarray(poses, dtype=float)
        if poses.ndim != 3 or poses.shape[1:] != (len(batch), 3):
            raise ValueError(f"poses must have shape (P, N={len(batch)}, 3), got {poses.shape}")
        P, N, _ = poses.shape
        env = np.broadcast_to(np.arange(N), (P, N)).reshape(-1)
        keys = np.column_stack([env, poses.reshape(-1, 3)])
        unique, inverse = np.unique(keys, axis=0, return_inverse=True)
        images = render_depth(batch, unique[:, 0].astype(np.int64), unique[:, 1:], self.camera)
        flat = images.reshape(len(unique), -1)
        return flat[inverse.reshape(-1)].reshape(P, N, -1)

    def _cost_settings(self) -> dict:
        return {"duration": self.decision_period, "num_decisions": self.horizon}

    def funnel_sequence_cost(
        self, plan: Plan, batch: ForestBatch, funnels, prune: bool = True
    ) -> CostResult:
        """``costs.funnel_sequence_cost``."""
        return costs.funnel_sequence_cost(
            plan, self._check_batch(batch), funnels, prune, **self._cost_settings()
        )

    def rollout_cost(
        self,
        plan: Plan,
        batch: ForestBatch,
        rollouts: RolloutModel,
        disturbance: PiecewiseConstantDisturbance,
        per_sequence: bool = False,
    ) -> CostResult:
        """``costs.rollout_cost`` (``per_sequence``: one signal per (policy, environment), as
        :meth:`adversarial_disturbance` makes)."""
        return costs.rollout_cost(
            plan,
            self._check_batch(batch),
            rollouts,
            disturbance,
            per_sequence=per_sequence,
            **self._cost_settings(),
        )

    def adversarial_disturbance(
        self, plan: Plan, batch: ForestBatch, half_widths, switch_period: float
    ) -> PiecewiseConstantDisturbance:
        """One signal per (policy, environment) of the nominal ``plan``, at the corner of the box
        ``half_widths`` that pushes towards the obstacle nearest the nominal path
        (``adversarial.adversarial_disturbance``)."""
        return adversarial.adversarial_disturbance(
            plan,
            self._check_batch(batch),
            self.robot.primitive_library(),
            np.asarray(half_widths, dtype=float),
            switch_period,
        )

    def decision_lattice(
        self, batch: ForestBatch, library: Sequence[MotionPrimitive], num_decisions: int
    ) -> DecisionLattice:
        """Slot l is the lateral offset ``(l - l0) * spacing`` between the walls (module
        docstring); raises unless every primitive advances equally along +y, keeps its
        height and moves sideways by a whole number of spacings."""
        batch = self._check_batch(batch)
        spacing, shifts, advance = lattice_spacing(library)
        inner = self.config.wall_inner_x
        x0, y0, z0 = self.config.start
        per_side = int(np.floor(inner / spacing + 1e-9))
        start_slot = per_side + int(round(x0 / spacing))
        if abs(x0 / spacing - round(x0 / spacing)) > 1e-9 or not 0 <= start_slot <= 2 * per_side:
            raise ValueError(f"the start x = {x0} m must be a multiple of {spacing} m")
        offsets = spacing * (np.arange(2 * per_side + 1) - per_side)
        anchors = np.empty((num_decisions, offsets.size, 3))
        anchors[..., 0] = offsets
        anchors[..., 1] = y0 + advance * np.arange(num_decisions)[:, None]
        anchors[..., 2] = z0
        return DecisionLattice(
            anchors=anchors,
            shifts=shifts,
            start_slots=np.full(len(batch), start_slot, dtype=np.int64),
        )


def lattice_spacing(library: Sequence[MotionPrimitive]) -> tuple[float, np.ndarray, float]:
    """(spacing [m], shifts (J,), advance [m]) of primitives that advance equally along +y,
    keep their height and move sideways by whole multiples of the smallest nonzero offset;
    raises otherwise."""
    disp = end_displacements(library)
    lateral = disp[:, 0]
    nonzero = np.abs(lateral[np.abs(lateral) > 1e-12])
    spacing = float(nonzero.min()) if nonzero.size else 1.0
    steps = lateral / spacing
    if (
        np.ptp(disp[:, 1]) > 1e-9
        or disp[0, 1] <= 0
        or np.any(np.abs(disp[:, 2]) > 1e-12)
        or np.any(np.abs(steps - np.round(steps)) > 1e-9)
    ):
        raise ValueError(
            "the forest's decision lattice needs primitives that advance equally along +y, keep "
            "their height and move sideways by whole multiples of one spacing; end "
            f"displacements are {disp.tolist()}"
        )
    return spacing, np.round(steps).astype(np.int64), float(disp[0, 1])


@functools.cache
def _primitive_duration(robot: DroneRobot) -> float:
    durations = {p.duration for p in robot.primitive_library()}
    if len(durations) != 1:
        raise ValueError(f"the drone's primitives must last equally long, got {sorted(durations)}")
    return durations.pop()
