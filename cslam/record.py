"""`cslam record`: the recorder as a process, the thin shell around ``Recorder``.

It subscribes to the ground truth, every agent's reports and every process's traffic,
fetches the run's ``WorldInfo`` when the world appears, and writes the results folder.
Processes joining and leaving go to events.jsonl (``process_join``/``process_leave``),
as do the world's events (link drops and restores, messages it rejected).
For live views (`cslam dashboard`) it publishes what it writes: every line of
events.jsonl on ``recorder/events`` as it is written, and the evaluated errors and
coverage of the metrics rows on ``recorder/metrics``, every ``METRICS_EVERY_S``.
Ctrl-C and SIGTERM stop it between two messages, never in the middle of a row.
When the world appears it asks the world and the agents for the ground truth and the
reports they published before (``History``): a recorder started again with
``--resume`` on the same folder fills in the rows it missed, and writes none twice.
It stops when the world's token vanishes (the world leaves after the final
timestep's reports, or died), once the world and every agent that was still there
have sent their traffic; then it writes the summary. A process's traffic is awaited
for at most ``STATS_GRACE_S`` after its token vanished (or, for an agent still there,
the world's): a token may vanish before the last message of its process arrives, so
an agent seen leaving shortly before the world is awaited too.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from cslam.recorder import Recorder, Row
from protocol import GroundTruth, ProcessStats, ProtocolError, Report, WorldInfo, decode, encode
from protocol.accounting import ANY, Ledger
from protocol.bus import (
    FROM,
    Bus,
    Incoming,
    Presence,
    RejectionLog,
    decode_incoming,
    signals_as_flag,
)
from protocol.keys import (
    AGENT,
    EVENTS,
    INFO,
    METRICS,
    RECORDER,
    REPORT,
    STATS,
    TRUTH,
    WORLD,
    agent_key,
    recorder_key,
    world_key,
)
from protocol.messages import Metrics, RunEvent
from protocol.session import SessionError

log = logging.getLogger("cslam.record")

_REPLAY = {TRUTH: f"{TRUTH}-replay", REPORT: f"{REPORT}-replay"}  # query reply channels
_LIVE = {replay: live for live, replay in _REPLAY.items()}
STATS_GRACE_S = 3.0
METRICS_EVERY_S = 0.25  # how often the rows written are published, at most


class RecordProcess:
    """Records the run of ``bus`` into ``out`` (or, if None, the folder ``name_out``
    gives for the run's WorldInfo); ``run()`` returns the summary."""

    def __init__(self, bus: Bus, out: Path | None, name_out: Callable[[WorldInfo], Path],
                 join_timeout_s: float = 60.0,
                 on_progress: Callable[[int, int], None] | None = None,
                 resume: bool = False) -> None:
        self.bus, self.run_id = bus, bus.run
        self._out, self._name_out = out, name_out
        self._resume = resume
        self._join_timeout_s = join_timeout_s
        self._on_progress = on_progress
        self.ledger = Ledger()
        self._log_rejected = RejectionLog(log)
        self.recorder: Recorder | None = None
        self.out_dir: Path | None = None
        self._early: list[Callable[[Recorder], None]] = []  # calls until the world info
        self._agents: set[int] = set()  # alive now
        self._stats_in: set[tuple[str, int]] = set()  # (role, sender) whose stats came
        self._due: dict[tuple[str, int], float] = {}  # (role, sender) -> stats awaited until
        self._world_seen = False
        self._world_gone_at: float | None = None
        self._latest_truth = -1
        self._ended = False  # the latest truth is the run's final timestep
        self._final_rows: set[int] = set()  # agents there as the world left: final row awaited
        self._started: float | None = None
        self._steps = 0
        self._newest = -1
        self._rows: list[Row] = []  # written since the last Metrics published
        self._taken: dict[tuple[int, int], bool] = {}  # (robot, t) -> came replayed
        self._rows_due = 0.0  # when they may be published

    def run(self) -> dict[str, Any] | None:
        """Record until the world has left; return the summary (None if nothing could
        be recorded: no world info and no ``out``)."""
        run = self.run_id
        for key, channel in ((world_key(run, TRUTH), TRUTH),
                             (agent_key(run, "*", REPORT), REPORT),
                             (world_key(run, STATS), STATS), (agent_key(run, "*", STATS), STATS),
                             (world_key(run, EVENTS), EVENTS)):
            self.bus.subscribe(key, channel)
        self.bus.watch(WORLD)
        self.bus.watch(AGENT)
        self.bus.announce(RECORDER, 0)
        join_by = time.monotonic() + self._join_timeout_s
        with signals_as_flag() as stopped:
            try:
                while not self._finished() and not stopped():
                    if not self._world_seen and time.monotonic() >= join_by:
                        raise SessionError(f"no world of run {run!r} within "
                                           f"{self._join_timeout_s:g} s")
                    ev = self.bus.next(0.2)
                    if isinstance(ev, Presence):
                        self._on_presence(ev)
                    elif isinstance(ev, Incoming):
                        self._on_incoming(ev)
                    if time.monotonic() >= self._rows_due:
                        self._publish_rows()
            finally:
                self._publish_rows()  # (it never raises: recording comes first)
                summary = self._close()
            if stopped():
                raise KeyboardInterrupt  # after the summary is written
        return summary

    def _finished(self) -> bool:
        if self._world_gone_at is None:
            return False
        now = time.monotonic()
        return all(self._complete(*key) or now > due for key, due in self._due.items())

    def _complete(self, role: str, sender: int) -> bool:
        """Whether a process's stats came (and, for an agent there as the world left,
        its report of the final timestep)."""
        return (role, sender) in self._stats_in and (
            role != AGENT or sender not in self._final_rows
            or (sender, self._latest_truth) in self._taken)

    def _close(self) -> dict[str, Any] | None:
        if self.recorder is None and self._out is not None:
            self._make_recorder(self._out)  # no world info: an empty results folder
        if self.recorder is None:
            return None
        self.recorder.on_stats(self.ledger.stats(self.run_id, RECORDER, 0))
        wall = None if self._started is None else time.monotonic() - self._started
        return self.recorder.close(wall_s=wall)

    # --- events -------------------------------------------------------------------------

    def _later(self, call: Callable[[Recorder], None]) -> None:
        """Apply ``call`` to the recorder, at once or when the world info is in."""
        if self.recorder is None:
            self._early.append(call)
        else:
            call(self.recorder)

    def _on_presence(self, ev: Presence) -> None:
        kind = "process_join" if ev.alive else "process_leave"
        self._later(lambda r: r.event(kind, role=ev.role, id=ev.ident))
        if ev.role == WORLD:
            if ev.alive and not self._world_seen:
                self._world_seen = True
                self._fetch_info()
            elif not ev.alive:
                # the world and every agent still here send their stats as they leave
                self._world_gone_at = time.monotonic()
                for key in [(WORLD, 0), *((AGENT, k) for k in self._agents)]:
                    self._due[key] = self._world_gone_at + STATS_GRACE_S
                # a world that died mid-run leaves no final reports to wait for
                self._final_rows = set(self._agents) if self._ended else set()
                self._ask_missing(self._latest_truth - 1, self._latest_truth)
        elif ev.alive:
            self._agents.add(ev.ident)
            if self.recorder is not None:
                self._ask_reports(ev.ident)
        else:
            self._agents.discard(ev.ident)
            self._due[(AGENT, ev.ident)] = time.monotonic() + STATS_GRACE_S

    def _fetch_info(self) -> None:
        try:
            payload = self.bus.fetch(world_key(self.run_id, INFO), self._join_timeout_s)
            self.ledger.received(0, "world", len(payload))
            info = decode(payload, expect=WorldInfo)
            if info.run != self.run_id:
                raise ProtocolError(f"world info of run {info.run!r}")
        except (SessionError, ProtocolError) as err:
            raise SessionError(f"no world info for run {self.run_id!r}: {err}") from None
        self._steps = info.steps
        recorder = self._make_recorder(self._out or self._name_out(info))
        recorder.on_world(info)
        # What was published before this recorder was there (it was started again):
        self.bus.query(world_key(self.run_id, TRUTH), _REPLAY[TRUTH], self._since())
        for k in sorted(self._agents):
            self._ask_reports(k)

    def _since(self) -> dict[str, str]:
        assert self.recorder is not None
        return {FROM: str(self.recorder.resume_from())}

    def _ask_reports(self, robot: int, since: int | None = None) -> None:
        """Ask robot ``robot``'s agent for the reports it published that this recorder
        may have missed (from ``since``, or the first timestep whose rows may be
        missing), once its token is seen: the agent is then linked to this process, and
        peers do not relay, so a query of all agents at once could miss some."""
        params = self._since() if since is None else {FROM: str(since)}
        self.bus.query(agent_key(self.run_id, robot, REPORT), _REPLAY[REPORT], params)

    def _ask_missing(self, *timesteps: int) -> None:
        """Ask each agent there whose report of one of ``timesteps`` has not come for
        its reports from the first such timestep on: a report can be lost on the way
        (``protocol.bus``)."""
        for k in sorted(self._agents):
            missing = [t for t in timesteps if t >= 0 and (k, t) not in self._taken]
            if missing:
                self._ask_reports(k, missing[0])

    def _make_recorder(self, out: Path) -> Recorder:
        self.out_dir = out
        self.recorder = recorder = Recorder(out, on_event=self._publish_event,
                                            on_row=self._rows.append, resume=self._resume)
        for call in self._early:
            call(recorder)
        self._early.clear()
        return recorder

    def _on_incoming(self, ev: Incoming) -> None:
        sender, replay = ev.key.robot, ev.channel in _LIVE
        channel = _LIVE.get(ev.channel, ev.channel)
        expect = {TRUTH: GroundTruth, REPORT: Report, STATS: ProcessStats,
                  EVENTS: RunEvent}[channel]
        self.ledger.received(ANY if channel == TRUTH else sender, channel, len(ev.payload))
        try:
            msg = decode_incoming(ev, expect, self.run_id)
            if isinstance(msg, ProcessStats) and msg.role != ev.key.area:
                raise ProtocolError(f"stats of a {msg.role} on a key of the {ev.key.area}")
        except ProtocolError as err:
            reason = f"{channel}: {err}"
            self._log_rejected("rejected a message from %s: %s", sender, reason)
            self._later(lambda r: r.event("rejected", role=RECORDER, peer=sender,
                                          reason=reason))
            return
        if isinstance(msg, GroundTruth) and self._started is None:
            self._started = time.monotonic()
        if isinstance(msg, RunEvent):
            event = msg.event()
            kind, when, t = event.pop("kind"), event.pop("time", None), event.pop("timestep", None)
            self._later(lambda r: r.event(kind, time=when, timestep=t, **event))
        elif isinstance(msg, ProcessStats):
            self._stats_in.add((msg.role, msg.sender))
            self._later(lambda r: r.on_stats(msg))
        elif isinstance(msg, GroundTruth):
            self._later(lambda r: r.on_truth(msg))
            if msg.t > self._latest_truth:
                self._latest_truth, self._ended = msg.t, msg.final
                if not replay:  # in lock-step the world publishes t once the reports of
                    self._ask_missing(msg.t - 2)  # t - 1 are in: t - 2 had time to come
        else:
            key = (msg.sender, msg.t)
            before = self._taken.get(key)  # how it came before: replayed or not
            self._taken[key] = replay or bool(before)
            if before is not None and (replay or before):
                return  # the same report live and replayed: not a repeat
            if not (replay and self.recorder is not None and self.recorder.has_row(*key)):
                self._later(lambda r: r.on_report(msg))
                self._progress(msg.t)

    # --- what the recorder publishes ----------------------------------------------------

    def _publish_event(self, line: str) -> None:
        """Publish a line just written to events.jsonl."""
        try:
            payload = encode(RunEvent(run=self.run_id, sender=0, record=line))
        except ProtocolError as err:  # e.g. too long: it is in events.jsonl all the same
            log.warning("event not published: %s", err)
            return
        self._publish(EVENTS, RunEvent.KIND, payload)

    def _publish_rows(self) -> None:
        """Publish the errors and coverage of the metrics rows written since last time."""
        self._rows_due = time.monotonic() + METRICS_EVERY_S
        if not self._rows:
            return
        rows = self._rows.copy()
        self._rows.clear()  # the recorder appends to this list
        msg = Metrics(run=self.run_id, sender=0,
                      timesteps=np.array([r.timestep for r in rows], np.int32),
                      robots=np.array([r.robot for r in rows], np.int32),
                      map_error=np.array([r.map_error for r in rows], float),
                      pose_error=np.array([r.pose_error for r in rows], float),
                      coverage=np.array([r.coverage for r in rows], np.int32))
        self._publish(METRICS, METRICS, encode(msg))

    def _publish(self, channel: str, kind: str, payload: bytes) -> None:
        """Publish for live views; a failure is logged, never in the way of recording."""
        try:
            self.bus.put(recorder_key(self.run_id, channel), payload)
        except SessionError as err:
            log.warning("%s", err)
            return
        self.ledger.sent([ANY], kind, len(payload))

    def _progress(self, t: int) -> None:
        if self._on_progress is not None and t > self._newest:
            self._newest = t
            self._on_progress(t + 1, self._steps)


def record(run: str, config: zenoh.Config, out: Path | None,
           name_out: Callable[[WorldInfo], Path], join_timeout_s: float,
           on_progress: Callable[[int, int], None] | None = None, resume: bool = False
           ) -> tuple[Path | None, dict[str, Any] | None]:
    """Record run ``run``; return the results folder and the summary (None, None if
    the world never told what to record and no ``out`` was given)."""
    with Bus.open(config, run) as bus:
        process = RecordProcess(bus, out, name_out, join_timeout_s, on_progress, resume)
        summary = process.run()
    return process.out_dir, summary
