"""Real `cslam world` and `cslam record` processes, with the agents played by the test
(real ``Agent`` objects in this process): bad and forged reports are refused with the
sender and reason, logged in events.jsonl, and the run carries on to the end."""

from __future__ import annotations

import json
from pathlib import Path

from agents.agent import REPORT, Agent, Received
from cslam.launcher import free_port
from protocol import AgentConfig, decode, encode
from protocol.accounting import Ledger
from protocol.bus import Bus, Incoming, Presence
from protocol.keys import AGENT, CONFIG, SENSE, STATS, WORLD, agent_key, robot_world_key
from protocol.session import build_config
from tests.runtime_support import TWO, Processes, new_run_id, rows, write_scenario

STEPS = 8
BAD_AT = 3  # the timestep at which robot 2's key also carries two bad reports


def test_world_and_recorder_refuse_bad_reports_and_carry_on(tmp_path: Path) -> None:
    run, port, out = new_run_id(), free_port(), tmp_path / "out"
    scenario = write_scenario(tmp_path / "two.toml", TWO, steps=STEPS, method="single")
    endpoint = f"tcp/127.0.0.1:{port}"
    with Processes() as procs:
        world = procs.start("world", f"--scenario={scenario}", f"--run={run}",
                            f"--listen={endpoint}", "--expect-recorder",
                            "--log-level=warning", run=run)
        record = procs.start("record", f"--run={run}", f"--connect={endpoint}",
                             "--listen=tcp/127.0.0.1:0", f"--out={out}", "--quiet",
                             "--no-progress", "--log-level=error", run=run)
        with Bus.open(build_config([endpoint], ["tcp/127.0.0.1:0"], connect_timeout_s=30),
                      run) as bus:
            play_the_agents(bus, run)
        world_code, world_err = procs.finish(world, timeout_s=60)
        record_code, _ = procs.finish(record, timeout_s=60)
    assert world_code == 0 and record_code == 0
    assert "rejected a report from 2: not a msgpack message" in world_err
    assert "rejected a report from 2: sender id 1 does not match its key (2)" in world_err
    assert len(rows(out)) == 2 * STEPS  # every genuine report made its row
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    refused = {(e.get("role"), e["peer"], e["reason"].split(":")[-1].strip())
               for e in events if e["kind"] == "rejected"}
    assert ("world", 2, "sender id 1 does not match its key (2)") in refused
    assert ("recorder", 2, "sender id 1 does not match its key (2)") in refused
    assert {r for r in refused if r[0] == "world"} == {
        ("world", 2, "sender id 1 does not match its key (2)"),
        ("world", 2, "ExtraData")}


def play_the_agents(bus: Bus, run: str) -> None:
    """Robots 1 and 2 of the run until the world leaves; robot 2 sends two bad reports
    at ``BAD_AT``."""
    bus.watch(WORLD)
    ev = bus.next(30.0)
    assert isinstance(ev, Presence) and ev.alive
    agents = {}
    for k in (1, 2):
        config = decode(bus.fetch(robot_world_key(run, k, CONFIG), 10.0), expect=AgentConfig)
        assert isinstance(config, AgentConfig)
        agents[k] = Agent(config)
        bus.subscribe(robot_world_key(run, k, SENSE), SENSE)
        bus.announce(AGENT, k)
    while isinstance(ev := bus.next(30.0), Incoming):
        k = ev.key.robot
        for send in agents[k].handle(Received(SENSE, 0, ev.payload), 0.0):
            assert send.channel == REPORT
            bus.put(agent_key(run, k, REPORT), send.payload)
            if k == 1 and agents[k].timestep == BAD_AT:
                bus.put(agent_key(run, 2, REPORT), b"\x93garbage")
                bus.put(agent_key(run, 2, REPORT), send.payload)  # robot 1's, on 2's key
    assert isinstance(ev, Presence) and ev.role == WORLD and not ev.alive
    for k in (1, 2):
        bus.put(agent_key(run, k, STATS), encode(Ledger().stats(run, AGENT, k)))
