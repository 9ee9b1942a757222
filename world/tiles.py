"""Larger worlds made of copies of the paper's, for scaling runs: ``cols x rows`` tiles
of the paper scenario, each with its 100 landmarks and 4 robots, so that landmark
density, routes and meetings stay the paper's while the robot count grows.

``tiles{8,16,32}``: the tiles side by side, one team: robots of neighbouring tiles meet
across the tile borders (24 m apart), so maps and neighbourhoods grow with the world.
``teams{8,16,32}``: the tiles apart by more than any range (radio, sensor, detection),
separate teams: every robot does exactly what it does in the paper world, so that a
run's cost per robot stays that of the paper scenario (weak scaling).

    python -m world.tiles        # rewrites world/scenarios/{tiles,teams}{8,16,32}.toml
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from world.scenario import Scenario, dump_scenario, load_scenario

SHIPPED = {8: (2, 1), 16: (2, 2), 32: (4, 2)}  # robots -> (cols, rows)


def team_gap(base: Scenario) -> float:
    """Metres between two tiles that no robot hears, detects or sees across."""
    return max(base.radio.range, base.sensor.max_range, base.detect.max_range) + 10.0


def tiled(base: Scenario, cols: int, rows: int, gap: float = 0.0,
          name: str = "tiles") -> Scenario:
    """``base`` repeated ``cols x rows`` times, ``gap`` metres apart; robot k of tile j
    gets id j * K + k."""
    width, height = base.world.size
    robots, landmarks = [], []
    count = len(base.robots)
    for j in range(cols * rows):
        dx, dy = (j % cols) * (width + gap), (j // cols) * (height + gap)
        landmarks += [(x + dx, y + dy) for x, y in base.world.landmarks]
        for k, r in enumerate(base.robots):
            robots.append(replace(
                r, id=j * count + k + 1, start=(r.start[0] + dx, r.start[1] + dy, r.start[2]),
                waypoints=tuple((x + dx, y + dy) for x, y in r.waypoints)))
    size = (width * cols + gap * (cols - 1), height * rows + gap * (rows - 1))
    world = replace(base.world, size=size, landmarks=tuple(landmarks))
    return replace(base, name=f"{name}{cols * rows * count}", world=world,
                   robots=tuple(robots), drops=())


def shipped_text(robots: int, teams: bool = False) -> str:
    """The file of the shipped scaling scenario with this many robots: one team
    (``tiles``) or separate teams (``teams``)."""
    cols, rows = SHIPPED[robots]
    paper = load_scenario("paper")
    if teams:
        gap = team_gap(paper)
        head = (f"# {cols} x {rows} copies of the paper scenario ({robots} robots, "
                f"{100 * cols * rows} landmarks), {gap:g} m apart: separate teams, each "
                "as in the paper world.\n# Made by `python -m world.tiles`.\n")
        return head + dump_scenario(tiled(paper, cols, rows, gap, "teams"))
    head = (f"# {cols} x {rows} copies of the paper scenario ({robots} robots, "
            f"{100 * cols * rows} landmarks): made by `python -m world.tiles`.\n")
    return head + dump_scenario(tiled(paper, cols, rows))


def main() -> None:
    folder = Path(__file__).parent / "scenarios"
    for robots in SHIPPED:
        (folder / f"tiles{robots}.toml").write_text(shipped_text(robots))
        (folder / f"teams{robots}.toml").write_text(shipped_text(robots, teams=True))


if __name__ == "__main__":
    main()
