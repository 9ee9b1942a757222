"""A real `cslam agent` process against a world played by the test over Zenoh: what it
subscribes to, and what it does with messages it must refuse."""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest
import zenoh

from protocol import ConsensusDone, encode
from protocol.keys import AGENT, CONSENSUS, agent_key
from tests.factories import consensus_msg, random_particles
from tests.live_support import FakeWorld
from tests.runtime_support import Processes, new_run_id, wait_until


@pytest.fixture
def world(request: pytest.FixtureRequest) -> Iterator[FakeWorld]:
    deadline_s = 4.0 if "asked_for_again" in request.node.name else 0.2
    with Processes() as procs:
        fake = FakeWorld(new_run_id(), procs, deadline_s)
        try:
            yield fake
        finally:
            fake.close()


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
