"""The results-folder recorder (DESIGN.md section 7).

A ``Recorder`` consumes the messages a run produces (``WorldInfo``, ``GroundTruth`` and
every agent's ``Report``) and writes::

    scenario.toml                      the resolved scenario (WorldInfo.scenario_toml)
    metrics.csv                        one row per robot per timestep (METRICS_COLUMNS)
    trajectories/robot<k>.est.tum      best-particle pose, world frame, TUM
    trajectories/robot<k>.gt.tum       true pose at the same timestamps, TUM
    maps/robot<k>.csv                  final best-particle map, world frame (on close)
    maps/landmarks.csv                 true landmarks
    events.jsonl                       joins, leaves, rejected messages, caller's events
    summary.json                       per-robot and total results (on close); with
                                       ``traffic`` per process if ``on_stats`` was fed

Reports and ground truth may arrive in any order: a metrics row (and its two TUM lines)
is written, and flushed, as soon as the world info, the truth of timestep t and the
report of robot k at t are all in. Estimates are mapped to the world frame with the true
pose of the origin of the frame the report names: the start pose of that robot, or,
for a robot restarted mid-run, its true pose just before its first timestep.
"""

from __future__ import annotations

import csv
import json
import math
import statistics
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from types import TracebackType
from typing import Any, NamedTuple, Self, TextIO, get_type_hints

import numpy as np

from cslam.consistency import nees, pose_nees, summarise, unique_to_matrix
from cslam.fairness import RPE_DELTAS_S, frame_segments, trajectory_figures
from cslam.metrics import (
    aligned_map_error,
    ate_rmse,
    covs_to_world,
    map_metrics,
    match_landmarks,
    points_to_world,
    position_error,
    se2_to_world,
)
from protocol.accounting import traffic_table
from protocol.messages import GroundTruth, ProcessStats, Report, WorldInfo, frame_origin


class Row(NamedTuple):
    """One line of metrics.csv; the field order is the column order."""

    timestep: int
    time: float
    robot: int
    method: str
    mode: str
    neighbours: str
    map_error: float
    map_rmse: float
    pose_error: float
    coverage: int
    iterations: int
    compute_ms: float
    wait_ms: float
    bytes_sent: int
    bytes_recv: int
    msgs_sent: int
    msgs_recv: int
    spurious: int
    frame: int
    nees_pose: float
    unfused: int
    revisits: int


METRICS_COLUMNS: tuple[str, ...] = Row._fields
"""Header of metrics.csv: DESIGN.md's 17 columns, then ``spurious``, ``frame``,
``nees_pose`` (empty where the report has no pose covariance or the truth is unknown),
``unfused`` and ``revisits`` (the report's)."""

MAP_COLUMNS = ("x", "y", "sxx", "sxy", "syy")
MEAN_FIGURES = ("spurious", "ate_aligned_m", "ate_aligned_run_m", *(
    f"rpe_{kind}_{d:g}s_{unit}" for d in RPE_DELTAS_S
    for kind, unit in (("trans", "m"), ("rot", "deg"))), "nees_pose", "nees_pose_in95",
    "nees_landmarks", "nees_landmarks_in95")
"""Per-robot figures of summary.json whose robot mean is in its totals too."""
TUM_TIME_TOL_S = 1e-4  # a TUM line's time has 6 decimals; metrics.csv's 9 digits


def _cell(v: object) -> str:
    """A CSV cell: floats with 9 significant digits, NaN as an empty cell."""
    if isinstance(v, float):
        return "" if math.isnan(v) else f"{v:.9g}"
    return str(v)


def _tum_line(t: float, pose: np.ndarray) -> str:
    """``t x y z qx qy qz qw`` for a planar pose (x, y, yaw): z = 0, yaw-only quaternion."""
    half = 0.5 * float(pose[2])
    return (f"{t:.6f} {pose[0]:.6f} {pose[1]:.6f} 0.000000 "
            f"0.000000 0.000000 {math.sin(half):.9f} {math.cos(half):.9f}\n")


def _sort_tum(path: Path) -> None:
    """Rewrite a TUM file with its lines in ascending time."""
    lines = path.read_text().splitlines(keepends=True)
    lines.sort(key=lambda line: float(line.split(maxsplit=1)[0]))
    path.write_text("".join(lines))


def _read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Times, shape (N,), and planar poses (x, y, yaw), shape (N, 3), of a TUM file
    written by ``_tum_line`` (none if there is no file)."""
    text = path.read_text() if path.exists() else ""
    t = np.array([line.split() for line in text.splitlines()], dtype=float).reshape(-1, 8)
    return t[:, 0], np.column_stack([t[:, 1], t[:, 2], 2.0 * np.arctan2(t[:, 6], t[:, 7])])


def _cut_partial_line(path: Path) -> str:
    """A file's text without a last line cut short (its writer was killed in the middle
    of it), which is removed from the file too."""
    text = path.read_text()
    if not text.endswith("\n"):
        text = text[:text.rfind("\n") + 1]
        path.write_text(text)
    return text


def _poses_at(tum: tuple[np.ndarray, np.ndarray], times: np.ndarray) -> np.ndarray:
    """The poses of a TUM file (``_read_tum``, ascending times) at ``times`` (shape (T,)),
    shape (T, 3), NaN where the file has none within ``TUM_TIME_TOL_S``."""
    have, poses = tum
    out = np.full((times.size, 3), np.nan)
    if not have.size:
        return out
    after = np.clip(np.searchsorted(have, times), 0, have.size - 1)
    before = np.clip(after - 1, 0, have.size - 1)
    near = np.where(np.abs(have[after] - times) < np.abs(have[before] - times), after, before)
    ok = np.abs(have[near] - times) <= TUM_TIME_TOL_S
    out[ok] = poses[near[ok]]
    return out


def _read_rows(path: Path) -> list[Row]:
    """The rows of a metrics.csv written before; a last line cut short (the writer was
    killed in the middle of it) is removed from the file. Columns are taken by their
    header's names; one that a file of an earlier version lacks is empty (a float) or
    0, and the file is rewritten with today's columns, so that rows appended to it
    line up."""
    text = _cut_partial_line(path)
    reader = csv.reader(text.splitlines())
    header = next(reader, list(METRICS_COLUMNS))
    hints = get_type_hints(Row)
    kinds: dict[Any, Callable[[str], Any]] = {
        int: lambda v: int(v) if v else 0, str: str,
        float: lambda v: float(v) if v else math.nan}
    where = {name: i for i, name in enumerate(header)}
    rows = [Row(*(kinds[hints[name]](line[where[name]] if name in where else "")
                  for name in METRICS_COLUMNS)) for line in reader if line]
    if tuple(header) != METRICS_COLUMNS:
        with path.open("w", newline="") as f:
            out = csv.writer(f, lineterminator="\n")
            out.writerow(METRICS_COLUMNS)
            out.writerows([_cell(v) for v in row] for row in rows)
    return rows


def _plain(o: object) -> object:
    """JSON fallback for numpy values (anything else is written as its str)."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _finite(x: float) -> float | None:
    """A float for JSON: NaN becomes null."""
    return None if math.isnan(x) else x


def _mean_finite(values: list[float | None]) -> float | None:
    """Mean of the values that are not None (None if there are none)."""
    vals = [v for v in values if v is not None]
    return sum(vals) / len(vals) if vals else None


class Recorder:
    """Writes one run's results folder from its WorldInfo, GroundTruth and Reports.

    With ``resume``, it goes on with the results folder a recorder before it was
    writing (killed or stopped mid-run): metrics.csv, events.jsonl and the TUM files are
    appended to, and a report whose row is already there counts as a repeat.

    Feed it with ``on_world``, ``on_truth`` and ``on_report`` in any order, add events
    with ``event``, finish with ``close`` (also on leaving a ``with`` block).
    ``on_event`` hears of every line written to events.jsonl (its JSON text) and
    ``on_row`` of every metrics row, as they are written. Repeated
    messages (a second WorldInfo, a second truth or report for the same timestep) are
    ignored; a report from or in the frame of a robot the world does not know is counted
    (``unknown_reports``) and logged as an ``unknown_robot`` event. Calls after ``close``
    are ignored.
    """

    def __init__(self, out_dir: Path, on_event: Callable[[str], None] | None = None,
                 on_row: Callable[[Row], None] | None = None, resume: bool = False) -> None:
        self.out_dir = Path(out_dir)
        self._on_event, self._on_row = on_event, on_row
        (self.out_dir / "trajectories").mkdir(parents=True, exist_ok=True)
        (self.out_dir / "maps").mkdir(exist_ok=True)
        metrics = self.out_dir / "metrics.csv"
        kept = _read_rows(metrics) if resume and metrics.exists() else None
        self._mode = "w" if kept is None else "a"
        self._metrics = metrics.open(self._mode, newline="")
        self._csv = csv.writer(self._metrics, lineterminator="\n")
        if kept is None:
            self._csv.writerow(METRICS_COLUMNS)
        self._metrics.flush()
        self._events = (self.out_dir / "events.jsonl").open(self._mode)
        self._tum: dict[int, tuple[TextIO, TextIO]] = {}
        self._tum_last: dict[int, float] = {}  # latest TUM time written per robot
        self._tum_unsorted: set[int] = set()

        self._info: WorldInfo | None = None
        self._index: dict[int, int] = {}  # robot id -> its row in info.starts
        self._truth: dict[int, GroundTruth] = {}  # timesteps still missing reports
        self._truth_seen: set[int] = set()
        self._pending: dict[int, dict[int, Report]] = {}  # t -> sender -> report
        self._origins: dict[tuple[int, int], np.ndarray] = {}  # (robot, t) -> true pose
        self._written: set[tuple[int, int]] = set()  # (robot, t) with a row
        self._rows_at: Counter[int] = Counter()  # rows written per timestep
        self._rows: dict[int, list[Row]] = {}  # per robot, in writing order
        self._final: dict[int, tuple[int, np.ndarray, Report]] = {}  # robot -> t, start, rep
        self._links: set[tuple[int, int]] = set()  # radio links at the latest truth
        self._clock: tuple[int, float] | None = None  # latest truth (timestep, time)
        self._summary: dict[str, Any] | None = None
        self._traffic: dict[str, dict[str, dict[str, dict[str, int]]]] = {}
        self.unknown_reports = 0
        self.duplicates = 0
        for row in kept or []:
            self._keep_row(row)
            self._tum_unsorted.add(row.robot)  # replayed reports may come in any order

    @property
    def rows_written(self) -> int:
        """Number of metrics rows written so far."""
        return len(self._written)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # ------------------------------------------------------------------ inputs

    def on_world(self, info: WorldInfo) -> None:
        """Take the run's description; writes scenario.toml and maps/landmarks.csv."""
        if self._summary is not None or self._info is not None:
            return
        self._info = info
        self._index = {int(k): i for i, k in enumerate(info.robot_ids)}
        (self.out_dir / "scenario.toml").write_text(info.scenario_toml)
        with (self.out_dir / "maps" / "landmarks.csv").open("w", newline="") as f:
            w = csv.writer(f, lineterminator="\n")
            w.writerow(("x", "y"))
            w.writerows([_cell(float(x)), _cell(float(y))] for x, y in info.landmarks)
        pending, self._pending = self._pending, {}
        for t in sorted(pending):
            for rep in pending[t].values():
                self._accept(rep)

    def on_truth(self, gt: GroundTruth) -> None:
        """Take the true state of one timestep; logs radio links that came or went."""
        if self._summary is not None or gt.t in self._truth_seen:
            return
        self._truth_seen.add(gt.t)
        self._truth[gt.t] = gt
        for k, pose in zip(gt.robot_ids.tolist(), gt.poses, strict=True):
            self._origins[(k, gt.t)] = pose  # the origin of frames started at t + 1
        if self._clock is None or gt.t > self._clock[0]:
            self._clock = (gt.t, gt.time)
            self._link_events(gt)
        for rep in self._pending.pop(gt.t, {}).values():
            self._accept(rep)
        for t in [t for t, reps in self._pending.items()
                  if any(frame_origin(r.frame)[1] == gt.t + 1 for r in reps.values())]:
            for rep in self._pending.pop(t).values():  # they waited for this origin
                self._accept(rep)

    def on_report(self, rep: Report) -> None:
        """Take one robot's report; logs the messages it says it rejected."""
        if self._summary is not None:
            return
        if (rep.sender, rep.t) in self._written or rep.sender in self._pending.get(rep.t, {}):
            self.duplicates += 1
            self._write_event("duplicate", rep.time, rep.t, robot=rep.sender)
            return
        self._rejected(rep.rejections, rep.time, rep.t, robot=rep.sender)
        self._accept(rep)

    def on_stats(self, stats: ProcessStats) -> None:
        """Take a process's traffic (for summary.json) and log the messages it rejected."""
        if self._summary is not None:
            return
        name = str(stats.sender) if stats.role == "agent" else stats.role
        self._traffic[name] = traffic_table(stats)
        time, timestep = self._clock if self._clock is not None else (None, None)
        self._rejected(stats.rejections, time, timestep, robot=stats.sender, role=stats.role)

    def event(self, kind: str, *, time: float | None = None, timestep: int | None = None,
              **fields: Any) -> None:
        """Log an event to events.jsonl; ``time`` and ``timestep`` default to those of the
        latest ground truth received (null before any)."""
        if self._summary is not None:
            return
        if self._clock is not None:
            timestep = self._clock[0] if timestep is None else timestep
            time = self._clock[1] if time is None else time
        self._write_event(kind, time, timestep, **fields)

    # ------------------------------------------------------------------ output

    def close(self, wall_s: float | None = None) -> dict[str, Any]:
        """Write the final maps and summary.json, close every file; return the summary.

        Calling it again returns the same summary and writes nothing.
        """
        if self._summary is not None:
            return self._summary
        for k, (_, start, rep) in self._final.items():
            table = np.column_stack([points_to_world(start, rep.map_means),
                                     covs_to_world(start, rep.map_covs)])
            with (self.out_dir / "maps" / f"robot{k}.csv").open("w", newline="") as f:
                w = csv.writer(f, lineterminator="\n")
                w.writerow(MAP_COLUMNS)
                w.writerows([_cell(float(v)) for v in line] for line in table)
        self._metrics.close()
        self._events.close()
        for files in self._tum.values():
            for f in files:
                f.close()
        for k in self._tum_unsorted:
            _sort_tum(self.out_dir / "trajectories" / f"robot{k}.est.tum")
            _sort_tum(self.out_dir / "trajectories" / f"robot{k}.gt.tum")
        # After the TUM files are complete: the frame-fair figures are computed from them.
        self._summary = self._build_summary(wall_s)
        (self.out_dir / "summary.json").write_text(
            json.dumps(self._summary, indent=2, allow_nan=False) + "\n")
        return self._summary

    # ------------------------------------------------------------------ internals

    def _write_event(self, kind: str, time: float | None, timestep: int | None,
                     **fields: Any) -> None:
        record = {"time": time, "timestep": timestep, "kind": kind, **fields}
        line = json.dumps(record, default=_plain)
        self._events.write(line + "\n")
        self._events.flush()
        if self._on_event is not None:
            self._on_event(line)

    def _rejected(self, texts: tuple[str, ...], time: float | None, timestep: int | None,
                  **who: Any) -> None:
        """A ``rejected`` event per ``"sender: reason"`` text."""
        for text in texts:
            peer, sep, reason = text.partition(": ")
            fields: dict[str, Any] = ({"peer": int(peer) if peer.strip().isdigit() else peer,
                                       "reason": reason} if sep else {"reason": text})
            self._write_event("rejected", time, timestep, **who, **fields)

    def _unknown(self, rep: Report, reason: str) -> None:
        self.unknown_reports += 1
        self._write_event("unknown_robot", rep.time, rep.t, robot=rep.sender, frame=rep.frame,
                          reason=reason)

    def _accept(self, rep: Report) -> None:
        """Write the report's row if world info and truth are in, else keep it waiting."""
        if self._info is not None:
            if rep.sender not in self._index:
                self._unknown(rep, f"robot {rep.sender} is not in the world")
                return
            robot, _ = frame_origin(rep.frame)
            if robot not in self._index:
                self._unknown(rep, f"frame {rep.frame} is not a robot of the world")
                return
        gt = self._truth.get(rep.t)
        if self._info is None or gt is None or self._origin(rep.frame) is None:
            self._pending.setdefault(rep.t, {})[rep.sender] = rep
            return
        where = np.flatnonzero(gt.robot_ids == rep.sender)
        if not where.size:
            self._unknown(rep, f"robot {rep.sender} is not in the ground truth")
            return
        self._write_row(self._info, gt, gt.poses[where[0]], bool(gt.valid[where[0]]), rep)

    def _write_row(self, info: WorldInfo, gt: GroundTruth, true_pose: np.ndarray,
                   valid: bool, rep: Report) -> None:
        """One metrics row and its TUM lines; where the true pose is unknown (``valid``
        false) the pose error is left empty and no ground-truth line is written."""
        k, t = rep.sender, rep.t
        start = self._origin(rep.frame)
        assert start is not None
        pose = se2_to_world(start, rep.pose)
        mm = map_metrics(points_to_world(start, rep.map_means), info.landmarks,
                         info.match_gate)
        row = Row(
            timestep=t, time=gt.time, robot=k, method=info.method, mode=rep.mode,
            neighbours=";".join(str(int(j)) for j in rep.nbr_ids),
            map_error=mm.mean_error, map_rmse=mm.rmse,
            pose_error=float(position_error(pose, true_pose)) if valid else math.nan,
            coverage=mm.coverage,
            iterations=rep.iterations, compute_ms=rep.compute_ms, wait_ms=rep.wait_ms,
            bytes_sent=rep.bytes_sent, bytes_recv=rep.bytes_recv, msgs_sent=rep.msgs_sent,
            msgs_recv=rep.msgs_recv, spurious=mm.spurious, frame=rep.frame,
            nees_pose=pose_nees(pose, true_pose, start, rep.pose_cov)
            if valid and rep.pose_cov.shape[0] == 3 else math.nan,
            unfused=rep.unfused, revisits=rep.revisits)
        self._csv.writerow([_cell(v) for v in row])
        self._metrics.flush()
        if self._on_row is not None:
            self._on_row(row)

        est_f, gt_f = self._tum_files(k)
        if gt.time < self._tum_last.get(k, -math.inf):
            self._tum_unsorted.add(k)
        self._tum_last[k] = max(gt.time, self._tum_last.get(k, -math.inf))
        est_f.write(_tum_line(gt.time, pose))
        if valid:
            gt_f.write(_tum_line(gt.time, true_pose))
        est_f.flush()
        gt_f.flush()

        self._keep_row(row)
        if k not in self._final or t > self._final[k][0]:
            self._final[k] = (t, start, rep)
        if self._rows_at[t] >= len(self._index):
            del self._truth[t]  # every robot has its row: the truth is no longer needed

    def _keep_row(self, row: Row) -> None:
        """Count a row written (now, or by the recorder this one resumes)."""
        self._written.add((row.robot, row.timestep))
        self._rows.setdefault(row.robot, []).append(row)
        self._rows_at[row.timestep] += 1

    def resume_from(self) -> int:
        """The first timestep whose rows may be missing: the lowest of the robots'
        newest rows (0 with none)."""
        return min((max(r.timestep for r in rows) for rows in self._rows.values()), default=0)

    def has_row(self, robot: int, t: int) -> bool:
        """Whether robot ``robot``'s row of timestep ``t`` is written."""
        return (robot, t) in self._written

    def _origin(self, frame: int) -> np.ndarray | None:
        """The true pose, in the world, of the origin of a frame (see
        ``protocol.messages.frame_id``): a robot's start pose, or for a robot restarted
        at timestep t0, its true pose at t0 - 1 (None while that truth is not in)."""
        assert self._info is not None
        robot, first_t = frame_origin(frame)
        if first_t == 0:
            return self._info.starts[self._index[robot]]
        return self._origins.get((robot, first_t - 1))

    def _tum_files(self, k: int) -> tuple[TextIO, TextIO]:
        if k not in self._tum:
            d = self.out_dir / "trajectories"
            paths = (d / f"robot{k}.est.tum", d / f"robot{k}.gt.tum")
            if self._mode == "a":
                for path in paths:
                    if path.exists():
                        _cut_partial_line(path)
            self._tum[k] = (paths[0].open(self._mode), paths[1].open(self._mode))
        return self._tum[k]

    def _link_events(self, gt: GroundTruth) -> None:
        """Log ``join``/``leave`` for links present now but not at the previous truth, and
        the reverse (no links before the first truth)."""
        strength = np.maximum(gt.links, gt.links.T)
        a, b = np.nonzero(np.triu(strength > 0, k=1))
        ids = gt.robot_ids
        now: dict[tuple[int, int], float] = {}
        for i, j in zip(a, b, strict=True):
            pair = (int(min(ids[i], ids[j])), int(max(ids[i], ids[j])))
            now[pair] = float(strength[i, j])
        for pair in sorted(now.keys() - self._links):
            self._write_event("join", gt.time, gt.t, robots=list(pair), strength=now[pair])
        for pair in sorted(self._links - now.keys()):
            self._write_event("leave", gt.time, gt.t, robots=list(pair))
        self._links = set(now)

    def _aligned_error(self, k: int) -> float | None:
        """Map error of robot k's final map after the best rigid alignment."""
        if k not in self._final or self._info is None:
            return None
        _, start, rep = self._final[k]
        return _finite(aligned_map_error(points_to_world(start, rep.map_means),
                                         self._info.landmarks, self._info.match_gate))

    def _trajectory_figures(self, k: int, rows: list[Row]) -> dict[str, Any]:
        """Robot k's frame-fair figures (``cslam.fairness.trajectory_figures``) from its
        TUM files, and the timestep of its last frame change (None if it never changed)."""
        rows = sorted(rows, key=lambda r: r.timestep)
        times = np.array([r.time for r in rows], dtype=float)
        frames = np.array([r.frame for r in rows], dtype=np.int64)
        d = self.out_dir / "trajectories"
        est = _poses_at(_read_tum(d / f"robot{k}.est.tum"), times)
        ref = _poses_at(_read_tum(d / f"robot{k}.gt.tum"), times)
        figures: dict[str, Any] = {name: _finite(v) for name, v in
                                   trajectory_figures(times, est, ref, frames).items()}
        seg = frame_segments(frames)
        changed = seg.size and seg[-1]  # the frame changed at least once
        figures["last_frame_change_step"] = (
            rows[int(np.argmax(seg == seg[-1]))].timestep if changed else None)
        return figures

    def _nees(self, k: int, rows: list[Row]) -> dict[str, float | None]:
        """Robot k's pose NEES (mean over its timesteps, fraction in the 95% band of 3
        degrees of freedom) and that of its final map's matched landmarks (2 each),
        mapped to the world as the map error is: from the true origin of its frame, not
        aligned."""
        pose = summarise(np.array([r.nees_pose for r in rows]), 3)
        marks = (math.nan, math.nan)
        if k in self._final and self._info is not None:
            _, start, rep = self._final[k]
            if rep.map_mix_covs.shape[0]:
                est = points_to_world(start, rep.map_means)
                ei, ti = match_landmarks(est, self._info.landmarks, self._info.match_gate)
                covs = unique_to_matrix(covs_to_world(start, rep.map_mix_covs[ei]))
                marks = summarise(nees(est[ei] - self._info.landmarks[ti], covs), 2)
        return {"nees_pose": _finite(pose[0]), "nees_pose_in95": _finite(pose[1]),
                "nees_landmarks": _finite(marks[0]), "nees_landmarks_in95": _finite(marks[1])}

    def _build_summary(self, wall_s: float | None) -> dict[str, Any]:
        info = self._info  # rows exist only once the world info is in
        n_landmarks = len(info.landmarks) if info is not None else 0
        ids = [int(k) for k in info.robot_ids] if info is not None else []
        robots: dict[str, dict[str, Any]] = {}
        for k in sorted(set(ids) | self._rows.keys()):
            rows = self._rows.get(k, [])
            last = max(rows, key=lambda r: r.timestep) if rows else None
            full = [r.timestep for r in rows if r.coverage == n_landmarks]
            sent = sum(r.bytes_sent for r in rows)
            recv = sum(r.bytes_recv for r in rows)
            robots[str(k)] = {
                "map_error_m": _finite(last.map_error) if last else None,
                "map_rmse_m": _finite(last.map_rmse) if last else None,
                "map_error_aligned_m": self._aligned_error(k),
                "ate_rmse_m": _finite(ate_rmse(np.array([r.pose_error for r in rows]))),
                "coverage": last.coverage if last else None,
                "full_coverage_step": min(full) if full else None,
                "compute_ms_median": statistics.median(r.compute_ms for r in rows)
                if rows else None,
                "wait_ms_median": statistics.median(r.wait_ms for r in rows) if rows else None,
                "bytes_sent": sent,
                "bytes_recv": recv,
                "spurious": last.spurious if last else None,
                "bytes_per_step": (sent + recv) / len(rows) if rows else None,
                **self._trajectory_figures(k, rows),
                **self._nees(k, rows),
            }
        per = list(robots.values())
        totals: dict[str, Any] = {
            "map_error_m": _mean_finite([r["map_error_m"] for r in per]),
            "map_rmse_m": _mean_finite([r["map_rmse_m"] for r in per]),
            "map_error_aligned_m": _mean_finite([r["map_error_aligned_m"] for r in per]),
            "ate_rmse_m": _mean_finite([r["ate_rmse_m"] for r in per]),
            "coverage": _mean_finite([r["coverage"] for r in per]),
            **{key: _mean_finite([r[key] for r in per]) for key in MEAN_FIGURES},
            "bytes_sent": sum(r["bytes_sent"] for r in per),
            "bytes_recv": sum(r["bytes_recv"] for r in per),
            "steps": len(self._rows_at),
            "rows": self.rows_written,
            "unknown_reports": self.unknown_reports,
            "duplicate_reports": self.duplicates,
            "unmatched_reports": sum(len(v) for v in self._pending.values()),
        }
        if wall_s is not None:
            totals["wall_s"] = float(wall_s)
        summary = {
            "method": info.method if info else None,
            "iterations": info.iterations if info else None,
            "seed": info.seed if info else None,
            "steps": info.steps if info else None,
            "robots": robots,
            "totals": totals,
        }
        if self._traffic:
            summary["traffic"] = self._traffic
        return summary
