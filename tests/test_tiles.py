"""The shipped scaling scenarios: copies of the paper world, reproducible."""

from __future__ import annotations

from pathlib import Path

import pytest

import world
from cslam.sim import simulate
from world.scenario import load_scenario
from world.tiles import SHIPPED, shipped_text, team_gap, tiled


@pytest.mark.parametrize("teams", [False, True])
@pytest.mark.parametrize("robots", sorted(SHIPPED))
def test_shipped_scaling_scenarios_are_what_the_generator_makes(robots: int,
                                                                teams: bool) -> None:
    name = f"{'teams' if teams else 'tiles'}{robots}"
    path = Path(world.__file__).parent / "scenarios" / f"{name}.toml"
    assert path.read_text() == shipped_text(robots, teams)
    s = load_scenario(name)
    cols, rows = SHIPPED[robots]
    gap = team_gap(load_scenario("paper")) if teams else 0.0
    assert s.name == name
    assert len(s.robots) == robots and len({r.id for r in s.robots}) == robots
    assert s.world.size == (100.0 * cols + gap * (cols - 1), 100.0 * rows + gap * (rows - 1))
    assert len(s.world.landmarks) == 100 * cols * rows


def test_a_team_apart_from_the_others_runs_as_in_the_paper_world(tmp_path: Path) -> None:
    paper = load_scenario("paper")
    assert team_gap(paper) > max(paper.radio.range, paper.sensor.max_range,
                                 paper.detect.max_range)
    # Robots 1-4 of teams8 are the paper's: the same rows, evaluation included.
    alone = simulate(paper.with_overrides(steps=25), tmp_path / "paper")
    teams = simulate(load_scenario("teams8").with_overrides(steps=25), tmp_path / "teams")
    for k in "1234":
        assert teams["robots"][k] == alone["robots"][k] | {
            key: teams["robots"][k][key] for key in ("compute_ms_median", "wait_ms_median")}
    assert {r.id for r in load_scenario("teams8").robots} == set(range(1, 9))


def test_tiles_keep_the_paper_routes_shifted() -> None:
    paper = load_scenario("paper")
    two = tiled(paper, 2, 1)
    for a, b in zip(paper.robots, two.robots[4:], strict=True):
        assert b.id == a.id + 4
        assert b.start == (a.start[0] + 100.0, a.start[1], a.start[2])
        assert b.waypoints == tuple((x + 100.0, y) for x, y in a.waypoints)
