"""Byte accounting: payload sizes put on and taken off the wire, per peer and message kind.

Sizes are those of the payloads the application hands to Zenoh or gets from it (the
Zenoh wheel keeps no transport statistics), so one message published to two
neighbours counts twice as sent, once per intended receiver.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable
from typing import Any

import numpy as np

from protocol.messages import ProcessStats

ANY = -1  # peer of a payload meant for whoever subscribes (reports, truth, world info)
COLUMNS = ("bytes_sent", "msgs_sent", "bytes_replayed", "msgs_replayed", "bytes_recv",
           "msgs_recv", "bytes_dropped", "msgs_dropped")
_SENT, _REPLAYED, _RECV, _DROPPED = 0, 2, 4, 6


class Ledger:
    """Counters of one process, per (peer, kind); safe to share between threads (query
    replies are counted on Zenoh's threads)."""

    def __init__(self) -> None:
        self._rows: dict[tuple[int, str], list[int]] = {}
        self._lock = threading.Lock()

    def _add(self, peer: int, kind: str, column: int, size: int) -> None:
        with self._lock:
            row = self._rows.setdefault((peer, kind), [0] * len(COLUMNS))
            row[column] += size
            row[column + 1] += 1

    def sent(self, peers: Iterable[int], kind: str, size: int) -> None:
        """One payload of ``size`` bytes put on the wire for each of ``peers``."""
        for peer in peers:
            self._add(peer, kind, _SENT, size)

    def replayed(self, peer: int, kind: str, size: int) -> None:
        """One payload sent again, as the reply to a query of ``peer``."""
        self._add(peer, kind, _REPLAYED, size)

    def received(self, peer: int, kind: str, size: int) -> None:
        """One payload taken off the wire and used (or rejected) by this process."""
        self._add(peer, kind, _RECV, size)

    def dropped(self, peer: int, kind: str, size: int) -> None:
        """One payload taken off the wire that was not for this process."""
        self._add(peer, kind, _DROPPED, size)

    def stats(self, run: str, role: str, sender: int,
              rejections: Iterable[str] = ()) -> ProcessStats:
        """The counters as a message, rows sorted by peer and kind."""
        with self._lock:
            rows = sorted((key, list(row)) for key, row in self._rows.items())
        return ProcessStats(
            run=run, role=role, sender=sender,
            peers=np.array([p for (p, _), _ in rows], dtype=np.int32),
            counts=np.array([row for _, row in rows], dtype=np.int64).reshape(-1, len(COLUMNS)),
            kinds=tuple(k for (_, k), _ in rows), rejections=tuple(rejections))


def traffic_table(stats: ProcessStats) -> dict[str, dict[str, dict[str, int]]]:
    """``{peer: {kind: {column: count}}}`` of a stats message (peer ``*`` for ANY)."""
    table: dict[str, dict[str, dict[str, Any]]] = {}
    for peer, kind, row in zip(stats.peers.tolist(), stats.kinds, stats.counts.tolist(),
                               strict=True):
        name = "*" if peer == ANY else str(peer)
        table.setdefault(name, {})[kind] = dict(zip(COLUMNS, row, strict=True))
    return table
