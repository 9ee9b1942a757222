"""The shipped scaling scenarios: copies of the paper world, reproducible."""

from __future__ import annotations

from pathlib import Path

import pytest

import world
from world.scenario import load_scenario
from world.tiles import SHIPPED, shipped_text, tiled


@pytest.mark.parametrize("robots", sorted(SHIPPED))
def test_shipped_scaling_scenarios_are_what_the_generator_makes(robots: int) -> None:
    path = Path(world.__file__).parent / "scenarios" / f"tiles{robots}.toml"
    assert path.read_text() == shipped_text(robots)
    s = load_scenario(f"tiles{robots}")
    cols, rows = SHIPPED[robots]
    assert len(s.robots) == robots and len({r.id for r in s.robots}) == robots
    assert s.world.size == (100.0 * cols, 100.0 * rows)
    assert len(s.world.landmarks) == 100 * cols * rows


def test_tiles_keep_the_paper_routes_shifted() -> None:
    paper = load_scenario("paper")
    two = tiled(paper, 2, 1)
    for a, b in zip(paper.robots, two.robots[4:], strict=True):
        assert b.id == a.id + 4
        assert b.start == (a.start[0] + 100.0, a.start[1], a.start[2])
        assert b.waypoints == tuple((x + 100.0, y) for x, y in a.waypoints)
