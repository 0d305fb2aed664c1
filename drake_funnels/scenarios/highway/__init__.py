"""The paper's highway (Sec. VI-A): the car in batched, exactly-known traffic.

- ``traffic``: the scenario's settings (``HighwayScenarioConfig``), N environments drawn from
  seeds (``HighwayBatch``) and the footprint geometry;
- ``observations``: the ego's sensor (``nearest_vehicle_observation``);
- ``footprints``: funnels' interval boxes grown by the car's footprint;
- ``costs``: the funnel-sequence cost C and the rollout cost c against the traffic;
- ``scenario``: ``HighwayScenario``, the ``drake_funnels.scenarios.base.Scenario`` the
  planner, the learning stages and the pipeline run on (imports Drake);
- ``gym_env``: ``drake_funnels/HighwayFunnels-v0``, the gymnasium view of one environment;
- ``highway_env_bridge``: the traffic as highway-env vehicles (the reference, and rendering).

Importing this package imports numpy only.
"""

from drake_funnels.scenarios.highway.observations import nearest_vehicle_observation
from drake_funnels.scenarios.highway.traffic import (
    HighwayBatch,
    HighwayScenarioConfig,
    footprint_corners,
    footprints_overlap,
    leaves_road,
)

__all__ = [
    "HighwayBatch",
    "HighwayScenarioConfig",
    "footprint_corners",
    "footprints_overlap",
    "leaves_road",
    "nearest_vehicle_observation",
]
