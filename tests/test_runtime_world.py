"""Real `cslam world` and `cslam record` processes, with the agents played by the test
(real ``Agent`` objects in this process): bad and forged reports are refused with the
sender and reason, logged in events.jsonl, and the run carries on to the end; reports
lost on the way are asked for again, by the world and by the recorder."""

from __future__ import annotations

import json
import time
from pathlib import Path

import zenoh

from agents.agent import REPORT, Agent, Received
from cslam.launcher import free_port
from protocol import AgentConfig, decode, encode
from protocol.accounting import Ledger
from protocol.bus import Bus, History, Incoming, Presence
from protocol.keys import (
    AGENT,
    CONFIG,
    RECORDER,
    SENSE,
    STATS,
    WORLD,
    agent_key,
    robot_world_key,
)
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


def test_reports_lost_on_the_way_are_asked_for_again(tmp_path: Path) -> None:
    """Robot 2's reports of timestep ``BAD_AT`` and of the final one never come live,
    only as answers to queries: the world goes on long before its step deadline (20
    minutes here) and the recorder writes every row."""
    run, port, out = new_run_id(), free_port(), tmp_path / "out"
    scenario = write_scenario(tmp_path / "two.toml", TWO, steps=STEPS, method="single")
    endpoint = f"tcp/127.0.0.1:{port}"
    with Processes() as procs:
        world = procs.start("world", f"--scenario={scenario}", f"--run={run}",
                            f"--listen={endpoint}", "--expect-recorder", "--deadline=60",
                            "--log-level=warning", run=run)
        record = procs.start("record", f"--run={run}", f"--connect={endpoint}",
                             "--listen=tcp/127.0.0.1:0", f"--out={out}", "--quiet",
                             "--no-progress", "--log-level=error", run=run)
        started = time.monotonic()
        with Bus.open(build_config([endpoint], ["tcp/127.0.0.1:0"], connect_timeout_s=30),
                      run) as bus:
            play_the_agents(bus, run, lose={BAD_AT, STEPS - 1})
        world_code, world_err = procs.finish(world, timeout_s=60)
        record_code, _ = procs.finish(record, timeout_s=60)
    assert world_code == 0 and record_code == 0
    assert "no report from robots" not in world_err  # never waited out the deadline
    assert time.monotonic() - started < 60
    assert len(rows(out)) == 2 * STEPS
    assert {(r["robot"], r["timestep"]) for r in rows(out)} >= {
        ("2", str(BAD_AT)), ("2", str(STEPS - 1))}


def play_the_agents(bus: Bus, run: str, lose: set[int] | None = None) -> None:
    """Robots 1 and 2 of the run until the world leaves (and, if ``lose``, the
    recorder); robot 2 sends two bad reports at ``BAD_AT``, or, with ``lose``, keeps
    its reports of those timesteps for queries only."""
    kept = History()
    if lose is not None:
        key = agent_key(run, 2, REPORT)

        def answer_late(query: zenoh.Query) -> None:
            time.sleep(0.5)  # after the stats: the final report must be waited for
            kept.answer(query, key)

        bus.answer(key, answer_late)
    bus.watch(WORLD)
    ev = bus.next(30.0)
    assert isinstance(ev, Presence) and ev.alive
    if lose is not None:
        bus.watch(RECORDER)
    agents = {}
    for k in (1, 2):
        config = decode(bus.fetch(robot_world_key(run, k, CONFIG), 10.0), expect=AgentConfig)
        assert isinstance(config, AgentConfig)
        agents[k] = Agent(config)
        bus.subscribe(robot_world_key(run, k, SENSE), SENSE)
        bus.announce(AGENT, k)
    while not isinstance(ev := bus.next(30.0), Presence) or ev.role == RECORDER:
        if isinstance(ev, Presence):
            continue
        assert isinstance(ev, Incoming)
        k = ev.key.robot
        for send in agents[k].handle(Received(SENSE, 0, ev.payload), 0.0):
            assert send.channel == REPORT
            t = agents[k].timestep
            if k == 2:
                kept.add(t, send.payload)
            if lose is None or k == 1 or t not in lose:
                bus.put(agent_key(run, k, REPORT), send.payload)
            if lose is None and k == 1 and t == BAD_AT:
                bus.put(agent_key(run, 2, REPORT), b"\x93garbage")
                bus.put(agent_key(run, 2, REPORT), send.payload)  # robot 1's, on 2's key
    assert isinstance(ev, Presence) and ev.role == WORLD and not ev.alive
    for k in (1, 2):
        bus.put(agent_key(run, k, STATS), encode(Ledger().stats(run, AGENT, k)))
    while lose is not None and not (isinstance(ev, Presence) and ev.role == RECORDER
                                    and not ev.alive):
        ev = bus.next(30.0)  # the recorder may still ask for the final report
        assert ev is not None
