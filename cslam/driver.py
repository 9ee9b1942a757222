"""The one-process driver: agents in one process, their bytes routed as the network
would route them.

A consensus message published by robot k is offered to every other robot that may take
it (as the network brings it only to the robots subscribed to k's key, those that have
k as a neighbour); each robot's ``Inbox`` delivers it under the same rules as in the
agent process (only from a neighbour of that timestep, in step with the receiver's
progress). Messages are offered in publication order. When no message is in flight
and an agent still waits, nothing more can come: it gets its ``Deadline`` at once, as
it would from the network after the deadline.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable

from agents.agent import CONSENSUS, REPORT, SENSE, Agent, Deadline, Event, Phase, Received
from agents.inbox import Envelope, Inbox
from protocol import AgentConfig, Report, SensorData, decode, encode


class LocalNetwork:
    """Agents wired through in-memory queues."""

    def __init__(self, configs: list[AgentConfig],
                 clock: Callable[[], float] = time.perf_counter) -> None:
        self.agents = {c.robot: Agent(c, deadline_s=float("inf"), clock=clock)
                       for c in configs}
        self._clock = clock
        self._robots = sorted(self.agents)
        self._inboxes = {k: Inbox() for k in self.agents}
        self._queue: deque[tuple[int, Event | Envelope]] = deque()
        self.routed_bytes = 0

    def step(self, sensor: dict[int, SensorData]) -> list[Report]:
        """Run one timestep for every agent given its sensor data; return the reports in
        robot order."""
        reports: dict[int, Report] = {}
        for k, msg in sensor.items():
            self._inboxes[k].on_sense(msg.t, msg.nbr_ids.tolist())
            self._queue.append((k, Received(SENSE, 0, encode(msg))))
        while True:
            while self._queue:
                robot, item = self._queue.popleft()
                if isinstance(item, Envelope):
                    self._inboxes[robot].offer(item)
                else:
                    self._deliver(robot, item, reports)
                self._drain(robot, reports)
            waiting = [k for k, a in self.agents.items() if a.phase is Phase.ITERATING]
            if not waiting:
                break
            for k in waiting:
                self._queue.append((k, Deadline()))
        return [reports[k] for k in sorted(reports)]

    def _drain(self, robot: int, reports: dict[int, Report]) -> None:
        """Deliver what the robot's inbox lets through now."""
        inbox, agent = self._inboxes[robot], self.agents[robot]
        while (env := inbox.pop_ready(agent)) is not None:
            self.routed_bytes += len(env.payload)
            self._deliver(robot, Received(CONSENSUS, env.sender, env.payload), reports)

    def _deliver(self, robot: int, event: Event, reports: dict[int, Report]) -> None:
        for send in self.agents[robot].handle(event, self._clock()):
            if send.channel == REPORT:
                rep = decode(send.payload, expect=Report)
                assert isinstance(rep, Report)
                reports[rep.sender] = rep
            elif send.channel == CONSENSUS:
                env = Envelope.of(robot, send.payload)
                # Not to the robots whose inbox would only drop it: offering every message
                # to every robot made a timestep's routing quadratic in the team's size.
                for j in self._robots:
                    if j != robot and not self._inboxes[j].refuses(robot, env.t):
                        self._queue.append((j, env))
