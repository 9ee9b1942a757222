"""Reading a results folder (DESIGN.md section 7) back for reports.

``load_run`` turns a folder into a ``Run``: per-robot time series from metrics.csv, the
events of events.jsonl, the link-drop periods (from ``drop``/``restore`` events and the
scenario's scheduled ``[[drops]]``, merged) and summary.json when the run finished.
Anything that is not a readable results folder raises ``ReportError`` with one line.
"""

from __future__ import annotations

import csv
import json
import math
import statistics
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cslam.report import ReportError

ITERATIVE = ("weight", "posterior")
NUMERIC = ("map_error", "pose_error", "coverage", "compute_ms", "wait_ms", "bytes_sent",
           "bytes_recv")
"""metrics.csv columns read as numbers (an empty cell is NaN)."""
REQUIRED = ("timestep", "robot", "method", "mode", *NUMERIC)
DEFAULT_PERIOD_S = 0.2


@dataclass(frozen=True, slots=True)
class Period:
    """Timesteps ``start`` (inclusive) to ``end`` (exclusive) during which the link
    between two robots, or every link of one robot, was cut."""

    robots: tuple[int, ...]
    start: int
    end: int

    @property
    def label(self) -> str:
        """``1–2`` for a link, ``3 isolated`` for a robot."""
        if len(self.robots) == 1:
            return f"{self.robots[0]} isolated"
        return "–".join(map(str, self.robots))

    def involves(self, robot: int) -> bool:
        """Whether the drop cut a link of ``robot``."""
        return robot in self.robots


@dataclass(slots=True)
class RobotSeries:
    """One robot's rows of metrics.csv in ascending timestep."""

    timestep: np.ndarray  # (T,) int
    values: dict[str, np.ndarray]  # column in NUMERIC -> (T,) float
    multi: np.ndarray  # (T,) bool: mode == "multi"


@dataclass(slots=True)
class Run:
    """A results folder as read back."""

    folder: Path
    method: str
    iterations: int | None
    seed: int | None
    robots: dict[int, RobotSeries]
    events: list[dict[str, Any]]
    drops: list[Period]
    landmarks: int | None
    summary: dict[str, Any] | None
    scenario: str | None = None  # scenario.toml's name
    association: str | None = None  # "known" or "unknown", from scenario.toml
    label: str = ""

    @property
    def finished(self) -> bool:
        """Whether summary.json was written (the run ended normally)."""
        return self.summary is not None

    @property
    def iterates(self) -> bool:
        """Whether the method runs consensus iterations (its count is meaningful)."""
        return self.method in ITERATIVE and self.iterations is not None

    @property
    def timesteps(self) -> int:
        """Timesteps recorded: one more than the last."""
        return max(int(s.timestep[-1]) for s in self.robots.values()) + 1

    def robot_summary(self) -> dict[str, dict[str, Any]]:
        """summary.json's ``robots``, or for an unfinished run the same figures computed
        from metrics.csv (without the aligned map error, which needs the final maps)."""
        if self.summary is not None:
            return self.summary["robots"]
        return {str(k): _summarise(s, self.landmarks) for k, s in sorted(self.robots.items())}


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _summarise(s: RobotSeries, landmarks: int | None) -> dict[str, Any]:
    v = s.values
    full = s.timestep[v["coverage"] == landmarks] if landmarks else s.timestep[:0]
    return {
        "map_error_m": _finite(float(v["map_error"][-1])),
        # ATE as cslam.metrics.ate_rmse computes it (that module would load scipy)
        "ate_rmse_m": _finite(float(np.sqrt(np.mean(v["pose_error"] ** 2)))),
        "coverage": int(v["coverage"][-1]),
        "full_coverage_step": int(full[0]) if full.size else None,
        "compute_ms_median": statistics.median(v["compute_ms"].tolist()),
        "wait_ms_median": statistics.median(v["wait_ms"].tolist()),
        "bytes_sent": int(v["bytes_sent"].sum()),
        "bytes_recv": int(v["bytes_recv"].sum()),
    }


def _number(path: Path, line: int, column: str, text: str) -> float:
    if text == "":
        return math.nan
    try:
        return float(text)
    except ValueError:
        raise ReportError(f"{path}: line {line}: {column} is not a number: {text!r}") from None


def _integer(path: Path, line: int, column: str, text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise ReportError(f"{path}: line {line}: {column} is not an integer: {text!r}") from None


def read_metrics(path: Path) -> tuple[dict[int, RobotSeries], str]:
    """metrics.csv as one ``RobotSeries`` per robot, and the method of its first row;
    raises ``ReportError`` naming the file and line of the first problem."""
    rows: dict[int, list[tuple[int, list[float], bool]]] = {}
    method = ""
    try:
        with path.open(newline="") as f:
            reader = csv.DictReader(f)
            missing = [c for c in REQUIRED if c not in (reader.fieldnames or ())]
            if missing:
                raise ReportError(f"{path}: not a metrics file (no column {missing[0]!r})")
            for row in reader:
                line = reader.line_num
                if None in row.values():
                    raise ReportError(f"{path}: line {line}: too few cells")
                t, k = (_integer(path, line, c, row[c]) for c in ("timestep", "robot"))
                nums = [_number(path, line, c, row[c]) for c in NUMERIC]
                rows.setdefault(k, []).append((t, nums, row["mode"] == "multi"))
                method = method or row["method"]
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise ReportError(f"{path}: cannot read: {err}") from None
    if not rows:
        raise ReportError(f"{path}: no rows")
    series = {}
    for k, items in sorted(rows.items()):
        items.sort(key=lambda r: r[0])
        table = np.array([r[1] for r in items], dtype=float)
        series[k] = RobotSeries(
            timestep=np.array([r[0] for r in items], dtype=int),
            values={c: table[:, i] for i, c in enumerate(NUMERIC)},
            multi=np.array([r[2] for r in items], dtype=bool))
    return series, method


def _read_events(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    events = []
    try:
        with path.open() as f:
            for n, line in enumerate(f, 1):
                if not line.strip():
                    continue
                event = json.loads(line)
                if not isinstance(event, dict):
                    raise ReportError(f"{path}: line {n}: an event must be a JSON object")
                events.append(event)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ReportError(f"{path}: cannot read: {err}") from None
    return events


def _scenario(path: Path) -> dict[str, Any]:
    if not path.exists():
        return {}
    try:
        return tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise ReportError(f"{path}: cannot read: {err}") from None


def _text(value: Any) -> str | None:
    """A string setting of scenario.toml, or None where it is absent or not a string."""
    return value if isinstance(value, str) else None


def _step_at(time: float, period: float) -> int:
    """The first timestep at or after ``time`` seconds (the world applies a drop at the
    timesteps whose time lies in [start, end))."""
    return max(0, math.ceil(time / period - 1e-9))


def drop_periods(events: list[dict[str, Any]], scheduled: list[dict[str, Any]],
                 period: float, end: int) -> list[Period]:
    """Link-drop periods from ``drop``/``restore`` events (``robots``: one or two ids)
    and the scenario's scheduled drops (``link``, ``start``, ``end`` in seconds), merged
    where they overlap; a drop never restored lasts to ``end``."""
    spans: dict[tuple[int, ...], list[tuple[int, int]]] = {}
    open_at: dict[tuple[int, ...], int] = {}
    for e in events:
        if e.get("kind") not in ("drop", "restore") or not e.get("robots"):
            continue
        key = tuple(sorted(int(r) for r in e["robots"]))
        step = e.get("timestep")
        if step is None:
            step = _step_at(e["time"], period) if e.get("time") is not None else 0
        if e["kind"] == "drop":
            open_at.setdefault(key, int(step))
        elif key in open_at:
            spans.setdefault(key, []).append((open_at.pop(key), int(step)))
    for key, start in open_at.items():
        spans.setdefault(key, []).append((start, end))
    for d in scheduled:
        key = tuple(sorted(int(r) for r in d["link"]))
        spans.setdefault(key, []).append((_step_at(d["start"], period),
                                          _step_at(d["end"], period)))
    periods = []
    for key, items in spans.items():
        items.sort()
        merged = [list(items[0])]
        for a, b in items[1:]:
            if a <= merged[-1][1]:
                merged[-1][1] = max(merged[-1][1], b)
            else:
                merged.append([a, b])
        periods.extend(Period(key, a, b) for a, b in merged if b > a)
    return sorted(periods, key=lambda p: (p.start, p.robots))


def _landmark_count(path: Path) -> int | None:
    if not path.exists():
        return None
    try:
        with path.open() as f:
            return max(0, sum(1 for line in f if line.strip()) - 1)  # minus the header
    except (OSError, UnicodeDecodeError) as err:
        raise ReportError(f"{path}: cannot read: {err}") from None


def _summary(path: Path) -> dict[str, Any] | None:
    if not path.exists():
        return None
    try:
        summary = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ReportError(f"{path}: cannot read: {err}") from None
    if not isinstance(summary, dict) or not isinstance(summary.get("robots"), dict):
        raise ReportError(f"{path}: not a run summary (no 'robots' table)")
    return summary


def load_run(folder: Path) -> Run:
    """Read a results folder; raises ``ReportError`` if it is missing, is not a results
    folder (no metrics.csv) or holds a file that cannot be read."""
    if not folder.exists():
        raise ReportError(f"{folder}: no such folder")
    if not folder.is_dir():
        raise ReportError(f"{folder}: not a folder")
    if not (folder / "metrics.csv").is_file():
        raise ReportError(f"{folder}: not a results folder (no metrics.csv)")
    robots, method = read_metrics(folder / "metrics.csv")
    summary = _summary(folder / "summary.json")
    scenario = _scenario(folder / "scenario.toml")
    events = _read_events(folder / "events.jsonl")
    consensus = scenario.get("consensus", {})
    info = summary or {}
    period = float(scenario.get("sensor", {}).get("period", DEFAULT_PERIOD_S))
    run = Run(folder=folder,
              method=info.get("method") or consensus.get("method") or method,
              iterations=info.get("iterations") or consensus.get("iterations"),
              seed=info.get("seed", scenario.get("seed")), robots=robots, events=events,
              drops=[], landmarks=_landmark_count(folder / "maps" / "landmarks.csv"),
              summary=summary, scenario=_text(scenario.get("name")),
              association=_text(scenario.get("association")))
    try:
        run.drops = drop_periods(events, scenario.get("drops", []), period, run.timesteps)
    except (KeyError, TypeError, ValueError) as err:
        raise ReportError(f"{folder}: a drop in events.jsonl or scenario.toml is malformed "
                          f"({type(err).__name__}: {err})") from None
    run.label = run_name(run)
    return run


def run_name(run: Run) -> str:
    """``posterior-20 seed 1``, ``single seed 1``: the method (with its iteration count
    when it iterates) and seed."""
    name = run.method
    if run.iterates:
        name += f"-{run.iterations}"
    if run.seed is not None:
        name += f" seed {run.seed}"
    return name


def label_runs(runs: list[Run]) -> None:
    """Make the runs' labels unique: a label shared by several runs gets the folder
    name added."""
    names = [run_name(r) for r in runs]
    for run, name in zip(runs, names, strict=True):
        run.label = f"{name} ({run.folder.name})" if names.count(name) > 1 else name
