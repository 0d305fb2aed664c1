"""Scenarios: the tasks the planner and the learning stages run on.

``base`` holds the interface (``Scenario``, ``Robot``, ``EnvironmentBatch``,
``DecisionLattice``); each scenario is a package implementing it (``highway``: the car in
traffic). ``drake_funnels/HighwayFunnels-v0`` (``HIGHWAY_ENV_ID``) is registered with
gymnasium by ``import drake_funnels``, which importing this package implies.
"""

from __future__ import annotations

from drake_funnels import HIGHWAY_ENV_ID
from drake_funnels.scenarios.base import DecisionLattice, EnvironmentBatch, Robot, Scenario

__all__ = ["HIGHWAY_ENV_ID", "DecisionLattice", "EnvironmentBatch", "Robot", "Scenario"]
