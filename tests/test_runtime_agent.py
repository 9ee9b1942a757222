"""A real `cslam agent` process against a world played by the test over Zenoh: what it
subscribes to, and what it does with messages it must refuse."""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest
import zenoh

from cslam.launcher import free_port
from protocol import ConsensusDone, Report, decode, encode
from protocol.bus import Bus, Incoming, Presence
from protocol.keys import AGENT, CONFIG, CONSENSUS, REPORT, SENSE, WORLD, agent_key, robot_world_key
from protocol.session import build_config
from tests.factories import agent_config, consensus_msg, random_particles, sensor_data
from tests.runtime_support import Processes, new_run_id, wait_until


class FakeWorld:
    """The test as the world of a run with robot 1 only: it serves robot 1's
    configuration, sends its sensor data and reads its reports."""

    def __init__(self, run: str, procs: Processes, deadline_s: float) -> None:
        self.run, port = run, free_port()
        self.bus = Bus.open(build_config([], [f"tcp/127.0.0.1:{port}"]), run)
        config = encode(agent_config(run=run, robot=1, iterations=2))
        self.bus.answer(robot_world_key(run, "*", CONFIG),
                        lambda q: q.reply(robot_world_key(run, 1, CONFIG), config))
        self.bus.subscribe(agent_key(run, 1, REPORT), REPORT)
        self.bus.watch(AGENT)
        self.bus.announce(WORLD, 0)
        self.agent = procs.start("agent", "--id=1", f"--run={run}", f"--deadline={deadline_s}",
                                 f"--connect=tcp/127.0.0.1:{port}",
                                 "--listen=tcp/127.0.0.1:0", "--log-level=warning", run=run)
        ev = self.bus.next(30.0)
        assert isinstance(ev, Presence) and (ev.role, ev.ident, ev.alive) == (AGENT, 1, True)
        self._publishers: dict[int, zenoh.Publisher] = {}

    def send(self, t: int, nbrs: tuple[int, ...]) -> None:
        """Send robot 1's data of timestep t."""
        self.bus.put(robot_world_key(self.run, 1, SENSE),
                     encode(sensor_data(robot=1, t=t, nbrs=nbrs, run=self.run)))

    def report(self, t: int) -> Report:
        """Robot 1's report of timestep t (earlier ones are skipped)."""
        while True:
            ev = self.bus.next(30.0)
            assert ev is not None, f"no report of timestep {t}"
            if isinstance(ev, Incoming):
                rep = decode(ev.payload, expect=Report)
                assert isinstance(rep, Report)
                if rep.t == t:
                    return rep

    def step(self, t: int, nbrs: tuple[int, ...]) -> Report:
        """Send robot 1's data of timestep t; return its report of t."""
        self.send(t, nbrs)
        return self.report(t)

    def publisher(self, robot: int) -> zenoh.Publisher:
        """A publisher on robot ``robot``'s consensus key."""
        if robot not in self._publishers:
            self._publishers[robot] = self.bus.session.declare_publisher(
                agent_key(self.run, robot, CONSENSUS))
        return self._publishers[robot]

    def heard_by_agent(self, robot: int) -> bool:
        """Whether anyone (the agent) subscribes to robot ``robot``'s consensus key."""
        return self.publisher(robot).matching_status.matching


@pytest.fixture
def world(request: pytest.FixtureRequest) -> Iterator[FakeWorld]:
    deadline_s = 4.0 if "asked_for_again" in request.node.name else 0.2
    with Processes() as procs:
        fake = FakeWorld(new_run_id(), procs, deadline_s)
        try:
            yield fake
        finally:
            for pub in fake._publishers.values():
                pub.undeclare()
            fake.bus.close()


def _subscribed(world: FakeWorld, expected: dict[int, bool]) -> None:
    wait_until(lambda: all(world.heard_by_agent(k) == v for k, v in expected.items()), 10,
               f"subscriptions {expected}")


def test_agent_subscribes_to_its_current_neighbours_only(world: FakeWorld) -> None:
    assert world.step(0, ()).iterations == 0
    _subscribed(world, {2: False, 3: False})
    assert world.step(1, (2,)).nbr_ids.tolist() == [2]
    _subscribed(world, {2: True, 3: False})
    world.step(2, (3,))  # robot 2's messages of 1 may still come: kept one timestep
    _subscribed(world, {2: True, 3: True})
    world.step(3, ())
    _subscribed(world, {2: False, 3: True})
    world.step(4, ())
    _subscribed(world, {2: False, 3: False})
    world.publisher(2).put(b"not for robot 1")  # on a non-neighbour's key: never arrives
    assert world.step(5, ()).rejected == 0


def test_bad_messages_are_refused_with_the_sender_and_reason_and_it_carries_on(
        world: FakeWorld) -> None:
    world.step(0, ())
    world.send(1, (2,))
    _subscribed(world, {2: True})
    world.publisher(2).put(b"\x93garbage")
    forged = consensus_msg(random_particles(5, 3), sender=5, t=1, run=world.run)
    world.publisher(2).put(encode(forged))  # signed 5, on robot 2's key
    rep = world.report(1)
    assert rep.rejected == 2
    assert rep.rejections[0].startswith("2: not a msgpack message")
    assert rep.rejections[1] == "2: sender id 5 does not match its key (2)"
    assert world.step(2, ()).rejected == 0  # and it goes on


def test_a_message_lost_on_the_way_is_asked_for_again(world: FakeWorld) -> None:
    """Robot 2 is there but its first message never reached robot 1 (it answers the
    first query with nothing): robot 1 asks again when its consensus stalls."""
    queries: list[float] = []
    run = world.run
    replies = [encode(consensus_msg(random_particles(25, 3), sender=2, t=1, run=run)),
               encode(ConsensusDone(run=run, sender=2, t=1, iteration=1))]

    def answer(query: zenoh.Query) -> None:
        queries.append(time.monotonic())
        for payload in replies if len(queries) > 1 else []:
            query.reply(agent_key(run, 2, CONSENSUS), payload)

    world.bus.answer(agent_key(run, 2, CONSENSUS), answer)
    world.bus.announce(AGENT, 2)
    world.step(0, ())
    started = time.monotonic()
    rep = world.step(1, (2,))
    assert len(queries) == 2
    assert 0.5 < queries[1] - queries[0] < 2.0  # retry_s = min(1, deadline / 4)
    assert (rep.iterations, rep.msgs_recv) == (2, 2)
    assert time.monotonic() - started < 3.0  # well before the 4 s deadline
