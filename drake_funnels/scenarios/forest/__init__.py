"""The paper's obstacle field (Sec. VI-B): the drone through 50 trees with a depth camera.

- ``field``: the frozen field (``ForestConfig``) and N fields drawn from seeds
  (``ForestBatch``);
- ``body``: the drone's collision disc and its reach when it tilts;
- ``camera``: the depth camera (``CameraConfig``) and the analytic ray caster (``render_depth``),
  checked against Drake's ``RgbdSensor`` (``drake_render``);
- ``costs``: the funnel-sequence cost C and the rollout cost c against the field;
- ``adversarial``: disturbances that push towards the obstacle nearest the nominal path;
- ``scenario``: ``ForestScenario``, the ``drake_funnels.scenarios.base.Scenario`` the planner,
  the learning stages and the pipeline run on (imports Drake and torch);
- ``gym_env``: ``drake_funnels/ForestFunnels-v0``, the gymnasium view of one field.

Importing this package imports numpy only.
"""

from drake_funnels.scenarios.forest.field import ForestBatch, ForestConfig

__all__ = ["ForestBatch", "ForestConfig"]
