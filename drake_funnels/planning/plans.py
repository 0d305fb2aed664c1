"""A plan: the primitive sequences P policies chose in N environments (``planner.plan``).

Frames: an anchor is a pose (x, y, theta for the car; the first three state components, see
``drake_funnels.scenarios.base``) in the scenario's world frame; a primitive's local frame is
the world frame translated by its anchor.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from drake_funnels.rollouts.disturbances import PiecewiseConstantDisturbance


@dataclass(frozen=True, eq=False)
class Plan:
    """Primitive sequences chosen by P policies in N environments.

    Attributes:
        decisions: (P, N, K) primitive index per decision (library order), or
            (P, N, D, K) for ``observe="actual"`` (one sequence per disturbance signal).
            -1 where no primitive was composable (then also at every later decision).
        anchors: decisions.shape + (3,): world-frame pose (x [m], y [m], theta [rad]) of the
            local frame of each executed primitive (its nominal start). After a -1 the anchor
            stays put.
        names: primitive names, index j of ``decisions`` is ``names[j]``.
        duration: T, duration of every primitive [s]; decision m happens at ``m T``.
        observe: "nominal" or "actual".
        initial_state: (n,) state at t = 0 in the first primitive's local frame (n: the
            robot's state dimension; the default (3,) zeros is the car's nominal start).
        disturbance: the signals an "actual" plan was made under (None for "nominal").
    """

    decisions: np.ndarray
    anchors: np.ndarray
    names: tuple[str, ...]
    duration: float
    observe: str = "nominal"
    initial_state: np.ndarray = field(default_factory=lambda: np.zeros(3))
    disturbance: PiecewiseConstantDisturbance | None = None

    @property
    def num_policies(self) -> int:
        return self.decisions.shape[0]

    @property
    def num_environments(self) -> int:
        return self.decisions.shape[1]

    @property
    def num_decisions(self) -> int:
        """K."""
        return self.decisions.shape[-1]

    @property
    def decision_times(self) -> np.ndarray:
        """(K,) times of the decisions [s]."""
        return self.duration * np.arange(self.num_decisions)

    def decisions_4d(self) -> np.ndarray:
        """decisions as (P, N, D', K), D' = 1 for a nominal plan."""
        return self.decisions if self.decisions.ndim == 4 else self.decisions[:, :, None]

    def anchors_4d(self) -> np.ndarray:
        """anchors as (P, N, D', K, 3)."""
        return self.anchors if self.anchors.ndim == 5 else self.anchors[:, :, None]
