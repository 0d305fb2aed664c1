"""Planning over a funnel library, in any scenario (``drake_funnels.scenarios.base``): the
receding-horizon planner (``planner``), its plans (``plans``), the batched twin's rollout model
(``rollout_model``) and the drivers of the two costs (``costs``)."""
