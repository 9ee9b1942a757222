"""Bad input never crashes a process: truncated, wrongly typed, wrongly shaped,
non-finite, wrong-version, wrong-run and spoofed-sender messages (``tests/fuzz.py``)
thrown at the codec, at a live agent and at a live world, over real Zenoh sessions on
127.0.0.1. Each is rejected with a reason and counted, and what the process computes
is the same as without them. Payloads over the size limit are refused before decoding.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol import (
    MAX_PAYLOAD_BYTES,
    ConsensusMsg,
    ProtocolError,
    Report,
    SensorData,
    decode,
    encode,
    peek,
)
from protocol.bus import Bus, Incoming
from protocol.keys import (
    AGENT,
    CONSENSUS,
    EVENTS,
    REPORT,
    SENSE,
    WORLD,
    agent_key,
    alive_key,
    robot_world_key,
    world_key,
)
from protocol.messages import RunEvent
from protocol.session import build_config, connect_in_background
from tests.factories import consensus_msg, random_particles, report_msg, sensor_data
from tests.fuzz import CATEGORIES, corrupt, drawn, reason_fits
from tests.live_support import FakeWorld
from tests.runtime_support import ONE, Processes, new_run_id, wait_until, write_scenario

LIVE = settings(max_examples=120, deadline=None, derandomize=True, database=None,
                suppress_health_check=list(HealthCheck))
OVERSIZED = b"\x81" + b"\x00" * MAX_PAYLOAD_BYTES  # a map header, then far too much


def judge(payload: bytes, expect: type, run: str, sender: int) -> None:
    """What a receiver checks: decodes as ``expect`` of run ``run`` from ``sender``."""
    msg = decode(payload, expect=expect)
    if msg.run != run:
        raise ProtocolError(f"message of run {msg.run!r}")
    if msg.sender != sender:
        raise ProtocolError(f"sender id {msg.sender} does not match its key ({sender})")


VALID = {
    "sense": (encode(sensor_data(robot=1, t=3, nbrs=(2,))), SensorData, 0),
    "consensus": (encode(consensus_msg(random_particles(5, 3), sender=2, t=3)),
                  ConsensusMsg, 2),
    "report": (encode(report_msg(sender=1, t=3)), Report, 1),
}


@given(kind=st.sampled_from(sorted(VALID)), category=st.sampled_from(CATEGORIES),
       data=st.data())
def test_every_spoiled_message_is_refused_with_a_fitting_reason(
        kind: str, category: str, data: st.DataObject) -> None:
    payload, expect, sender = VALID[kind]
    bad = corrupt(payload, category, drawn(data))
    with pytest.raises(ProtocolError) as err:
        judge(bad, expect, "test", sender)
    assert reason_fits(category, str(err.value)), (category, str(err.value))


def test_a_payload_over_the_limit_is_refused_before_it_is_parsed() -> None:
    for read in (decode, peek):
        with pytest.raises(ProtocolError, match="exceeds the limit"):
            read(OVERSIZED)


# --- a live agent -------------------------------------------------------------------------


def _agent_reports(world: FakeWorld, steps: int, fuzz: bool) -> list[Report]:
    """Robot 1's reports of timesteps 0..steps-1, its neighbour robot 2 gone (so it is
    not waited for, yet its key is heard); with ``fuzz``, one bad message per timestep,
    on the agent's sensor key or robot 2's consensus key, whose rejection the next
    report must count."""
    token = world.bus.session.liveliness().declare_token(alive_key(world.run, AGENT, 2))
    reports = [world.step(0, (2,))]
    token.undeclare()  # robot 2 was a neighbour, and left
    wait_until(lambda: world.heard_by_agent(2), 10, "robot 1 to subscribe to robot 2")
    sent: set[bytes] = set()

    @LIVE
    @given(category=st.sampled_from(CATEGORIES), channel=st.sampled_from([SENSE, CONSENSUS]),
           data=st.data())
    def one(category: str, channel: str, data: st.DataObject) -> None:
        t = len(reports)
        pick = drawn(data)
        if channel == SENSE:
            good = encode(sensor_data(robot=1, t=t, nbrs=(2,), run=world.run))
            world.bus.put(robot_world_key(world.run, 1, SENSE), corrupt(good, category, pick))
            expected = 1
        else:  # of the timestep robot 1 has finished: it takes it at once
            good = encode(consensus_msg(random_particles(25, 3, seed=t), sender=2, t=t - 1,
                                        run=world.run))
            bad = corrupt(good, category, pick)
            expected = 0 if bad in sent else 1  # the same bytes again: a copy, dropped
            sent.add(bad)
            world.publisher(2).put(bad)
        rep = world.step(t, (2,))
        reports.append(rep)
        assert rep.rejected == expected, (category, channel, rep.rejections)
        if expected:
            who, _, reason = rep.rejections[0].partition(": ")
            assert who == ("world" if channel == SENSE else "2")
            assert reason_fits(category, reason), (category, reason)

    if fuzz:
        one()
    while len(reports) < steps:
        reports.append(world.step(len(reports), (2,)))
    return reports


@contextlib.contextmanager
def fake_world(procs: Processes) -> Iterator[FakeWorld]:
    world = FakeWorld(new_run_id(), procs, deadline_s=0.5)
    try:
        yield world
    finally:
        world.close()


def test_a_live_agent_refuses_every_bad_message_and_computes_the_same(
        procs: Processes) -> None:
    with fake_world(procs) as world:
        fuzzed = _agent_reports(world, 0, fuzz=True)
    assert len(fuzzed) > 100
    with fake_world(procs) as world:
        clean = _agent_reports(world, len(fuzzed), fuzz=False)
    assert sum(r.rejected for r in clean) == 0
    for a, b in zip(fuzzed, clean, strict=True):
        assert (a.t, a.mode, a.frame, a.iterations) == (b.t, b.mode, b.frame, b.iterations)
        np.testing.assert_array_equal(a.pose, b.pose)
        np.testing.assert_array_equal(a.map_means, b.map_means)
        np.testing.assert_array_equal(a.map_covs, b.map_covs)


def test_a_live_agent_refuses_an_oversized_payload_before_decoding(
        procs: Processes) -> None:
    with fake_world(procs) as world:
        world.step(0, ())
        world.bus.put(robot_world_key(world.run, 1, SENSE), OVERSIZED)
        rep = world.step(1, ())
    assert rep.rejected == 1
    assert "exceeds the limit" in rep.rejections[0]


# --- a live world -------------------------------------------------------------------------


class PlayedAgent:
    """The test as robot 1's agent for a real `cslam world` of one robot: it reads its
    sensor data and the world's events, and reports."""

    def __init__(self, procs: Processes, tmp_path: Path) -> None:
        from cslam.launcher import free_port

        self.run, endpoint = new_run_id(), f"tcp/127.0.0.1:{free_port()}"
        scenario = write_scenario(tmp_path / f"{self.run}.toml", ONE, steps=400)
        procs.start("world", f"--scenario={scenario}", f"--run={self.run}",
                    f"--listen={endpoint}", "--log-level=error", run=self.run)
        config = build_config([endpoint], ["tcp/127.0.0.1:0"])
        connect_in_background(config)
        self.bus = Bus.open(config, self.run)
        assert self.bus.wait_for(WORLD, 60), "no world"
        self.bus.subscribe(robot_world_key(self.run, 1, SENSE), SENSE)
        self.bus.subscribe(world_key(self.run, EVENTS), EVENTS)
        self.bus.announce(AGENT, 1)

    def next(self, channel: str) -> bytes:
        """The next payload, which must come on ``channel``."""
        while True:
            ev = self.bus.next(30.0)
            assert ev is not None, f"nothing on {channel}"
            if isinstance(ev, Incoming):
                assert ev.channel == channel, f"{ev.channel}: {ev.payload[:300]!r}"
                return ev.payload

    def sense(self, t: int) -> SensorData:
        msg = decode(self.next(SENSE), expect=SensorData)
        assert isinstance(msg, SensorData) and msg.t == t
        return msg

    def report(self, payload: bytes) -> None:
        self.bus.put(agent_key(self.run, 1, REPORT), payload)

    def rejection(self) -> str:
        event = decode(self.next(EVENTS), expect=RunEvent)
        assert isinstance(event, RunEvent)
        record = json.loads(event.record)
        assert record["kind"] == "rejected" and record["peer"] == 1
        return str(record["reason"])


def _world_data(played: PlayedAgent, steps: int, fuzz: bool) -> list[SensorData]:
    data = [played.sense(0)]

    @LIVE
    @given(category=st.sampled_from(CATEGORIES), choice=st.data())
    def one(category: str, choice: st.DataObject) -> None:
        t = len(data) - 1
        good = encode(report_msg(sender=1, t=t, run=played.run))
        played.report(corrupt(good, category, drawn(choice)))
        reason = played.rejection()
        assert reason.startswith("report: ") and reason_fits(category, reason), reason
        played.report(good)
        data.append(played.sense(t + 1))

    if fuzz:
        one()
    while len(data) < steps:
        played.report(encode(report_msg(sender=1, t=len(data) - 1, run=played.run)))
        data.append(played.sense(len(data)))
    return data


def test_a_live_world_refuses_every_bad_report_and_steps_the_same(
        tmp_path: Path) -> None:
    with Processes() as procs:
        fuzzed_agent = PlayedAgent(procs, tmp_path)
        try:
            fuzzed = _world_data(fuzzed_agent, 0, fuzz=True)
            fuzzed_agent.report(OVERSIZED)  # and one far too large
            assert "exceeds the limit" in fuzzed_agent.rejection()
        finally:
            fuzzed_agent.bus.close()
        clean_agent = PlayedAgent(procs, tmp_path)
        try:
            clean = _world_data(clean_agent, len(fuzzed), fuzz=False)
        finally:
            clean_agent.bus.close()
    assert len(fuzzed) > 100
    for a, b in zip(fuzzed, clean, strict=True):
        assert a.t == b.t
        for name in ("controls", "obs", "det", "nbr_ids"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
