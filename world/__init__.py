"""The world: scenarios, ground-truth simulation, sensors, radio links and drops, and
the replay of recorded datasets (MRCLAM).

Pure computation; the world process is a thin shell around ``World`` or
``ReplayWorld`` (``load_world`` picks the scenario's).
"""

from world.mrclam import DatasetError, load_mrclam
from world.radio import comm_types
from world.replay import (
    ReplayWorld,
    dataset_scenario,
    load_world,
    scenario_robot_ids,
)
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
    "DatasetError",
    "ReplayWorld",
    "Scenario",
    "ScenarioError",
    "World",
    "WorldStep",
    "comm_types",
    "dataset_scenario",
    "dump_scenario",
    "load_mrclam",
    "load_scenario",
    "load_world",
    "parse_scenario",
    "scenario_robot_ids",
    "shipped_scenarios",
]
