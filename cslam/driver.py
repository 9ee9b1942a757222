"""The one-process driver: agents in one process, their bytes routed as the network
would route them.

A consensus message published by robot k reaches robot j only if j currently
subscribes to k's consensus key, i.e. k is among j's neighbours in j's latest sensor
data (the neighbour-only rule). Messages are delivered in publication order. When no
message is in flight and an agent still waits, nothing more can come: it gets its
``Deadline`` at once, as it would from the network after the deadline.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable

from agents.agent import CONSENSUS, REPORT, SENSE, Agent, Deadline, Event, Phase, Received
from protocol import AgentConfig, Report, SensorData, decode, encode


class LocalNetwork:
    """Agents wired through in-memory queues."""

    def __init__(self, configs: list[AgentConfig],
                 clock: Callable[[], float] = time.perf_counter) -> None:
        self.agents = {c.robot: Agent(c, deadline_s=float("inf"), clock=clock)
                       for c in configs}
        self._clock = clock
        self._subscriptions: dict[int, set[int]] = {k: set() for k in self.agents}
        self._queue: deque[tuple[int, Event]] = deque()
        self.routed_bytes = 0

    def step(self, sensor: dict[int, SensorData]) -> list[Report]:
        """Run one timestep for every agent given its sensor data; return the reports in
        robot order."""
        reports: dict[int, Report] = {}
        for k, msg in sensor.items():
            self._subscriptions[k] = set(msg.nbr_ids.tolist())
            self._queue.append((k, Received(SENSE, 0, encode(msg))))
        while True:
            while self._queue:
                robot, event = self._queue.popleft()
                self._deliver(robot, event, reports)
            waiting = [k for k, a in self.agents.items() if a.phase is Phase.ITERATING]
            if not waiting:
                break
            for k in waiting:
                self._queue.append((k, Deadline()))
        return [reports[k] for k in sorted(reports)]

    def _deliver(self, robot: int, event: Event, reports: dict[int, Report]) -> None:
        for send in self.agents[robot].handle(event, self._clock()):
            if send.channel == REPORT:
                rep = decode(send.payload, expect=Report)
                assert isinstance(rep, Report)
                reports[rep.sender] = rep
            elif send.channel == CONSENSUS:
                for j in sorted(self.agents):
                    if j != robot and robot in self._subscriptions[j]:
                        self.routed_bytes += len(send.payload)
                        self._queue.append((j, Received(CONSENSUS, robot, send.payload)))
