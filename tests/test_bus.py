"""The callbacks a Bus gives Zenoh, run on Zenoh's own threads (real sessions on
127.0.0.1)."""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator

import pytest
import zenoh

from cslam.launcher import free_port
from protocol.bus import _direct
from protocol.session import build_config, open_session


@pytest.fixture
def two_sessions() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sender = open_session(build_config([], [endpoint]))
    try:
        receiver = open_session(build_config([endpoint], []))
        try:
            yield sender, receiver
        finally:
            receiver.close()
    finally:
        sender.close()


def test_callbacks_on_one_zenoh_thread_share_one_python_thread_state(
        two_sessions: tuple[zenoh.Session, zenoh.Session]) -> None:
    """The binding would make a thread state for every callback and delete it after; a
    thread-local value set in one callback must still be there in the next one on the
    same thread."""
    sender, receiver = two_sessions
    local = threading.local()
    seen: queue.SimpleQueue[tuple[int, int]] = queue.SimpleQueue()

    def on_sample(_: zenoh.Sample) -> None:
        local.calls = getattr(local, "calls", 0) + 1
        seen.put((threading.get_native_id(), local.calls))

    sub = receiver.declare_subscriber("cslam/test/bus", _direct(on_sample))
    pub = sender.declare_publisher("cslam/test/bus",
                                   congestion_control=zenoh.CongestionControl.BLOCK)
    got: list[tuple[int, int]] = []
    for attempt in range(200):  # until the subscription has reached the sender
        pub.put(b"x")
        try:
            got.append(seen.get(timeout=0.05))
            break
        except queue.Empty:
            assert attempt < 199, "no sample came through"
    for _ in range(40):
        pub.put(b"x")
    got += [seen.get(timeout=10) for _ in range(40)]
    sub.undeclare()

    assert threading.get_native_id() not in {tid for tid, _ in got}  # Zenoh's threads
    per_thread: dict[int, list[int]] = {}
    for tid, calls in got:
        per_thread.setdefault(tid, []).append(calls)
    # Zenoh has at most 16 receive threads, so some thread took several of 41 samples.
    assert max(len(c) for c in per_thread.values()) > 1
    for calls in per_thread.values():
        assert calls == list(range(1, len(calls) + 1))
