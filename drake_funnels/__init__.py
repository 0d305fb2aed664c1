"""drake_funnels: provably robust motion planners from funnel libraries and PAC-Bayes bounds.

Public entry points: ``drake_funnels.robots.car`` and ``drake_funnels.robots.drone`` (the
paper's robots: ``funnel_problem``, ``funnel_library``), ``drake_funnels.funnels.from_diagram``
(a funnel of your own closed loop), ``drake_funnels.funnels.interval`` / ``sos`` / ``verify``,
the ``drake-funnels pipeline`` command, and the gymnasium environments below.

Importing this package registers the gymnasium environments (by entry point string, so
neither pydrake, torch, highway-env nor pygame is imported here), as highway-env does::

    import gymnasium
    import drake_funnels

    gymnasium.register_envs(drake_funnels)
    env = gymnasium.make("drake_funnels/HighwayFunnels-v0", config={"num_vehicles": 6})
    env = gymnasium.make("drake_funnels:drake_funnels/HighwayFunnels-v0")  # no import needed
    env = gymnasium.make("drake_funnels/ForestFunnels-v0", render_mode="rgb_array")
"""

from gymnasium.envs.registration import register, registry

__version__ = "0.1.0"

#: The highway task (``drake_funnels.scenarios.highway.gym_env.HighwayFunnelsEnv``).
HIGHWAY_ENV_ID = "drake_funnels/HighwayFunnels-v0"
#: The forest task (``drake_funnels.scenarios.forest.gym_env.ForestFunnelsEnv``).
FOREST_ENV_ID = "drake_funnels/ForestFunnels-v0"


def register_envs() -> None:
    """Registers the environments with gymnasium; idempotent."""
    if HIGHWAY_ENV_ID not in registry:
        register(
            id=HIGHWAY_ENV_ID,
            entry_point="drake_funnels.scenarios.highway.gym_env:HighwayFunnelsEnv",
            max_episode_steps=None,
        )
    if FOREST_ENV_ID not in registry:
        register(
            id=FOREST_ENV_ID,
            entry_point="drake_funnels.scenarios.forest.gym_env:ForestFunnelsEnv",
            max_episode_steps=None,
        )


register_envs()
