"""The world: scenarios, ground-truth simulation, sensors, radio links and drops.

Pure computation; the world process is a thin shell around ``World``.
"""

from world.radio import comm_types
from world.scenario import (
    Scenario,
    ScenarioError,
    dump_scenario,
    load_scenario,
    parse_scenario,
    shipped_scenarios,
)
from world.simulation import World, WorldStep

__all__ = [
    "Scenario",
    "ScenarioError",
    "World",
    "WorldStep",
    "comm_types",
    "dump_scenario",
    "load_scenario",
    "parse_scenario",
    "shipped_scenarios",
]
