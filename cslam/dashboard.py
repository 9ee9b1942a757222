"""The live dashboard's state and its rendering, with no networking.

A ``DashboardState`` is fed what a dashboard process receives: every robot's
``Report`` (with the wall time it arrived), optionally the ``GroundTruth``, the metrics
the caller evaluated (``on_metrics``) and the run's events (``on_event``: joins, leaves,
drops, restores, rejected messages, processes coming and going). ``render`` turns a
snapshot of it into a rich renderable (a table per robot, the link matrix, trend lines
of the errors and the last events); ``plain_line`` is the one-line form for output that
is not a terminal. Wall times are always passed in, never read here, so rendering is a
pure function of what was fed.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from rich import box
from rich.console import Console, ConsoleOptions, Group, RenderableType, RenderResult
from rich.panel import Panel
from rich.table import Table
from rich.text import Text

from cslam.summary import human_bytes
from protocol.messages import GroundTruth, Report

SPARK = "▁▂▃▄▅▆▇█"
TYPE_STYLE = {1: "green", 2: "cyan", 3: "yellow"}
TYPE_NAME = {1: "mutual detection", 2: "one-way detection", 3: "radio only"}
SIDE_BY_SIDE_WIDTH = 100  # below this many columns the matrix and trends are stacked
FULL_TABLE_WIDTH = 104  # below this the robots table pairs its columns


def sparkline(values: Sequence[float], width: int, low: float, high: float) -> str:
    """The last ``width`` values as unicode blocks from ``low`` (``▁``) to ``high``
    (``█``), clipped to that range; a value that is not finite is a space, and with
    ``high <= low`` every value is a middle block."""
    out = []
    for v in list(values)[-width:]:
        if not math.isfinite(v):
            out.append(" ")
        elif high <= low:
            out.append(SPARK[len(SPARK) // 2])
        else:
            frac = min(max((v - low) / (high - low), 0.0), 1.0)
            out.append(SPARK[round(frac * (len(SPARK) - 1))])
    return "".join(out)


@dataclass(slots=True)
class RobotState:
    """What the dashboard knows about one robot."""

    robot: int
    report: Report | None = None
    metrics_t: int | None = None
    map_error: float = math.nan
    pose_error: float = math.nan
    coverage: int | None = None
    map_trend: deque[float] = field(default_factory=deque)
    pose_trend: deque[float] = field(default_factory=deque)
    traffic: deque[tuple[float, int, int]] = field(default_factory=deque)  # wall, sent, recv
    bytes_sent: int = 0
    bytes_recv: int = 0
    seen: set[int] = field(default_factory=set)


def _link_key(robots: Iterable[Any]) -> tuple[int, ...]:
    return tuple(sorted(int(r) for r in robots))


def _link_name(key: Sequence[int]) -> str:
    return f"robot {key[0]}" if len(key) == 1 else "–".join(map(str, key))


class DashboardState:
    """The dashboard's model, fed with reports, truth, metrics and events.

    ``window_s`` is the sliding window of wall time over which byte rates are taken;
    ``trend`` how many timesteps the error trend lines keep; ``log`` how many events the
    log keeps.
    """

    def __init__(self, robot_ids: Iterable[int] = (), *, window_s: float = 2.0,
                 trend: int = 60, log: int = 8) -> None:
        if window_s <= 0:
            raise ValueError(f"window_s must be > 0, got {window_s}")
        self.window_s = window_s
        self.trend = trend
        self.robots: dict[int, RobotState] = {}
        self.truth: GroundTruth | None = None
        self.events: deque[dict[str, Any]] = deque(maxlen=log)
        self.cut: set[tuple[int, ...]] = set()  # active drops: a link (a, b) or a robot (a,)
        self.run: str | None = None
        self.now = -math.inf  # the latest wall time passed in
        self.rejected = 0
        for k in robot_ids:
            self._robot(k)

    def _robot(self, k: int) -> RobotState:
        if k not in self.robots:
            self.robots[k] = RobotState(k, map_trend=deque(maxlen=self.trend),
                                        pose_trend=deque(maxlen=self.trend))
            self.robots = dict(sorted(self.robots.items()))
        return self.robots[k]

    # ------------------------------------------------------------------ inputs

    def tick(self, wall: float) -> None:
        """Advance the wall clock (rates of robots that stopped reporting decay to 0)."""
        self.now = max(self.now, wall)
        for r in self.robots.values():
            while r.traffic and r.traffic[0][0] <= self.now - self.window_s:
                r.traffic.popleft()

    def on_report(self, rep: Report, wall: float) -> None:
        """A robot's report, received at wall time ``wall`` (seconds, any epoch). A
        repeated (robot, timestep) is ignored; rejected messages go to the event log."""
        r = self._robot(rep.sender)
        if rep.t in r.seen:
            return
        r.seen.add(rep.t)
        self.run = rep.run
        if r.report is None or rep.t > r.report.t:
            r.report = rep
        r.bytes_sent += rep.bytes_sent
        r.bytes_recv += rep.bytes_recv
        r.traffic.append((wall, rep.bytes_sent, rep.bytes_recv))
        self.rejected += rep.rejected
        for text in rep.rejections:
            peer, sep, reason = text.partition(": ")
            self.events.append({"time": rep.time, "timestep": rep.t, "kind": "rejected",
                                "robot": rep.sender, "peer": peer if sep else "?",
                                "reason": reason if sep else text})
        self.tick(wall)

    def on_truth(self, gt: GroundTruth) -> None:
        """The ground truth of a timestep (the link matrix shows its signal strengths and
        detections); an older one than held is ignored."""
        if self.truth is None or gt.t >= self.truth.t:
            self.truth = gt
            for k in gt.robot_ids:
                self._robot(int(k))

    def on_metrics(self, robot: int, t: int, map_error: float, pose_error: float,
                   coverage: int) -> None:
        """Robot ``robot``'s evaluated map error (m), position error (m) and coverage
        (landmarks) at timestep ``t``; the trends keep one value per timestep."""
        r = self._robot(robot)
        if r.metrics_t is not None and t < r.metrics_t:
            return
        if r.metrics_t == t:
            r.map_trend.pop()
            r.pose_trend.pop()
        r.metrics_t, r.map_error, r.pose_error, r.coverage = t, map_error, pose_error, coverage
        r.map_trend.append(map_error)
        r.pose_trend.append(pose_error)

    def on_event(self, event: Mapping[str, Any]) -> None:
        """An event as events.jsonl holds them (``kind``, ``time``, ``timestep`` and its
        fields); ``drop``/``restore`` with ``robots`` (one or two ids) mark links cut.
        Messages a report says were rejected are logged by ``on_report`` already: feed
        ``rejected`` events here only from elsewhere (another process's statistics)."""
        kind = event.get("kind")
        if kind in ("drop", "restore") and event.get("robots"):
            key = _link_key(event["robots"])
            (self.cut.add if kind == "drop" else self.cut.discard)(key)
        if kind == "rejected":
            self.rejected += 1
        self.events.append(dict(event))

    # ------------------------------------------------------------------ derived

    def rate(self, robot: int) -> tuple[float, float]:
        """Bytes per second sent and received by ``robot`` over the last ``window_s`` of
        wall time (up to the latest wall time passed in)."""
        traffic = self.robots[robot].traffic  # ``tick`` keeps only the window's
        return (sum(s for _, s, _ in traffic) / self.window_s,
                sum(v for _, _, v in traffic) / self.window_s)

    @property
    def timestep(self) -> int | None:
        """The latest timestep any robot reported."""
        ts = [r.report.t for r in self.robots.values() if r.report is not None]
        return max(ts) if ts else None

    @property
    def sim_time(self) -> float | None:
        times = [r.report.time for r in self.robots.values() if r.report is not None]
        return max(times) if times else None

    def is_cut(self, a: int, b: int) -> bool:
        """Whether an active drop cuts the link a-b."""
        return bool({(a,), (b,), _link_key((a, b))} & self.cut)

    def links(self) -> dict[tuple[int, int], tuple[float, int]]:
        """(signal strength, communication type) of every link, from a's side: from the
        ground truth when it is in, else from the robots' latest reports."""
        out: dict[tuple[int, int], tuple[float, int]] = {}
        gt = self.truth
        if gt is not None:
            ids = [int(k) for k in gt.robot_ids]
            for i, a in enumerate(ids):
                for j, b in enumerate(ids):
                    s = float(max(gt.links[i, j], gt.links[j, i]))
                    if i == j or s <= 0:
                        continue
                    both, one = gt.detects[i, j] and gt.detects[j, i], gt.detects[i, j] or \
                        gt.detects[j, i]
                    out[a, b] = (s, 1 if both else 2 if one else 3)
            return out
        for a, r in self.robots.items():
            if r.report is not None:
                rep = r.report
                for b, kind, s in zip(rep.nbr_ids, rep.nbr_types, rep.nbr_strength,
                                      strict=True):
                    out[a, int(b)] = (float(s), int(kind))
        return out


# ---------------------------------------------------------------------- rendering

def _f(v: float | None, digits: int = 2) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def _rate(v: float) -> str:
    return f"{human_bytes(v)}/s"


def _neighbours(rep: Report, state: DashboardState) -> Text:
    text = Text()
    order = sorted(zip(rep.nbr_ids, rep.nbr_types, rep.nbr_strength, strict=True),
                   key=lambda n: (-n[2], n[0]))
    for i, (b, kind, s) in enumerate(order):
        if i:
            text.append("\n")
        text.append(f"{int(b)} {s:.2f} ")
        text.append(f"t{int(kind)}", style=TYPE_STYLE.get(int(kind), ""))
    if not order:
        cut = (rep.sender,) in state.cut
        text.append("isolated" if cut else "-", style="red" if cut else "dim")
    return text


def _short(n: float) -> str:
    """A byte count in at most 5 characters: ``512``, ``1.5k``, ``27.9M``."""
    for unit, scale in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if n >= scale:
            return f"{n / scale:.1f}{unit}" if n < 100 * scale else f"{n / scale:.0f}{unit}"
    return f"{n:.0f}"


def robots_table(state: DashboardState, compact: bool = False) -> Table:
    """One row per robot: mode, neighbours (signal strength and type), timestep, errors,
    coverage, consensus iterations, compute and wait ms, byte rates and totals.
    ``compact`` pairs compute/wait, the rates and the totals in one column each."""
    table = Table(box=box.SIMPLE_HEAD, pad_edge=False, padding=0)
    table.add_column("robot", justify="right", no_wrap=True)
    table.add_column("mode", no_wrap=True, min_width=6)
    table.add_column("t", justify="right", no_wrap=True)
    table.add_column("neighbours", no_wrap=True)
    names = (("map", "pos", "cov", "it", "ms c/w", "B/s ↑/↓", "total ↑/↓") if compact else
             ("map err", "pos err", "cov", "iter", "compute ms", "wait ms", "sent/s",
              "recv/s", "sent", "recv"))
    for name in names:
        table.add_column(name, justify="right", no_wrap=True)
    for k, r in state.robots.items():
        rep = r.report
        if rep is None:
            table.add_row(str(k), Text("waiting", style="dim"), *[""] * (len(names) + 2))
            continue
        sent_s, recv_s = state.rate(k)
        cells = [str(k), Text(rep.mode, style="bold green" if rep.mode == "multi" else "yellow"),
                 str(rep.t), _neighbours(rep, state), _f(r.map_error), _f(r.pose_error),
                 "-" if r.coverage is None else str(r.coverage), str(rep.iterations)]
        if compact:
            cells += [f"{rep.compute_ms:.0f}/{rep.wait_ms:.0f}",
                      f"{_short(sent_s)}/{_short(recv_s)}",
                      f"{_short(r.bytes_sent)}/{_short(r.bytes_recv)}"]
        else:
            cells += [f"{rep.compute_ms:.1f}", f"{rep.wait_ms:.1f}", human_bytes(sent_s),
                      human_bytes(recv_s), human_bytes(r.bytes_sent), human_bytes(r.bytes_recv)]
        table.add_row(*cells)
    return table


def link_matrix(state: DashboardState) -> Table:
    """Signal strength and communication type of every pair; ``cut`` for a dropped
    link."""
    ids = list(state.robots)
    links = state.links()
    source = "truth" if state.truth is not None else "reports"
    table = Table(title=f"links ({source})", box=box.SIMPLE_HEAD, pad_edge=False,
                  padding=(0, 1))
    table.add_column("")
    for b in ids:
        table.add_column(str(b), justify="center")
    for a in ids:
        cells: list[Text] = []
        for b in ids:
            if a == b:
                cells.append(Text("·", style="dim"))
            elif state.is_cut(a, b):
                cells.append(Text("cut", style="bold red"))
            elif (a, b) in links:
                s, kind = links[a, b]
                cells.append(Text(f"{s:.2f} t{kind}", style=TYPE_STYLE.get(kind, "")))
            else:
                cells.append(Text("-", style="dim"))
        table.add_row(str(a), *cells)
    return table


def trends(state: DashboardState, width: int) -> Table:
    """Per robot, trend lines of the last ``width`` map and position errors, on a range
    shared by all robots (written in the header)."""
    table = Table(title="error trends", box=box.SIMPLE_HEAD, pad_edge=False, padding=(0, 1))
    table.add_column("robot", justify="right")
    lines: dict[int, list[str]] = {k: [] for k in state.robots}
    for attr, name in (("map_trend", "map error"), ("pose_trend", "position error")):
        shown = {k: list(getattr(r, attr))[-width:] for k, r in state.robots.items()}
        finite = [v for vals in shown.values() for v in vals if math.isfinite(v)]
        low, high = (min(finite), max(finite)) if finite else (0.0, 0.0)
        table.add_column(f"{name} {_f(low)}–{_f(high)} m", no_wrap=True)
        for k, vals in shown.items():
            lines[k].append(sparkline(vals, width, low, high).ljust(width))
    for k, cells in lines.items():
        table.add_row(str(k), *cells)
    return table


def event_text(event: Mapping[str, Any]) -> str:
    """One line for an event: ``t=32  6.4 s  link 1–2 up (0.81)``."""
    kind, e = event.get("kind"), event
    when = "" if e.get("timestep") is None else f"t={e['timestep']}"
    if e.get("time") is not None:
        when += f" {float(e['time']):.1f} s"
    robots = _link_key(e.get("robots") or ())
    if kind == "join" and robots:
        what = f"link {_link_name(robots)} up"
        if e.get("strength") is not None:
            what += f" ({float(e['strength']):.2f})"
    elif kind == "leave" and robots:
        what = f"link {_link_name(robots)} down"
    elif kind == "drop" and robots:
        what = (f"drop: {_link_name(robots)} isolated" if len(robots) == 1
                else f"drop: link {_link_name(robots)} cut")
    elif kind == "restore" and robots:
        what = f"restore: {_link_name(robots)}" + (" reconnected" if len(robots) == 1
                                                    else " link back")
    elif kind == "rejected":
        who = (f"robot {e.get('robot', '?')}" if e.get("role") in (None, "agent")
               else str(e["role"]))
        what = f"{who} rejected a message from {e.get('peer', '?')}: {e.get('reason', '')}"
    elif kind in ("process_join", "process_leave"):
        who = e.get("role", "process") + ("" if e.get("role") == "world" else
                                          f" {e.get('id', '?')}")
        what = f"{who} {'joined' if kind == 'process_join' else 'left'}"
    else:
        rest = " ".join(f"{k}={v}" for k, v in e.items()
                        if k not in ("kind", "time", "timestep"))
        what = f"{kind} {rest}".strip()
    return f"{when.strip():<14} {what}"


def _events_panel(state: DashboardState) -> Panel:
    lines = [event_text(e) for e in state.events] or ["(none yet)"]
    return Panel(Text("\n".join(lines)), title="events", title_align="left",
                 box=box.ROUNDED, padding=(0, 1))


def _header(state: DashboardState) -> Text:
    t, time = state.timestep, state.sim_time
    multi = sum(r.report is not None and r.report.mode == "multi"
                for r in state.robots.values())
    rates = [state.rate(k) for k, r in state.robots.items() if r.report is not None]
    text = Text()
    text.append("cslam", style="bold")
    if state.run:
        text.append(f"  run {state.run}")
    text.append(f"  timestep {'-' if t is None else t}")
    if time is not None:
        text.append(f"  {time:.1f} s")
    text.append(f"  robots {len(state.robots)} ({multi} multi)")
    text.append(f"  ↑ {_rate(sum(s for s, _ in rates))}  ↓ {_rate(sum(v for _, v in rates))}")
    if state.rejected:
        text.append(f"  rejected {state.rejected}", style="red")
    return text


_LEGEND = Text("t1 " + TYPE_NAME[1] + " · t2 " + TYPE_NAME[2] + " · t3 " + TYPE_NAME[3]
               + " · cut: link dropped", style="dim")


class _Adaptive:
    """``wide`` when the width (given, else the console's) is at least ``threshold``
    columns, else ``narrow``."""

    def __init__(self, wide: RenderableType, narrow: RenderableType, threshold: int,
                 width: int | None) -> None:
        self.wide, self.narrow, self.threshold, self.width = wide, narrow, threshold, width

    def __rich_console__(self, console: Console, options: ConsoleOptions) -> RenderResult:
        width = self.width if self.width is not None else options.max_width
        yield self.wide if width >= self.threshold else self.narrow


def render(state: DashboardState, width: int | None = None) -> RenderableType:
    """A snapshot of the dashboard as a rich renderable: header, robots table, link
    matrix and error trends, and the event log. ``width`` (columns) sizes the trend lines
    and chooses the layout (compact table, stacked panels when narrow); without it the
    layout follows the console and the trend lines are 24 timesteps long."""
    spark = 24 if width is None else max(8, min(60, (width - 9 * len(state.robots)) // 2 - 16))
    matrix, trend = link_matrix(state), trends(state, spark)
    side = Table.grid(padding=(0, 4))
    side.add_row(matrix, trend)
    return Group(
        _header(state),
        _Adaptive(robots_table(state), robots_table(state, compact=True), FULL_TABLE_WIDTH,
                  width),
        _LEGEND, Text(""),
        _Adaptive(side, Group(matrix, trend), SIDE_BY_SIDE_WIDTH, width),
        _events_panel(state))


def plain_line(state: DashboardState) -> str:
    """One line of progress for output that is not a terminal: timestep, per robot
    its mode, errors and coverage, and the total byte rates."""
    t, time = state.timestep, state.sim_time
    parts = [f"t={'-' if t is None else t}" + ("" if time is None else f" {time:.1f}s")]
    sent = recv = 0.0
    for k, r in state.robots.items():
        if r.report is None:
            parts.append(f"{k}: waiting")
            continue
        s, v = state.rate(k)
        sent, recv = sent + s, recv + v
        cov = "-" if r.coverage is None else str(r.coverage)
        parts.append(f"{k}: {r.report.mode} map {_f(r.map_error)} pos {_f(r.pose_error)} "
                     f"cov {cov}")
    parts.append(f"sent {_rate(sent)} recv {_rate(recv)}")
    return " | ".join(parts)
