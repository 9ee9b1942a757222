"""Larger worlds made of copies of the paper's, for scaling runs: ``cols x rows`` tiles
of the paper scenario side by side, each with its 100 landmarks and 4 robots, so that
landmark density, routes and meetings stay the paper's while the robot count grows
(robots of neighbouring tiles meet across the tile borders, 24 m apart).

    python -m world.tiles        # rewrites world/scenarios/tiles{8,16,32}.toml
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from world.scenario import Scenario, dump_scenario, load_scenario

SHIPPED = {8: (2, 1), 16: (2, 2), 32: (4, 2)}  # robots -> (cols, rows)


def tiled(base: Scenario, cols: int, rows: int) -> Scenario:
    """``base`` repeated ``cols x rows`` times; robot k of tile j gets id j * K + k."""
    width, height = base.world.size
    robots, landmarks = [], []
    count = len(base.robots)
    for j in range(cols * rows):
        dx, dy = (j % cols) * width, (j // cols) * height
        landmarks += [(x + dx, y + dy) for x, y in base.world.landmarks]
        for k, r in enumerate(base.robots):
            robots.append(replace(
                r, id=j * count + k + 1, start=(r.start[0] + dx, r.start[1] + dy, r.start[2]),
                waypoints=tuple((x + dx, y + dy) for x, y in r.waypoints)))
    world = replace(base.world, size=(width * cols, height * rows), landmarks=tuple(landmarks))
    return replace(base, name=f"tiles{cols * rows * count}", world=world,
                   robots=tuple(robots), drops=())


def shipped_text(robots: int) -> str:
    """The file of the shipped scaling scenario with this many robots."""
    cols, rows = SHIPPED[robots]
    head = (f"# {cols} x {rows} copies of the paper scenario ({robots} robots, "
            f"{100 * cols * rows} landmarks): made by `python -m world.tiles`.\n")
    return head + dump_scenario(tiled(load_scenario("paper"), cols, rows))


def main() -> None:
    folder = Path(__file__).parent / "scenarios"
    for robots in SHIPPED:
        (folder / f"tiles{robots}.toml").write_text(shipped_text(robots))


if __name__ == "__main__":
    main()
