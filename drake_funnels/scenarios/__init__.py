"""Scenarios: batched environments and observations.

``drake_funnels/HighwayFunnels-v0`` (``HIGHWAY_ENV_ID``) is registered with gymnasium by
``import drake_funnels``, which importing this package implies.
"""

from __future__ import annotations

from drake_funnels import HIGHWAY_ENV_ID
from drake_funnels.scenarios.highway import HighwayBatch, HighwayScenarioConfig
from drake_funnels.scenarios.observations import nearest_vehicle_observation

__all__ = [
    "HIGHWAY_ENV_ID",
    "HighwayBatch",
    "HighwayScenarioConfig",
    "nearest_vehicle_observation",
]
