"""The drone with its settings bound: a ``Robot`` (``drake_funnels.scenarios.base``) for a
scenario that flies other primitives or another disturbance box than ``robots.drone``'s
defaults.

    robot = DroneRobot.whole_box()          # WHOLE_BOX_PRIMITIVES at the paper's whole box
    library = robot.primitive_library()
    funnels = robot.funnel_library(progress=True)   # ~3 min on 2 cores the first time, cached

A frozen dataclass of the settings (picklable, hashable: the learning layer caches a
library per robot and ships the robot to its worker processes).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from drake_funnels.funnels.library import FunnelLibrary
from drake_funnels.funnels.problem import DisturbanceBox, FunnelProblem
from drake_funnels.primitives.base import MotionPrimitive, PrimitiveLibrary
from drake_funnels.robots import drone


@dataclass(frozen=True)
class DroneRobot:
    """``robots.drone`` with its parameters and the share of the paper's disturbance box bound.

    Attributes:
        params: the quadrotor, the gains and the primitives.
        disturbance_fraction: the funnels hold for this share of ``drone.DISTURBANCE_BOX``.
        workers: processes that compute the library's funnels (the same funnels, bit for bit).
    """

    params: drone.DroneParams = field(default_factory=drone.DroneParams)
    disturbance_fraction: float = drone.FUNNEL_DISTURBANCE_FRACTION
    workers: int = 2

    #: The batched twin's step [s] for rollouts (the attitude loop is stiff for RK3 at the
    #: twin's default step: ``drone.VERIFICATION_STEP``).
    TWIN_STEP = drone.VERIFICATION_STEP

    @classmethod
    def whole_box(cls) -> DroneRobot:
        """The seven gentler turns certified at the paper's whole box."""
        return cls(drone.DroneParams(primitives=drone.WHOLE_BOX_PRIMITIVES), 1.0)

    @property
    def disturbance(self) -> DisturbanceBox:
        """The box the funnels hold for."""
        return drone.DISTURBANCE_BOX.scaled(self.disturbance_fraction)

    def primitive_library(self) -> PrimitiveLibrary:
        return drone.primitive_library(self.params)

    def closed_loop(self, primitive: MotionPrimitive, *, reference_as_input: bool = False):
        return drone.closed_loop(primitive, self.params, reference_as_input=reference_as_input)

    def funnel_problem(self, primitive: MotionPrimitive | None = None) -> FunnelProblem:
        return drone.funnel_problem(primitive, self.params, self.disturbance)

    def funnel_library(self, *, progress: bool = False, cache_dir=None) -> FunnelLibrary:
        return drone.funnel_library(
            params=self.params,
            cache_dir=cache_dir,
            progress=progress,
            disturbance_fraction=self.disturbance_fraction,
            workers=self.workers,
        )
