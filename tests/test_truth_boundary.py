"""No agent ever reads the truth: only the evaluation does."""

from __future__ import annotations

import ast
from dataclasses import replace
from pathlib import Path

import numpy as np

from cslam.driver import LocalNetwork
from tests.factories import scenario_text
from world.scenario import parse_scenario
from world.simulation import World

AGENTS = Path(__file__).resolve().parents[1] / "agents"


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def test_no_agent_module_imports_the_world_or_the_evaluation() -> None:
    modules = sorted(AGENTS.glob("*.py"))
    assert len(modules) > 10
    for path in modules:
        assert not _imports(path) & {"world", "cslam"}, path.name


def _run(truthful: bool) -> list:
    """The reports of a short unknown-association run; with ``truthful`` every
    observation carries its true landmark id, which the agents must not use."""
    text = scenario_text(robots=2, steps=30, method="posterior", iterations=3)
    world = World(parse_scenario(text, "t.toml"), "t")
    assert world.agent_config(1).association == "unknown"
    net = LocalNetwork([world.agent_config(k) for k in world.robot_ids])
    reports = []
    while (ws := world.step()) is not None:
        sensor = ws.sensor
        assert all((s.obs_ids == -1).all() for s in sensor.values())  # none sent
        if truthful:
            sensor = {k: replace(s, obs_ids=np.arange(s.obs.shape[0], dtype=np.int32))
                      for k, s in sensor.items()}
        reports += net.step(sensor)
    return reports


def test_under_unknown_association_true_ids_would_change_nothing() -> None:
    plain, told = _run(False), _run(True)
    assert len(plain) == len(told) > 0
    assert any(r.mode == "multi" for r in plain)  # consensus ran, not only the filters
    for a, b in zip(plain, told, strict=True):
        np.testing.assert_array_equal(a.pose, b.pose)
        np.testing.assert_array_equal(a.map_means, b.map_means)
        np.testing.assert_array_equal(a.map_labels, b.map_labels)
