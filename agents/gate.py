"""Holding a timestep's sensor data until the neighbours are done with the one before.

A neighbour's last consensus messages of timestep t (its "done", or states this robot
no longer needed) may still be on the way when the world has published t + 1. The
agent counts a message with the timestep it works on, so where such a message lands
would depend on timing. Each agent publishes its report of t after its last message of
t, on the same link, and the agent process subscribes to its neighbours' reports: so
once every neighbour of t has reported t, all their messages of t are in, and the
sensor data of t + 1 may go to the agent. The wait is bounded (``wait_s``, the
consensus deadline) and skips neighbours that are not there. A report can be lost on
the way as any message can, so the process asks again for one that is late (``held``
says since when it waits).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable


class SenseGate:
    """Sensor data payloads in arrival order, each released when ready."""

    def __init__(self, wait_s: float) -> None:
        self.wait_s = wait_s
        self._pending: deque[tuple[float, int | None, bytes]] = deque()
        self._reported: dict[int, int] = {}  # robot -> newest timestep it reported

    def add(self, t: int | None, payload: bytes, now: float) -> None:
        """Sensor data of timestep ``t`` arrived (None: unreadable, it goes through as
        soon as what came before it has, and the agent rejects it)."""
        self._pending.append((now, t, payload))

    def reported(self, robot: int, t: int) -> None:
        """Robot ``robot`` has reported timestep ``t``."""
        self._reported[robot] = max(t, self._reported.get(robot, -1))

    def pop_ready(self, now: float, neighbours_at: Callable[[int], Iterable[int]],
                  present: set[int]) -> bytes | None:
        """The next payload that may go to the agent, or None: ready once each robot in
        ``present`` that was a neighbour at the timestep before has reported it, or once
        it has waited ``wait_s``."""
        if not self._pending:
            return None
        since, t, payload = self._pending[0]
        if (t is not None and now < since + self.wait_s
                and self.unreported(t - 1, neighbours_at(t - 1), present)):
            return None
        self._pending.popleft()
        return payload

    def unreported(self, t: int, robots: Iterable[int], present: set[int]) -> list[int]:
        """The robots of ``robots`` still in ``present`` that have not reported t."""
        return sorted(k for k in robots if k in present and self._reported.get(k, -1) < t)

    def reported_since(self, t: int, robots: Iterable[int]) -> list[int]:
        """The robots of ``robots`` that have reported timestep ``t`` or a later one."""
        return [k for k in robots if self._reported.get(k, -1) >= t]

    def held(self) -> tuple[int, float] | None:
        """The timestep of the payload that waits first, and since when it waits; None
        when none does (an unreadable payload does not wait)."""
        if not self._pending or self._pending[0][1] is None:
            return None
        since, t, _ = self._pending[0]
        return t, since

    def deadline(self) -> float | None:
        """When the first payload waiting goes through regardless, or None."""
        return self._pending[0][0] + self.wait_s if self._pending else None
