"""Scenarios: batched environments and observations.

Importing this package registers ``drake_funnels/HighwayFunnels-v0`` with gymnasium (by entry
point string, so neither highway-env nor pygame is imported here).
"""

from __future__ import annotations

import gymnasium

from drake_funnels.scenarios.highway import HighwayBatch, HighwayScenarioConfig
from drake_funnels.scenarios.observations import nearest_vehicle_observation

HIGHWAY_ENV_ID = "drake_funnels/HighwayFunnels-v0"

if HIGHWAY_ENV_ID not in gymnasium.registry:
    gymnasium.register(
        id=HIGHWAY_ENV_ID,
        entry_point="drake_funnels.scenarios.gym_env:HighwayFunnelsEnv",
        max_episode_steps=None,
    )

__all__ = [
    "HIGHWAY_ENV_ID",
    "HighwayBatch",
    "HighwayScenarioConfig",
    "nearest_vehicle_observation",
]
