"""The recorder's shell (`cslam record`) fed from a scripted bus: when it stops waiting
for the processes' traffic (no network)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from cslam import record
from cslam.record import RecordProcess
from protocol import encode
from protocol.accounting import Ledger
from protocol.bus import BusEvent, Incoming, Presence
from protocol.keys import STATS, agent_key, parse_key, world_key
from tests.runtime_support import ScriptBus
from tests.test_recorder import world_info

RUN = "r"  # the run of tests.test_recorder.world_info


def stats(role: str, sender: int) -> Incoming:
    ledger = Ledger()
    ledger.sent([0], "report", 10)
    key = world_key(RUN, STATS) if role == "world" else agent_key(RUN, sender, STATS)
    return Incoming(STATS, parse_key(key), encode(ledger.stats(RUN, role, sender)))


def record_script(events: list[BusEvent | float], out: Path) -> tuple[dict, float]:
    """The summary the recorder writes from ``events``, and how long it took (s)."""
    began = time.monotonic()
    RecordProcess(ScriptBus(RUN, events, encode(world_info())), out,
                  lambda info: out).run()  # type: ignore[arg-type]
    return json.loads((out / "summary.json").read_text()), time.monotonic() - began


START = [Presence("world", 0, True), Presence("agent", 1, True), Presence("agent", 2, True)]


def test_an_agent_seen_leaving_just_before_the_world_is_awaited(tmp_path: Path) -> None:
    # Agent 1's token vanished before its stats came (and, here, before the world's
    # token did): its stats still make the summary.
    summary, _ = record_script([*START, Presence("agent", 1, False),
                                Presence("world", 0, False), stats("world", 0),
                                stats("agent", 2), stats("agent", 1)], tmp_path)
    assert set(summary["traffic"]) == {"world", "recorder", "1", "2"}
    assert summary["traffic"]["1"]["0"]["report"]["bytes_sent"] == 10


def test_stats_that_never_come_are_awaited_for_the_grace_only(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(record, "STATS_GRACE_S", 0.6)
    summary, took = record_script([*START, Presence("agent", 1, False),
                                   Presence("world", 0, False), stats("world", 0),
                                   stats("agent", 2)], tmp_path / "a")
    assert set(summary["traffic"]) == {"world", "recorder", "2"}
    assert 0.6 <= took < 3.0
    # An agent that left long before the world (killed) holds nothing up.
    monkeypatch.setattr(record, "STATS_GRACE_S", 1.0)
    summary, took = record_script([*START, Presence("agent", 1, False), 1.1,
                                   stats("agent", 2), Presence("world", 0, False),
                                   stats("world", 0)], tmp_path / "b")
    assert set(summary["traffic"]) == {"world", "recorder", "2"}
    assert 1.1 <= took < 1.8  # not 2.1: the grace ran from agent 1's leave
