"""Link drops without the network: live drops with a duration, the drop and restore
events of a run, and agents that go single through a drop and come back in the frame
they had."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cslam.driver import LocalNetwork
from cslam.sim import simulate
from tests.live_support import write_pair
from tests.runtime_support import rows
from world.radio import drop_changes
from world.scenario import load_scenario
from world.simulation import World


@pytest.fixture
def world(tmp_path: Path) -> World:
    return World(load_scenario(write_pair(tmp_path / "pair.toml", steps=40)), "r")


def test_a_timed_drop_starts_at_the_next_timestep_and_lasts_its_duration(world: World) -> None:
    first = world.step()
    assert first.cut == frozenset() and first.truth.links[0, 1] > 0
    assert world.set_drop(2, 1, True, duration=1.0) is True
    steps = [world.step() for _ in range(7)]
    # timesteps 1..5 (0.2 s to 1.0 s) are cut, 6 (1.2 s = 0.2 s + 1 s) is not
    assert [ws.cut for ws in steps] == [frozenset({(1, 2)})] * 5 + [frozenset()] * 2
    assert [bool(ws.truth.links[0, 1] > 0) for ws in steps] == [False] * 5 + [True] * 2
    assert all(ws.sensor[1].nbr_ids.size == 0 for ws in steps[:5])
    assert steps[5].sensor[1].nbr_ids.tolist() == [2]


def test_a_restore_says_whether_there_was_a_live_drop_to_end(world: World) -> None:
    assert world.set_drop(1, 2, False) is False
    assert world.set_drop(1, None, True) is True
    assert world.set_drop(1, 2, False) is False  # robot 1 is isolated, not link 1-2
    assert world.step().cut == frozenset({(1,)})
    assert world.set_drop(1, None, False) is True
    assert world.step().cut == frozenset()


def test_a_new_drop_of_a_cut_link_replaces_the_old_one(world: World) -> None:
    world.set_drop(1, 2, True)  # until restored
    world.step()
    world.set_drop(1, 2, True, duration=0.4)
    assert [world.step().cut for _ in range(3)] == [frozenset({(1, 2)})] * 2 + [frozenset()]


def test_drop_changes_name_what_ended_then_what_began() -> None:
    assert drop_changes(frozenset({(1, 2), (3,)}), frozenset({(3,), (2, 4), (1,)})) == [
        ("restore", (1, 2)), ("drop", (1,)), ("drop", (2, 4))]


def test_agents_go_single_in_a_drop_and_come_back_in_the_frame_they_had(world: World) -> None:
    net = LocalNetwork([world.agent_config(k) for k in world.robot_ids])
    one, two = net.agents[1], net.agents[2]
    for _ in range(20):
        reports = net.step(world.step().sensor)
    assert [(r.mode, r.frame) for r in reports] == [("multi", 1), ("multi", 1)]
    table = two.frames.arrays()
    assert two.frames.find(2, 1) is not None

    world.set_drop(2, None, True, duration=1.0)  # robot 2 isolated for five timesteps
    for _ in range(5):
        reports = net.step(world.step().sensor)
        assert [(r.mode, r.frame, r.nbr_ids.size) for r in reports] == [("single", 1, 0)] * 2
        for kept, now in zip(table, two.frames.arrays(), strict=True):
            np.testing.assert_array_equal(kept, now)
    assert (one.frame, two.frame) == (1, 1)
    reports = net.step(world.step().sensor)  # the link is back: no new frame agreement
    assert [(r.mode, r.frame, r.nbr_ids.tolist()) for r in reports] == [
        ("multi", 1, [2]), ("multi", 1, [1])]


def test_sim_logs_the_scenario_drops_as_they_begin_and_end(tmp_path: Path) -> None:
    scenario = write_pair(tmp_path / "pair.toml", steps=30)
    with scenario.open("a") as f:
        f.write("\n[[drops]]\nlink = [2, 1]\nstart = 3.0\nend = 4.0\n")
    simulate(load_scenario(scenario), tmp_path / "out")
    events = [json.loads(line) for line in (tmp_path / "out/events.jsonl").read_text()
              .splitlines()]
    drops = [(e["kind"], e["timestep"], e["robots"]) for e in events
             if e["kind"] in ("drop", "restore")]
    assert drops == [("drop", 15, [1, 2]), ("restore", 20, [1, 2])]
    modes = {(int(r["timestep"]), int(r["robot"])): r["mode"] for r in rows(tmp_path / "out")}
    assert {modes[t, k] for t in range(15, 20) for k in (1, 2)} == {"single"}
    assert modes[20, 1] == modes[20, 2] == "multi"
