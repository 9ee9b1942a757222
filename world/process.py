"""`cslam world`: the world as a process, the thin shell around ``World``.

It owns the scenario and the clock. Per timestep it publishes the ground truth (for the
recorder) and, to each robot's own key, only that robot's sensor data. It answers
queries for each robot's ``AgentConfig`` (late agents fetch it) and for the run's
``WorldInfo``. Before timestep 0 it waits for every robot's agent (and, if asked, a
recorder) to be alive.

Stepping: in lock-step it publishes t + 1 once every live agent that was in step has
reported t, or the step deadline passed (an agent that missed it is not waited for
again until it has caught up); in real time it publishes every ``period / rate``
seconds and slow agents fall behind. After the final timestep it waits for the final
reports, publishes its traffic and rejections, and leaves: its liveliness token
vanishing tells the others that the run is over.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import zenoh

from protocol import WORLD_ID, Report, encode
from protocol.accounting import ANY, Ledger
from protocol.bus import Bus, Incoming, Presence, decode_incoming
from protocol.errors import ProtocolError
from protocol.keys import (
    AGENT,
    CONFIG,
    INFO,
    RECORDER,
    REPORT,
    SENSE,
    STATS,
    TRUTH,
    WORLD,
    agent_key,
    parse_key,
    robot_world_key,
    world_key,
)
from protocol.session import SessionError
from world.simulation import World, WorldStep

log = logging.getLogger("cslam.world")


@dataclass(frozen=True, slots=True)
class Stepping:
    """How the world process advances.

    ``deadline_s`` is the agents' wait for neighbours in one consensus iteration; the
    world waits for a timestep's reports at most ``deadline_s * (iterations + 2)``.
    """

    realtime: bool
    rate: float  # real time only: simulated seconds per wall second
    deadline_s: float
    join_timeout_s: float
    expect_recorder: bool


def _names(robots: set[int] | list[int]) -> str:
    return ", ".join(map(str, sorted(robots)))


class WorldProcess:
    """Runs ``world`` on a bus; ``run(bus)`` returns when the run is over. Building it
    checks every robot's configuration (``ScenarioError``), before any network."""

    bus: Bus  # given to ``run``

    def __init__(self, world: World, stepping: Stepping) -> None:
        self.world, self.stepping = world, stepping
        self.run_id = world.run
        self.ledger = Ledger()
        self.rejections: list[str] = []
        self.alive: set[int] = set()
        self.recorders: set[int] = set()
        self.reported = {k: -1 for k in world.robot_ids}
        self._configs = {k: encode(world.agent_config(k)) for k in world.robot_ids}
        self._info = encode(world.info())
        self.step_deadline_s = stepping.deadline_s * (world.scenario.consensus.iterations + 2)
        self._last_report = 0.0

    def run(self, bus: Bus) -> None:
        """Serve, wait for the agents, step to the end, publish the traffic."""
        self.bus = bus
        self._serve()
        self._await_joiners()
        period = self.world.scenario.sensor.period / self.stepping.rate
        start = time.monotonic()
        while (ws := self.world.step()) is not None:
            if self.stepping.realtime:
                self._pump_until(start + ws.t * period)
            self._publish(ws)
            if not self.stepping.realtime or ws.final:
                self._await_reports(ws.t)
            if not self.alive:
                log.warning("every agent has left; the run ends at timestep %d", ws.t)
                break
        stats = self.ledger.stats(self.run_id, WORLD, WORLD_ID, self.rejections)
        self.bus.put(world_key(self.run_id, STATS), encode(stats))

    # --- set-up -------------------------------------------------------------------------

    def _serve(self) -> None:
        run = self.run_id
        self.bus.answer(robot_world_key(run, "*", CONFIG), self._answer_config)
        self.bus.answer(world_key(run, INFO), self._answer_info)
        self.bus.subscribe(agent_key(run, "*", REPORT), REPORT)
        self.bus.watch(AGENT)
        self.bus.watch(RECORDER)
        self.bus.announce(WORLD, WORLD_ID)

    def _answer_config(self, query: zenoh.Query) -> None:
        key = parse_key(str(query.key_expr))
        payload = self._configs.get(key.robot)
        if payload is None:
            query.reply_err(f"no robot {key.robot} in scenario {self.world.scenario.name!r} "
                            f"(robots: {_names(self.world.robot_ids)})")
            return
        query.reply(robot_world_key(self.run_id, key.robot, CONFIG), payload)
        self.ledger.sent([key.robot], "config", len(payload))

    def _answer_info(self, query: zenoh.Query) -> None:
        query.reply(world_key(self.run_id, INFO), self._info)
        self.ledger.sent([ANY], "world", len(self._info))

    def _await_joiners(self) -> None:
        """Wait until every robot's agent (and a recorder, if expected) is alive."""
        until = time.monotonic() + self.stepping.join_timeout_s
        missing = self._missing()
        log.info("run %s: waiting for %s", self.run_id, missing)
        while missing:
            if time.monotonic() >= until:
                raise SessionError(f"run {self.run_id}: {missing} did not join within "
                                   f"{self.stepping.join_timeout_s:g} s")
            self._pump(until - time.monotonic())
            missing = self._missing()
        log.info("run %s: everyone is here; starting", self.run_id)

    def _missing(self) -> str:
        agents = set(self.world.robot_ids) - self.alive
        parts = [f"the agents of robots {_names(agents)}"] if agents else []
        if self.stepping.expect_recorder and not self.recorders:
            parts.append("a recorder")
        return " and ".join(parts)

    # --- stepping -----------------------------------------------------------------------

    def _publish(self, ws: WorldStep) -> None:
        run = self.run_id
        payload = encode(ws.truth)
        self.bus.put(world_key(run, TRUTH), payload)
        self.ledger.sent([ANY], "truth", len(payload))
        for k, sense in ws.sensor.items():
            payload = encode(sense)
            self.bus.put(robot_world_key(run, k, SENSE), payload)
            self.ledger.sent([k], "sense", len(payload))

    def _await_reports(self, t: int) -> None:
        """Wait for the reports of timestep t, at most the step deadline: from the
        publication in lock-step; in real time (at the end), from the latest report."""
        start = time.monotonic()
        while pending := self._pending(t):
            since = max(start, self._last_report) if self.stepping.realtime else start
            left = since + self.step_deadline_s - time.monotonic()
            if left <= 0:
                log.warning("timestep %d: no report from robots %s within %.1f s; going on",
                            t, _names(pending), self.step_deadline_s)
                return
            self._pump(left)

    def _pending(self, t: int) -> list[int]:
        """The live agents still to report t: in lock-step those that were in step
        (had reported t - 1), in real time all."""
        low = -1 if self.stepping.realtime else t - 1
        return [k for k in sorted(self.alive) if low <= self.reported[k] < t]

    def _pump_until(self, when: float) -> None:
        while (left := when - time.monotonic()) > 0:
            self._pump(left)

    def _pump(self, timeout_s: float) -> None:
        """Handle the next event, waiting at most ``timeout_s``."""
        ev = self.bus.next(max(timeout_s, 0.0))
        if isinstance(ev, Presence):
            known = self.recorders if ev.role == RECORDER else self.alive
            if ev.role == AGENT and ev.ident not in self.reported:
                log.warning("an agent of unknown robot %d is alive; ignored", ev.ident)
                return
            (known.add if ev.alive else known.discard)(ev.ident)
            log.info("%s %d %s", ev.role, ev.ident, "joined" if ev.alive else "left")
        elif isinstance(ev, Incoming):
            self._on_report(ev)

    def _on_report(self, ev: Incoming) -> None:
        sender = ev.key.robot
        self.ledger.received(sender, "report", len(ev.payload))
        try:
            rep: Report = decode_incoming(ev, Report, self.run_id)
            if sender not in self.reported:
                raise ProtocolError(f"robot {sender} is not in the world")
        except ProtocolError as err:
            log.warning("rejected a report from %s: %s", sender, err)
            self.rejections.append(f"{sender}: {err}")
            return
        self.reported[sender] = max(self.reported[sender], rep.t)
        self._last_report = time.monotonic()


def serve(world: World, stepping: Stepping, config: zenoh.Config) -> None:
    """Run ``world`` as the world process of its run until the run is over."""
    process = WorldProcess(world, stepping)
    with Bus.open(config, world.run) as bus:
        process.run(bus)
