"""`cslam world`: the world as a process, the thin shell around ``World``.

It owns the scenario and the clock. Per timestep it publishes, to each robot's own key,
only that robot's sensor data, then the ground truth (for the recorder); each timestep
is computed and encoded while the agents work on the one before, so that publishing it
is only the puts. It answers
queries for each robot's ``AgentConfig`` (late agents fetch it), for the run's
``WorldInfo`` and for the ground truth published so far (a recorder started again).
Before timestep 0 it waits for every robot's agent (and, if asked, a recorder) to be
alive.

Link drops: ``Control`` requests (`cslam drop`, `cslam restore`) come as queries on the
control keys; each is validated, applied to the link strengths from the first timestep
not yet computed on (the world computes each timestep while the agents work on the one
before), and answered (with what was done, from which timestep, or why not). Drops of
the scenario file and live ones alike are published on ``world/events`` as ``drop``
and ``restore`` events at the timestep they begin and end; so is every message the
world rejects (a ``rejected`` event, counted, with its sender and reason), as it
happens.

Stepping: in lock-step it publishes t + 1 once every live agent that was in step has
reported t, or the step deadline passed (an agent that missed it is not waited for
again until it has caught up); in real time it publishes every ``period / rate``
seconds and slow agents fall behind. After the final timestep it waits for the final
reports, publishes its traffic, and leaves: its liveliness token vanishing tells the
others that the run is over.
"""

from __future__ import annotations

import contextlib
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from protocol import WORLD_ID, Report, encode
from protocol.accounting import ANY, Ledger
from protocol.bus import (
    FROM,
    STOP_POLL_S,
    Bus,
    History,
    Incoming,
    Presence,
    RejectionLog,
    Request,
    decode_incoming,
    retry_after,
    signals_as_flag,
)
from protocol.errors import ProtocolError
from protocol.keys import (
    AGENT,
    CONFIG,
    CONTROL,
    EVENTS,
    INFO,
    RECORDER,
    REPORT,
    SENSE,
    STATS,
    TRUTH,
    WORLD,
    agent_key,
    control_key,
    parse_key,
    robot_world_key,
    world_key,
)
from protocol.messages import Control, RunEvent
from protocol.session import SessionError
from world.radio import Cut, drop_changes, link_key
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


def _link_name(cut: Cut) -> str:
    """``link 1-2`` for a pair of robots, ``robot 3`` for all of one robot's links."""
    return f"robot {cut[0]}" if len(cut) == 1 else f"link {cut[0]}-{cut[1]}"


def _done(msg: Control) -> str:
    """What a control message does, for the reply: ``link 1-2 cut for 20 s``."""
    what = _link_name(link_key(msg.robots.tolist()))
    if msg.action == "restore":
        return f"{what} restored"
    cut = "isolated" if len(msg.robots) == 1 else "cut"
    return f"{what} {cut} " + (f"for {msg.duration:g} s" if msg.duration else "until restored")


@dataclass(frozen=True, slots=True)
class Outgoing:
    """A timestep as it is published: encoded when it is computed (while the agents
    work on the one before), so that publishing it is only the puts."""

    step: WorldStep
    truth: bytes
    senses: dict[int, bytes]


class WorldProcess:
    """Runs ``world`` on a bus; ``run(bus)`` returns when the run is over. Building it
    checks every robot's configuration (``ScenarioError``), before any network."""

    bus: Bus  # given to ``run``

    def __init__(self, world: World, stepping: Stepping) -> None:
        self.world, self.stepping = world, stepping
        self.run_id = world.run
        self.ledger = Ledger()
        self.rejected = 0
        self._log_rejected = RejectionLog(log)
        self.alive: set[int] = set()
        self.recorders: set[int] = set()
        self.reported = {k: -1 for k in world.robot_ids}
        self._configs = {k: encode(world.agent_config(k)) for k in world.robot_ids}
        self._info = encode(world.info())
        self.truths = History()  # for a recorder that missed them
        self.step_deadline_s = stepping.deadline_s * (world.scenario.consensus.iterations + 2)
        # A report can be lost on the way (``protocol.bus``): a robot still pending this
        # long is asked again for its reports (``History``), as agents ask each other.
        self.retry_s = retry_after(stepping.deadline_s)
        self._last_report = 0.0
        self._cut: frozenset[Cut] = frozenset()  # drops in force at the latest timestep
        self._clock: tuple[int, float] | None = None  # latest timestep published, its time
        self._next_t = 0  # the next timestep to compute
        self._over = False  # the final timestep is computed
        self._stopped: Callable[[], bool] = lambda: False  # SIGINT or SIGTERM came

    def run(self, bus: Bus) -> None:
        """Serve, wait for the agents, step to the end, publish the traffic. SIGINT and
        SIGTERM stop it between two events (``KeyboardInterrupt``), traffic published."""
        self.bus = bus
        with signals_as_flag() as self._stopped:
            try:
                self._serve()
                self._await_joiners()
                self._step_to_the_end()
            finally:
                if self.rejected:
                    log.warning("run %s: rejected %d messages", self.run_id, self.rejected)
                stats = self.ledger.stats(self.run_id, WORLD, WORLD_ID)
                with contextlib.suppress(SessionError):
                    self.bus.put(world_key(self.run_id, STATS), encode(stats))

    def _step_to_the_end(self) -> None:
        """Publish every timestep. The world does not depend on the agents, so each
        timestep is computed while they work on the one before: off the critical path
        of a lock-step run."""
        period = self.world.scenario.sensor.period / self.stepping.rate
        start = time.monotonic()
        out = self._compute()
        while out is not None:
            ws = out.step
            if self.stepping.realtime:
                self._pump_until(start + ws.t * period)
            self._publish(out)
            ahead = None if ws.final else self._compute()
            if not self.stepping.realtime or ws.final:
                self._await_reports(ws.t)
            if not self.alive:
                log.warning("every agent has left; the run ends at timestep %d", ws.t)
                break
            out = ahead

    def _compute(self) -> Outgoing | None:
        """The next timestep, encoded; a drop asked for from now on applies to the one
        after."""
        ws = self.world.step()
        if ws is None:
            return None
        self._next_t, self._over = ws.t + 1, ws.final
        return Outgoing(ws, encode(ws.truth),
                        {k: encode(sense) for k, sense in ws.sensor.items()})

    # --- set-up -------------------------------------------------------------------------

    def _serve(self) -> None:
        run = self.run_id
        self.bus.answer(robot_world_key(run, "*", CONFIG), self._answer_config)
        self.bus.answer(world_key(run, INFO), self._answer_info)
        self.bus.answer(world_key(run, TRUTH), self._answer_truths)
        self.bus.subscribe(agent_key(run, "*", REPORT), REPORT)
        self.bus.take_requests(control_key(run, "*"), CONTROL)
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

    def _answer_truths(self, query: zenoh.Query) -> None:
        for payload in self.truths.answer(query, world_key(self.run_id, TRUTH)):
            self.ledger.replayed(ANY, "truth", len(payload))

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

    def _publish(self, out: Outgoing) -> None:
        run, ws = self.run_id, out.step
        self._clock = (ws.t, ws.time)
        for kind, cut in drop_changes(self._cut, ws.cut):  # the cause before the effects
            log.info("timestep %d: %s %s", ws.t, kind, _link_name(cut))
            self._event(kind, robots=list(cut))
        self._cut = ws.cut
        for k, payload in out.senses.items():  # the agents wait for these, first
            self.bus.put(robot_world_key(run, k, SENSE), payload)
            self.ledger.sent([k], "sense", len(payload))
        self.bus.put(world_key(run, TRUTH), out.truth)
        self.truths.add(ws.t, out.truth)
        self.ledger.sent([ANY], "truth", len(out.truth))

    def _await_reports(self, t: int) -> None:
        """Wait for the reports of timestep t, at most the step deadline: from the
        publication in lock-step; in real time (at the end), from the latest report."""
        start = asked = time.monotonic()
        while pending := self._pending(t):
            now = time.monotonic()
            since = max(start, self._last_report) if self.stepping.realtime else start
            left = since + self.step_deadline_s - now
            if left <= 0:
                log.warning("timestep %d: no report from robots %s within %.1f s; going on",
                            t, _names(pending), self.step_deadline_s)
                return
            if now >= asked + self.retry_s:
                asked = now
                for k in pending:
                    log.info("timestep %d: no report from robot %d for %.1f s; asking again",
                             t, k, self.retry_s)
                    self.bus.query(agent_key(self.run_id, k, REPORT), REPORT, {FROM: str(t)})
            self._pump(min(left, asked + self.retry_s - now))

    def _pending(self, t: int) -> list[int]:
        """The live agents still to report t: in lock-step those that were in step
        (had reported t - 1), in real time all."""
        low = -1 if self.stepping.realtime else t - 1
        return [k for k in sorted(self.alive) if low <= self.reported[k] < t]

    def _pump_until(self, when: float) -> None:
        while (left := when - time.monotonic()) > 0:
            self._pump(left)

    def _pump(self, timeout_s: float) -> None:
        """Handle the next event, waiting at most ``timeout_s``; raise
        ``KeyboardInterrupt`` once asked to stop."""
        if self._stopped():
            raise KeyboardInterrupt
        ev = self.bus.next(min(max(timeout_s, 0.0), STOP_POLL_S))
        if isinstance(ev, Presence):
            known = self.recorders if ev.role == RECORDER else self.alive
            if ev.role == AGENT and ev.ident not in self.reported:
                log.warning("an agent of unknown robot %d is alive; ignored", ev.ident)
                return
            (known.add if ev.alive else known.discard)(ev.ident)
            log.info("%s %d %s", ev.role, ev.ident, "joined" if ev.alive else "left")
        elif isinstance(ev, Incoming):
            self._on_report(ev)
        elif isinstance(ev, Request):
            self._on_control(ev)

    def _on_report(self, ev: Incoming) -> None:
        sender = ev.key.robot
        self.ledger.received(sender, REPORT, len(ev.payload))
        try:
            rep: Report = decode_incoming(ev, Report, self.run_id)
            if sender not in self.reported:
                raise ProtocolError(f"robot {sender} is not in the world")
        except ProtocolError as err:
            self._reject(sender, REPORT, err)
            return
        self.reported[sender] = max(self.reported[sender], rep.t)
        self._last_report = time.monotonic()

    # --- link drops and events ----------------------------------------------------------

    def _on_control(self, req: Request) -> None:
        """Apply a drop or restore from the next timestep computed on, and answer it."""
        sender = req.key.robot
        self.ledger.received(sender, CONTROL, len(req.payload))
        try:
            msg: Control = decode_incoming(req, Control, self.run_id)
            robots = msg.robots.tolist()
            if self._over:
                req.refuse(f"run {self.run_id} is ending (its final timestep is computed)")
                return
            drop = msg.action == "drop"
            found = self.world.set_drop(robots[0], robots[1] if len(robots) == 2 else None,
                                        drop, msg.duration or None)
        except (ProtocolError, ValueError) as err:
            self._reject(sender, CONTROL, err)
            req.refuse(f"rejected: {err}")
            return
        if not found:
            req.refuse(f"no live drop of {_link_name(link_key(robots))} to restore")
            return
        log.info("%s from timestep %d (asked by %d)", _done(msg), self._next_t, sender)
        req.reply(f"{_done(msg)}, from timestep {self._next_t}")

    def _reject(self, sender: int, kind: str, err: Exception) -> None:
        """Count and log a message refused, and publish it as a ``rejected`` event."""
        self._log_rejected("rejected a %s from %s: %s", kind, sender, err)
        self.rejected += 1
        self._event("rejected", role=WORLD, robot=WORLD_ID, peer=sender,
                    reason=f"{kind}: {err}")

    def _event(self, kind: str, **fields: Any) -> None:
        """Publish an event at the latest timestep published (none before the first)."""
        t, when = self._clock if self._clock is not None else (None, None)
        record = json.dumps({"time": when, "timestep": t, "kind": kind, **fields})
        payload = encode(RunEvent(run=self.run_id, sender=WORLD_ID, record=record))
        self.bus.put(world_key(self.run_id, EVENTS), payload)
        self.ledger.sent([ANY], RunEvent.KIND, len(payload))


def serve(world: World, stepping: Stepping, config: zenoh.Config) -> None:
    """Run ``world`` as the world process of its run until the run is over."""
    process = WorldProcess(world, stepping)
    with Bus.open(config, world.run) as bus:
        process.run(bus)
