"""The live dashboard of a run: a ``DashboardState`` fed from the run's bus, shown with
rich ``Live`` on a terminal, or as plain lines where the output is not one.

``Feed`` takes what the dashboard shows: every agent's reports, the ground truth (for
the link matrix), and the recorder's evaluated metrics (map and position error,
coverage) and events (what it writes to events.jsonl). It declares no liveliness token,
so no process of the run waits for it or knows it is there. Every message is validated
as anywhere else; a bad one becomes a ``rejected`` event of the dashboard.

``Dashboard`` draws the state at most ``FRAME_S`` apart on a terminal (and only when
something came, or ``IDLE_FRAME_S`` passed: byte rates decay); elsewhere it prints
``plain_line`` at most every ``PLAIN_S`` (when a timestep has passed) and each event,
one line each.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from types import TracebackType
from typing import Any, Self

from rich.console import Console
from rich.live import Live
from rich.text import Text

from cslam.dashboard import DashboardState, event_text, plain_line, render
from protocol import GroundTruth, ProtocolError, Report
from protocol.bus import Bus, Incoming, Presence, decode_incoming
from protocol.keys import (
    EVENTS,
    METRICS,
    RECORDER,
    REPORT,
    TRUTH,
    WORLD,
    agent_key,
    recorder_key,
    world_key,
)
from protocol.messages import Metrics, RunEvent

FRAME_S = 0.25  # terminal: four frames a second at most
IDLE_FRAME_S = 1.0  # and one a second when nothing comes
PLAIN_S = 1.0  # elsewhere: one progress line a second at most
_EXPECT = {REPORT: Report, TRUTH: GroundTruth, METRICS: Metrics, EVENTS: RunEvent}


class Feed:
    """Feeds ``state`` from the run of ``bus``; ``pump`` takes what came."""

    def __init__(self, bus: Bus, state: DashboardState,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.bus, self.state, self._clock = bus, state, clock
        self.world: bool | None = None  # None: not seen yet; then whether it is there
        self.recorder: bool | None = None
        self.fresh: list[dict[str, Any]] = []  # events not printed yet (plain output)
        self.handled = 0  # events taken off the bus
        run = bus.run
        for key, channel in ((agent_key(run, "*", REPORT), REPORT),
                             (world_key(run, TRUTH), TRUTH),
                             (recorder_key(run, METRICS), METRICS),
                             (recorder_key(run, EVENTS), EVENTS)):
            bus.subscribe(key, channel)
        bus.watch(WORLD)
        bus.watch(RECORDER)

    @property
    def over(self) -> bool:
        """The world has left and so has the recorder (if there was one)."""
        return self.world is False and self.recorder is not True

    def pump(self, until: float | None = None) -> None:
        """Handle what comes until the clock reads ``until`` (None: only what has
        come already)."""
        while True:
            left = 0.0 if until is None else until - self._clock()
            if until is not None and left <= 0:
                return
            ev = self.bus.next(left)
            self.handled += ev is not None
            if isinstance(ev, Presence):
                if ev.role == WORLD:
                    self.world = ev.alive
                else:
                    self.recorder = ev.alive
            elif isinstance(ev, Incoming):
                self._on_incoming(ev)
            elif until is None:
                return  # nothing more has come

    def _on_incoming(self, ev: Incoming) -> None:
        try:
            msg = decode_incoming(ev, _EXPECT[ev.channel], self.bus.run)
        except ProtocolError as err:
            self._event({"time": None, "timestep": None, "kind": "rejected",
                         "role": "dashboard", "peer": ev.key.robot,
                         "reason": f"{ev.channel}: {err}"})
            return
        if isinstance(msg, Report):
            self.state.on_report(msg, self._clock())
        elif isinstance(msg, GroundTruth):
            self.state.on_truth(msg)
        elif isinstance(msg, Metrics):
            for t, k, map_error, pose_error, coverage in zip(
                    msg.timesteps.tolist(), msg.robots.tolist(), msg.map_error.tolist(),
                    msg.pose_error.tolist(), msg.coverage.tolist(), strict=True):
                self.state.on_metrics(k, t, map_error, pose_error, coverage)
        else:
            event = msg.event()
            self.fresh.append(event)
            if event["kind"] != "rejected" or "role" in event:
                self.state.on_event(event)  # (a report's own rejections: in ``on_report``)

    def _event(self, event: dict[str, Any]) -> None:
        self.state.on_event(event)
        self.fresh.append(event)


class Dashboard:
    """The live view of the run of ``bus`` on ``console`` (rows for ``robot_ids`` from
    the start); a context manager that leaves the last frame on a terminal. ``watch``
    lets time pass, ``print`` shows a line of log above the view (on stderr, for plain
    output)."""

    def __init__(self, bus: Bus, console: Console, robot_ids: Iterable[int] = (),
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.state = DashboardState(robot_ids)
        self.feed = Feed(bus, state=self.state, clock=clock)
        self.console, self._clock = console, clock
        self._live = (Live(console=console, auto_refresh=False, transient=False)
                      if console.is_terminal else None)
        self._log = console if self._live is not None else Console(stderr=True)
        self._due = -math.inf  # when the state may be shown again
        self._drawn = (-1, -math.inf)  # events handled, and when, at the latest frame
        self._shown_t: int | None = None

    def __enter__(self) -> Self:
        if self._live is not None:
            self._live.start()
        self._show(force=True)
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.feed.pump()
        self._show(force=True)
        if self._live is not None:
            self._live.stop()

    def watch(self, timeout_s: float) -> None:
        """Take the run's messages for ``timeout_s``, showing the state when due."""
        until = self._clock() + timeout_s
        while (now := self._clock()) < until:
            self.feed.pump(min(until, max(self._due, now)))
            self._show()

    def print(self, line: str) -> None:
        """Show ``line`` (a child's log line) above the view."""
        self._log.print(Text(line, style="dim"))

    def _show(self, force: bool = False) -> None:
        """Show the state if it is time (``force``: now)."""
        now = self._clock()
        if now < self._due and not force:
            return
        self.state.tick(now)
        if self._live is not None:
            handled, at = self._drawn
            if force or handled != self.feed.handled or now >= at + IDLE_FRAME_S:
                self._live.update(render(self.state, self.console.width), refresh=True)
                self._drawn = (self.feed.handled, now)
            self._due = now + FRAME_S
            return
        for event in self.feed.fresh:
            self._line(f"event {event_text(event)}")
        self.feed.fresh.clear()
        if self.state.timestep != self._shown_t:
            self._shown_t = self.state.timestep
            self._line(plain_line(self.state))
        self._due = now + PLAIN_S

    def _line(self, text: str) -> None:
        """One line of plain output, as is (never wrapped)."""
        self.console.print(text, markup=False, highlight=False, soft_wrap=True)
