"""Tests of cslam.recorder and cslam.summary on a hand-built run of two robots.

The world: robot 1 starts at (10, 20, pi/2), robot 2 at (50, 50, 0); true landmarks
L0 = (10, 25), L1 = (5, 20), L2 = (50, 53); match gate 5 m. Robot 1 reports t = 0, 1, 2
in its own frame; robot 2 reports t = 0 in its own frame, then t = 1 in robot 1's frame
(a merge) and never reports t = 2. Every expected number below is computed by hand from
these values.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from rich.console import Console

from cslam.recorder import METRICS_COLUMNS, Recorder
from cslam.summary import human_bytes, summary_table
from protocol.messages import GroundTruth, Report, WorldInfo

HALF_PI = math.pi / 2
HEADER = ("timestep,time,robot,method,mode,neighbours,map_error,map_rmse,pose_error,"
          "coverage,iterations,compute_ms,wait_ms,bytes_sent,bytes_recv,msgs_sent,"
          "msgs_recv,spurious,frame,nees_pose,unfused,revisits")
TOML = 'name = "hand"\nseed = 7\n\n[[robots]]\nid = 1\n'


def world_info(robot_ids: Sequence[int] = (1, 2)) -> WorldInfo:
    starts = {1: [10.0, 20.0, HALF_PI], 2: [50.0, 50.0, 0.0], 3: [0.0, 0.0, 0.0]}
    return WorldInfo(
        run="r", sender=0, scenario="hand", scenario_toml=TOML, method="posterior",
        iterations=5, seed=7, steps=3, robot_ids=np.array(robot_ids, dtype="<i4"),
        starts=np.array([starts[k] for k in robot_ids], dtype="<f8"),
        landmarks=np.array([[10.0, 25.0], [5.0, 20.0], [50.0, 53.0]], dtype="<f8"),
        match_gate=5.0)


def truth(t: int, poses: Sequence[Sequence[float]], link: float = 0.0,
          robot_ids: Sequence[int] = (1, 2)) -> GroundTruth:
    k = len(robot_ids)
    links = np.full((k, k), link) * (1 - np.eye(k))
    return GroundTruth(run="r", sender=0, t=t, time=0.2 * t,
                       robot_ids=np.array(robot_ids, dtype="<i4"),
                       poses=np.array(poses, dtype="<f8"), links=links,
                       detects=np.zeros((k, k), dtype=bool), valid=np.ones(k, bool),
                       final=False)


def report(sender: int, t: int, pose: Sequence[float], *, frame: int | None = None,
           means: Sequence[Sequence[float]] = (), covs: Sequence[Sequence[float]] | None = None,
           nbrs: Sequence[int] = (), mode: str = "single", iterations: int = 0,
           compute_ms: float = 1.0, wait_ms: float = 0.0, bytes_sent: int = 0,
           bytes_recv: int = 0, msgs: int = 0, rejections: Sequence[str] = ()) -> Report:
    m = np.array(means, dtype="<f8").reshape(-1, 2)
    c = (np.tile([1.0, 0.0, 1.0], (len(m), 1)) if covs is None
         else np.array(covs, dtype="<f8").reshape(-1, 3))
    return Report(
        run="r", sender=sender, t=t, time=0.2 * t, mode=mode, frame=frame or sender,
        transform=np.zeros(3), pose=np.array(pose, dtype="<f8"), map_means=m, map_covs=c,
        map_labels=np.arange(len(m), dtype="<i8"), nbr_ids=np.array(nbrs, dtype="<i4"),
        nbr_types=np.ones(len(nbrs), dtype="|i1"), nbr_strength=np.full(len(nbrs), 0.8),
        iterations=iterations, compute_ms=compute_ms, wait_ms=wait_ms,
        bytes_sent=bytes_sent, bytes_recv=bytes_recv, msgs_sent=msgs, msgs_recv=msgs,
        peer_ids=np.empty(0, dtype="<i4"), peer_bytes_sent=np.empty(0, dtype="<i8"),
        peer_bytes_recv=np.empty(0, dtype="<i8"), rejected=len(rejections),
        rejections=tuple(rejections))


TRUTHS = {
    0: truth(0, [[10.0, 20.0, HALF_PI], [50.0, 50.0, 0.0]]),
    1: truth(1, [[10.0, 24.0, HALF_PI], [50.0, 50.0, 0.0]], link=0.8),
    2: truth(2, [[13.0, 29.0, HALF_PI], [50.0, 50.0, 0.0]]),
}
# Robot 1's map at t = 0, 1, local frame: (5, 0) -> L0 exactly, (0, 1) -> (9, 20), 4 m from
# L1, (0, -30) -> (40, 20), spurious.
MAP_1 = [[5.0, 0.0], [0.0, 1.0], [0.0, -30.0]]
REPORTS = {
    (1, 0): report(1, 0, [0.0, 0.0, 0.0], means=MAP_1, compute_ms=1.0, wait_ms=0.0),
    (1, 1): report(1, 1, [1.0, 0.0, 0.0], means=MAP_1, mode="multi", nbrs=[2],
                   iterations=3, compute_ms=2.0, wait_ms=0.5, bytes_sent=1500,
                   bytes_recv=200, msgs=2),
    # t = 2: (5.3, 0) -> (10, 25.3), 0.3 m from L0; (0, 5) -> L1; (33, -40) -> L2.
    (1, 2): report(1, 2, [5.0, 0.0, 0.0], means=[[5.3, 0.0], [0.0, 5.0], [33.0, -40.0]],
                   covs=[[4.0, 0.0, 1.0], [1.0, 0.0, 1.0], [1.0, 0.0, 1.0]],
                   compute_ms=3.0, wait_ms=1.0),
    (2, 0): report(2, 0, [0.0, 0.0, 0.0], compute_ms=4.0),
    # In robot 1's frame: pose -> (50, 54, 0) in the world; (33, -40) -> L2.
    (2, 1): report(2, 1, [34.0, -40.0, -HALF_PI], frame=1, means=[[33.0, -40.0]],
                   covs=[[2.0, 0.5, 1.0]], nbrs=[1], mode="multi", iterations=3,
                   compute_ms=6.0, bytes_sent=200, bytes_recv=1500, msgs=2,
                   rejections=["1: bad shape"]),
}
# (timestep, robot) -> map_error, map_rmse, pose_error, coverage, spurious
EXPECTED = {
    (0, 1): (2.0, math.sqrt(8.0), 0.0, 2, 1),
    (1, 1): (2.0, math.sqrt(8.0), 3.0, 2, 1),
    (2, 1): (0.1, math.sqrt(0.03), 5.0, 3, 0),
    (0, 2): (math.nan, math.nan, 0.0, 0, 0),
    (1, 2): (0.0, 0.0, 4.0, 1, 0),
}


def read_rows(out: Path) -> list[dict[str, str]]:
    with (out / "metrics.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def feed_in_order(rec: Recorder) -> None:
    rec.on_world(world_info())
    for t, gt in TRUTHS.items():
        rec.on_truth(gt)
        for (_, tt), rep in REPORTS.items():
            if tt == t:
                rec.on_report(rep)


@pytest.fixture
def recorded(tmp_path: Path) -> tuple[Path, dict]:
    rec = Recorder(tmp_path / "out")
    feed_in_order(rec)
    rec.event("drop", link=[1, 2], np_value=np.int64(3))
    return tmp_path / "out", rec.close(wall_s=1.5)


def test_every_file_is_written(recorded: tuple[Path, dict]) -> None:
    out, _ = recorded
    for name in ("scenario.toml", "metrics.csv", "events.jsonl", "summary.json",
                 "maps/landmarks.csv", "maps/robot1.csv", "maps/robot2.csv",
                 "trajectories/robot1.est.tum", "trajectories/robot1.gt.tum",
                 "trajectories/robot2.est.tum", "trajectories/robot2.gt.tum"):
        assert (out / name).is_file(), name
    assert (out / "scenario.toml").read_text() == TOML
    assert (out / "maps/landmarks.csv").read_text() == "x,y\n10,25\n5,20\n50,53\n"


def test_metrics_csv_header_and_values(recorded: tuple[Path, dict]) -> None:
    out, _ = recorded
    assert (out / "metrics.csv").read_text().splitlines()[0] == HEADER
    assert ",".join(METRICS_COLUMNS) == HEADER
    rows = read_rows(out)
    assert [(int(r["timestep"]), int(r["robot"])) for r in rows] == [
        (0, 1), (0, 2), (1, 1), (1, 2), (2, 1)]
    for r in rows:
        key = (int(r["timestep"]), int(r["robot"]))
        map_error, map_rmse, pose_error, coverage, spurious = EXPECTED[key]
        for name, want in (("map_error", map_error), ("map_rmse", map_rmse),
                           ("pose_error", pose_error)):
            if math.isnan(want):
                assert r[name] == "", (key, name)  # NaN is an empty cell
            else:
                assert float(r[name]) == pytest.approx(want, abs=1e-6), (key, name)
        assert int(r["coverage"]) == coverage and int(r["spurious"]) == spurious
        assert float(r["time"]) == pytest.approx(0.2 * key[0])
        assert r["method"] == "posterior"
    by_key = {(int(r["timestep"]), int(r["robot"])): r for r in rows}
    r = by_key[(1, 2)]
    assert (r["mode"], r["neighbours"], r["frame"], r["iterations"]) == ("multi", "1", "1", "3")
    assert (r["bytes_sent"], r["bytes_recv"], r["msgs_sent"], r["msgs_recv"]) == (
        "200", "1500", "2", "2")
    assert (r["compute_ms"], r["wait_ms"]) == ("6", "0")
    r = by_key[(0, 1)]
    assert (r["mode"], r["neighbours"], r["frame"]) == ("single", "", "1")


def test_neighbours_are_joined_with_semicolons(tmp_path: Path) -> None:
    with Recorder(tmp_path) as rec:
        rec.on_world(world_info((1, 2, 3)))
        rec.on_truth(truth(0, [[10.0, 20.0, 0.0], [50.0, 50.0, 0.0], [0.0, 0.0, 0.0]],
                           robot_ids=(1, 2, 3)))
        rec.on_report(report(1, 0, [0.0, 0.0, 0.0], nbrs=[3, 2]))
        assert read_rows(tmp_path)[0]["neighbours"] == "3;2"


def test_tum_trajectories(recorded: tuple[Path, dict]) -> None:
    out, _ = recorded
    for k in (1, 2):
        for kind in ("est", "gt"):
            for line in (out / f"trajectories/robot{k}.{kind}.tum").read_text().splitlines():
                assert len(line.split(" ")) == 8
                [float(v) for v in line.split(" ")]
    est1 = np.loadtxt(out / "trajectories/robot1.est.tum", ndmin=2)
    gt1 = np.loadtxt(out / "trajectories/robot1.gt.tum", ndmin=2)
    est2 = np.loadtxt(out / "trajectories/robot2.est.tum", ndmin=2)
    gt2 = np.loadtxt(out / "trajectories/robot2.gt.tum", ndmin=2)
    q = math.sqrt(0.5)  # yaw pi/2: qz = sin(pi/4), qw = cos(pi/4)
    np.testing.assert_allclose(est1, [[0.0, 10, 20, 0, 0, 0, q, q],
                                      [0.2, 10, 21, 0, 0, 0, q, q],
                                      [0.4, 10, 25, 0, 0, 0, q, q]], atol=1e-6)
    np.testing.assert_allclose(gt1[:, :3], [[0.0, 10, 20], [0.2, 10, 24], [0.4, 13, 29]])
    np.testing.assert_allclose(est2, [[0.0, 50, 50, 0, 0, 0, 0, 1],
                                      [0.2, 50, 54, 0, 0, 0, 0, 1]], atol=1e-6)
    np.testing.assert_allclose(gt2[:, 1:3], [[50, 50], [50, 50]])
    for traj in (est1, gt1, est2, gt2):
        np.testing.assert_allclose(np.linalg.norm(traj[:, 4:], axis=1), 1.0)


def test_tum_yaw_round_trips(tmp_path: Path) -> None:
    with Recorder(tmp_path) as rec:
        rec.on_world(world_info())
        rec.on_truth(truth(0, [[10.0, 20.0, -2.0], [50.0, 50.0, 3.0]]))
        rec.on_report(report(1, 0, [0.0, 0.0, 0.5]))  # world yaw pi/2 + 0.5
    row = np.loadtxt(tmp_path / "trajectories/robot1.est.tum")
    assert 2 * math.atan2(row[6], row[7]) == pytest.approx(HALF_PI + 0.5, abs=1e-8)
    row = np.loadtxt(tmp_path / "trajectories/robot1.gt.tum")
    assert 2 * math.atan2(row[6], row[7]) == pytest.approx(-2.0, abs=1e-8)


def test_final_maps_in_world_frame(recorded: tuple[Path, dict]) -> None:
    out, _ = recorded
    text = (out / "maps/robot1.csv").read_text().splitlines()
    assert text[0] == "x,y,sxx,sxy,syy"
    m1 = np.loadtxt(out / "maps/robot1.csv", delimiter=",", skiprows=1, ndmin=2)
    # robot 1's last map (t = 2); its frame turns by pi/2, which swaps sxx and syy
    np.testing.assert_allclose(m1, [[10.0, 25.3, 1, 0, 4], [5, 20, 1, 0, 1],
                                    [50, 53, 1, 0, 1]], atol=1e-9)
    m2 = np.loadtxt(out / "maps/robot2.csv", delimiter=",", skiprows=1, ndmin=2)
    # robot 2's last map is in robot 1's frame: [[2, .5], [.5, 1]] turns into [[1, -.5], [-.5, 2]]
    np.testing.assert_allclose(m2, [[50.0, 53.0, 1.0, -0.5, 2.0]], atol=1e-9)


def test_events(recorded: tuple[Path, dict]) -> None:
    out, _ = recorded
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    for e in events:
        assert {"time", "timestep", "kind"} <= e.keys()
    assert [(e["kind"], e["timestep"]) for e in events] == [
        ("join", 1), ("rejected", 1), ("leave", 2), ("drop", 2)]
    join, rejected, leave, drop = events
    assert join["robots"] == [1, 2] and join["strength"] == pytest.approx(0.8)
    assert join["time"] == pytest.approx(0.2)
    assert leave["robots"] == [1, 2]
    assert (rejected["robot"], rejected["peer"], rejected["reason"]) == (2, 1, "bad shape")
    # a caller's event takes the clock of the latest truth, and numpy values become JSON
    assert drop["time"] == pytest.approx(0.4)
    assert drop["link"] == [1, 2] and drop["np_value"] == 3


def test_links_present_at_the_first_truth_are_joins(tmp_path: Path) -> None:
    with Recorder(tmp_path) as rec:
        rec.on_truth(truth(0, [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], link=0.5))
        rec.on_truth(truth(1, [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], link=0.4))  # still linked
        rec.event("note", timestep=9, time=1.8, text="explicit clock")
    events = [json.loads(line) for line in (tmp_path / "events.jsonl").read_text().splitlines()]
    assert [(e["kind"], e["timestep"]) for e in events] == [("join", 0), ("note", 9)]
    assert events[1]["time"] == 1.8 and events[1]["text"] == "explicit clock"


def test_summary(recorded: tuple[Path, dict]) -> None:
    out, summary = recorded
    assert json.loads((out / "summary.json").read_text()) == summary
    assert list(summary) == ["method", "iterations", "seed", "steps", "robots", "totals"]
    assert (summary["method"], summary["iterations"], summary["seed"], summary["steps"]) == (
        "posterior", 5, 7, 3)
    r1, r2 = dict(summary["robots"]["1"]), dict(summary["robots"]["2"])
    assert list(r1) == ["map_error_m", "map_rmse_m", "map_error_aligned_m", "ate_rmse_m",
                        "coverage", "full_coverage_step", "compute_ms_median",
                        "wait_ms_median", "bytes_sent", "bytes_recv", "spurious",
                        "bytes_per_step", "ate_aligned_m", "ate_aligned_run_m",
                        "rpe_trans_1s_m", "rpe_rot_1s_deg", "rpe_trans_10s_m",
                        "rpe_rot_10s_deg", "last_frame_change_step", "nees_pose",
                        "nees_pose_in95", "nees_landmarks", "nees_landmarks_in95"]
    # The reports carry no mixture covariances: no NEES.
    nees_none = {"nees_pose": None, "nees_pose_in95": None, "nees_landmarks": None,
                 "nees_landmarks_in95": None}
    assert {k: r1.pop(k) for k in nees_none} == {k: r2.pop(k) for k in nees_none} == nees_none
    # Robot 1 never changed frame: both aligned ATEs are the fit of its 3 positions,
    # (10, 20), (10, 21), (10, 25) to (10, 20), (10, 24), (13, 29) (centred sums of
    # squares 14 and 140/3, cross terms -9 and 23). Robot 2 changed frame at t = 1, its
    # last row: one position is too few after it; over the run, two estimates 4 m apart
    # fit to one true position are 2 m off each. 0.2 s of run: no RPE pairs.
    ate_1 = math.sqrt((14 + 140 / 3 - 2 * math.sqrt(9**2 + 23**2)) / 3)
    fair_1 = {"ate_aligned_m": ate_1, "ate_aligned_run_m": ate_1, "rpe_trans_1s_m": None,
              "rpe_rot_1s_deg": None, "rpe_trans_10s_m": None, "rpe_rot_10s_deg": None,
              "last_frame_change_step": None}
    fair_2 = {**fair_1, "ate_aligned_m": None, "ate_aligned_run_m": 2.0,
              "last_frame_change_step": 1}
    assert {k: r1.pop(k) for k in fair_1} == pytest.approx(fair_1, abs=1e-9)
    assert {k: r2.pop(k) for k in fair_2} == pytest.approx(fair_2, abs=1e-9)
    # Three matches: the aligned mean error is at most the (unaligned) RMSE, since a
    # least-squares alignment can only lower the RMSE; one match: none.
    assert 0.0 <= r1.pop("map_error_aligned_m") <= r1["map_rmse_m"]
    assert r2.pop("map_error_aligned_m") is None
    assert r1 == pytest.approx({
        "map_error_m": 0.1, "map_rmse_m": math.sqrt(0.03), "ate_rmse_m": math.sqrt(34 / 3),
        "coverage": 3, "full_coverage_step": 2, "compute_ms_median": 2.0,
        "wait_ms_median": 0.5, "bytes_sent": 1500, "bytes_recv": 200, "spurious": 0,
        "bytes_per_step": 1700 / 3})
    assert r2 == pytest.approx({
        "map_error_m": 0.0, "map_rmse_m": 0.0, "ate_rmse_m": math.sqrt(8.0), "coverage": 1,
        "full_coverage_step": None, "compute_ms_median": 5.0, "wait_ms_median": 0.0,
        "bytes_sent": 200, "bytes_recv": 1500, "spurious": 0, "bytes_per_step": 850.0},
        abs=1e-9)
    t = dict(summary["totals"])
    assert t.pop("map_error_aligned_m") == pytest.approx(summary["robots"]["1"][
        "map_error_aligned_m"])
    assert t == pytest.approx({
        "map_error_m": 0.05, "map_rmse_m": math.sqrt(0.03) / 2,
        "ate_rmse_m": (math.sqrt(34 / 3) + math.sqrt(8)) / 2, "coverage": 2.0,
        "spurious": 0.0, "ate_aligned_m": ate_1, "ate_aligned_run_m": (ate_1 + 2.0) / 2,
        "rpe_trans_1s_m": None, "rpe_rot_1s_deg": None, "rpe_trans_10s_m": None,
        "rpe_rot_10s_deg": None, **dict.fromkeys(
            ("nees_pose", "nees_pose_in95", "nees_landmarks", "nees_landmarks_in95")),
        "bytes_sent": 1700, "bytes_recv": 1700, "steps": 3, "rows": 5, "unknown_reports": 0,
        "duplicate_reports": 0, "unmatched_reports": 0, "wall_s": 1.5}, abs=1e-9)


def test_out_of_order_arrival_gives_the_same_rows(tmp_path: Path,
                                                  recorded: tuple[Path, dict]) -> None:
    in_order, summary = recorded
    rec = Recorder(tmp_path / "shuffled")
    steps = [  # (message, rows written after it)
        (REPORTS[1, 0], 0),  # before the world info and the truth
        (TRUTHS[0], 0),
        ("world", 1),
        (REPORTS[1, 2], 1),
        (TRUTHS[2], 2),
        (TRUTHS[1], 2),
        (REPORTS[2, 0], 3),
        (REPORTS[1, 1], 4),  # robot 1's t = 1 after its t = 2
        (REPORTS[2, 1], 5),
    ]
    for msg, rows in steps:
        if msg == "world":
            rec.on_world(world_info())
        elif isinstance(msg, GroundTruth):
            rec.on_truth(msg)
        else:
            rec.on_report(msg)
        assert rec.rows_written == rows
    got = rec.close(wall_s=1.5)

    def key(r: dict[str, str]) -> tuple[int, int]:
        return int(r["timestep"]), int(r["robot"])

    shuffled_rows = read_rows(tmp_path / "shuffled")
    assert [key(r) for r in shuffled_rows] == [(0, 1), (2, 1), (0, 2), (1, 1), (1, 2)]
    assert sorted(shuffled_rows, key=key) == sorted(read_rows(in_order), key=key)
    assert got["robots"] == summary["robots"]
    # the final map is the latest timestep's, not the last to arrive
    assert ((tmp_path / "shuffled/maps/robot1.csv").read_text()
            == (in_order / "maps/robot1.csv").read_text())
    # links are diffed against the newest truth only: the late truth of t = 1 neither
    # logs a join nor moves the clock back
    rec_events = (tmp_path / "shuffled/events.jsonl").read_text()
    assert '"join"' not in rec_events and '"leave"' not in rec_events
    # the TUM files are in time order on close, whatever the arrival order
    for kind in ("est", "gt"):
        assert ((tmp_path / f"shuffled/trajectories/robot1.{kind}.tum").read_text()
                == (in_order / f"trajectories/robot1.{kind}.tum").read_text())


def test_rows_are_on_disk_before_close(tmp_path: Path) -> None:
    rec = Recorder(tmp_path)
    assert (tmp_path / "metrics.csv").read_text() == HEADER + "\n"
    rec.on_world(world_info())
    rec.on_truth(TRUTHS[0])
    rec.on_report(REPORTS[1, 0])
    rows = read_rows(tmp_path)
    assert len(rows) == 1 and rows[0]["robot"] == "1"
    assert len((tmp_path / "trajectories/robot1.est.tum").read_text().splitlines()) == 1
    assert len((tmp_path / "trajectories/robot1.gt.tum").read_text().splitlines()) == 1
    rec.on_truth(TRUTHS[1])
    assert '"kind": "join"' in (tmp_path / "events.jsonl").read_text()
    rec.on_report(REPORTS[2, 0])
    assert len(read_rows(tmp_path)) == 2
    assert not (tmp_path / "summary.json").exists()
    rec.close()
    assert (tmp_path / "summary.json").exists()


def test_unknown_robots_and_frames_do_not_crash(tmp_path: Path) -> None:
    rec = Recorder(tmp_path)
    rec.on_report(report(9, 0, [0.0, 0.0, 0.0]))  # unknown, but not known to be yet
    rec.on_world(world_info())
    assert rec.unknown_reports == 1
    rec.on_report(report(1, 0, [0.0, 0.0, 0.0], frame=7))
    rec.on_truth(truth(1, [[0.0, 0.0, 0.0]], robot_ids=(1,)))  # robot 2 missing
    rec.on_report(report(2, 1, [0.0, 0.0, 0.0]))
    assert rec.unknown_reports == 3
    assert rec.rows_written == 0
    summary = rec.close()
    assert summary["totals"]["unknown_reports"] == 3
    events = [json.loads(line) for line in (tmp_path / "events.jsonl").read_text().splitlines()]
    assert [(e["kind"], e["robot"]) for e in events] == [
        ("unknown_robot", 9), ("unknown_robot", 1), ("unknown_robot", 2)]
    assert "frame 7" in events[1]["reason"]
    assert "ground truth" in events[2]["reason"]


def test_duplicates_and_calls_after_close_are_ignored(tmp_path: Path) -> None:
    rec = Recorder(tmp_path)
    feed_in_order(rec)
    rec.on_report(REPORTS[1, 0])
    rec.on_truth(TRUTHS[0])
    rec.on_world(world_info((1,)))
    assert rec.rows_written == 5 and rec.duplicates == 1
    first = rec.close(wall_s=2.0)
    rec.on_report(report(2, 2, [0.0, 0.0, 0.0]))
    rec.event("late")
    assert rec.close(wall_s=99.0) is first
    assert first["totals"]["wall_s"] == 2.0 and first["totals"]["duplicate_reports"] == 1
    assert len(read_rows(tmp_path)) == 5
    assert '"late"' not in (tmp_path / "events.jsonl").read_text()


def test_close_with_no_rows_writes_valid_json(tmp_path: Path) -> None:
    rec = Recorder(tmp_path)
    rec.on_world(world_info())
    rec.on_report(REPORTS[1, 0])  # its truth never comes
    summary = rec.close()
    assert json.loads((tmp_path / "summary.json").read_text()) == summary
    assert summary["robots"]["1"]["map_error_m"] is None
    assert summary["robots"]["2"]["bytes_sent"] == 0
    assert summary["totals"]["map_error_m"] is None
    assert summary["totals"]["steps"] == 0 and summary["totals"]["unmatched_reports"] == 1
    assert "wall_s" not in summary["totals"]


def test_summary_table(recorded: tuple[Path, dict]) -> None:
    _, summary = recorded
    console = Console(record=True, width=200)
    console.print(summary_table(summary))
    text = console.export_text()
    lines = {line.split("│")[1].strip(): line for line in text.splitlines()
             if line.count("│") > 2}
    cells1 = [c.strip() for c in lines["1"].split("│")[2:-1]]
    assert cells1 == ["0.100", "0.173", "3.367", "1.938", "3", "2", "2.0", "0.5", "1.5 kB",
                      "200 B"]
    cells2 = [c.strip() for c in lines["2"].split("│")[2:-1]]
    assert cells2[:6] == ["0.000", "0.000", "2.828", "-", "1", "-"]
    totals = [c.strip() for c in lines["mean / total"].split("│")[2:-1]]
    assert totals[0] == "0.050" and totals[-2:] == ["1.7 kB", "1.7 kB"]


def test_human_bytes() -> None:
    assert [human_bytes(n) for n in (None, 0, 999, 1000, 1_500_000, 2.5e12, 7e15)] == [
        "-", "0 B", "999 B", "1.0 kB", "1.5 MB", "2.5 TB", "7000.0 TB"]


def test_rejections_that_do_not_name_a_robot(tmp_path: Path) -> None:
    with Recorder(tmp_path) as rec:
        rec.on_report(report(1, 4, [0.0, 0.0, 0.0], rejections=["x: too large", "garbled"]))
    events = [json.loads(line) for line in (tmp_path / "events.jsonl").read_text().splitlines()]
    assert events == [
        {"time": pytest.approx(0.8), "timestep": 4, "kind": "rejected", "robot": 1,
         "peer": "x", "reason": "too large"},
        {"time": pytest.approx(0.8), "timestep": 4, "kind": "rejected", "robot": 1,
         "reason": "garbled"}]


def test_rows_without_ground_truth_have_no_pose_error_and_no_truth_line(
        tmp_path: Path) -> None:
    with Recorder(tmp_path) as rec:
        rec.on_world(world_info())
        for t in range(3):
            gt = truth(t, [[10.0 + t, 20.0, 0.0], [50.0, 50.0, 0.0]])
            if t == 1:  # robot 1's motion capture lost it
                gt = replace(gt, valid=np.array([False, True]))
            rec.on_truth(gt)
            rec.on_report(report(1, t, [0.0, 0.0, 0.0]))
            rec.on_report(report(2, t, [0.0, 0.0, 0.0]))
        summary = rec.close()
    rows = [r for r in csv.DictReader((tmp_path / "metrics.csv").open()) if r["robot"] == "1"]
    assert [r["pose_error"] == "" for r in rows] == [False, True, False]
    assert len((tmp_path / "trajectories/robot1.gt.tum").read_text().splitlines()) == 2
    assert len((tmp_path / "trajectories/robot1.est.tum").read_text().splitlines()) == 3
    errors = [float(r["pose_error"]) for r in rows if r["pose_error"]]
    assert summary["robots"]["1"]["ate_rmse_m"] == pytest.approx(
        math.sqrt(np.mean(np.square(errors))))


def test_a_report_in_the_fresh_frame_of_a_restarted_robot_is_mapped_from_its_restart(
        tmp_path: Path) -> None:
    """Robot 2 started again at timestep 2: its frame's origin is its true pose at 1."""
    from protocol.messages import frame_id

    with Recorder(tmp_path) as rec:
        rec.on_world(world_info())
        rec.on_truth(truth(1, [[10.0, 24.0, HALF_PI], [40.0, 30.0, HALF_PI]]))
        rep = report(2, 2, [1.0, 0.0, 0.0], frame=frame_id(2, 2))
        rec.on_report(rep)  # waits for the truth of 2
        assert rec.rows_written == 0
        rec.on_truth(truth(2, [[13.0, 29.0, HALF_PI], [40.0, 31.0, HALF_PI]]))
    (row,) = read_rows(tmp_path)
    assert int(row["frame"]) == frame_id(2, 2)
    # (1, 0) in a frame at (40, 30) facing +y is (40, 31): exactly the true pose
    assert float(row["pose_error"]) == pytest.approx(0.0, abs=1e-9)


def test_a_resumed_recorder_appends_and_writes_no_row_twice(tmp_path: Path) -> None:
    first = Recorder(tmp_path)
    first.on_world(world_info())
    for t in (0, 1):
        first.on_truth(TRUTHS[t])
        first.on_report(report(1, t, [0.0, 0.0, 0.0]))
    first._metrics.write("2,0.4,1,posterior,sin")  # killed in the middle of a row
    first._tum[1][0].write("0.400000 10.0")  # and of a TUM line
    for f in (first._metrics, first._events, *first._tum[1]):
        f.close()  # as the kernel does for a killed process
    with Recorder(tmp_path, resume=True) as again:
        assert again.rows_written == 2 and again.resume_from() == 1
        again.on_world(world_info())
        for t in (1, 2):
            again.on_truth(TRUTHS[t])
            again.on_report(report(1, t, [0.0, 0.0, 0.0]))  # t = 1: a repeat
        summary = again.close()
    steps = [int(r["timestep"]) for r in read_rows(tmp_path)]
    assert steps == [0, 1, 2]
    assert summary["totals"]["rows"] == 3 and summary["totals"]["duplicate_reports"] == 1
    lines = (tmp_path / "metrics.csv").read_text().splitlines()
    assert lines[0] == HEADER and len(lines) == 4
    # The figures computed from the TUM files cover the rows from before the resume.
    with Recorder(tmp_path / "whole") as whole:
        whole.on_world(world_info())
        for t in (0, 1, 2):
            whole.on_truth(TRUTHS[t])
            whole.on_report(report(1, t, [0.0, 0.0, 0.0]))
    for kind in ("est", "gt"):
        assert ((tmp_path / f"trajectories/robot1.{kind}.tum").read_text()
                == (tmp_path / f"whole/trajectories/robot1.{kind}.tum").read_text())
    assert summary["robots"]["1"]["ate_aligned_m"] == pytest.approx(
        whole.close()["robots"]["1"]["ate_aligned_m"])
    assert summary["robots"]["1"]["ate_aligned_m"] > 0.1


def test_nees_of_the_pose_per_row_and_of_the_final_map(tmp_path: Path) -> None:
    """Robot 1 (start (10, 20, pi/2)) reports a local pose covariance diag(4, 1, 0.25),
    which is diag(1, 4, 0.25) in the world. Errors: t = 0 heading 0.5 (NEES 1), t = 1
    (0, -3) m (NEES 9/4), t = 2 (-3, -4) m (NEES 9 + 4 = 13, outside the 95% band of 3
    dof, [0.22, 9.35]). Its final map: L0 off by (0, 0.3) m with a world covariance of
    0.09 along y (NEES 1), L1 and L2 exact (NEES 0, below the band of 2 dof)."""
    cov = np.diag([4.0, 1.0, 0.25])
    poses = {0: [0.0, 0.0, 0.5], 1: [1.0, 0.0, 0.0], 2: [5.0, 0.0, 0.0]}
    mix = np.array([[0.09, 0.0, 1.0], [1.0, 0.2, 1.0], [2.0, 0.0, 2.0]])
    with Recorder(tmp_path) as rec:
        rec.on_world(world_info((1,)))
        for t, gt in TRUTHS.items():
            rec.on_truth(replace(gt, robot_ids=gt.robot_ids[:1], poses=gt.poses[:1],
                                 links=gt.links[:1, :1], detects=gt.detects[:1, :1],
                                 valid=gt.valid[:1]))
            rep = replace(REPORTS[1, t], pose=np.array(poses[t]), pose_cov=cov)
            if t == 2:
                rep = replace(rep, map_mix_covs=mix)
            rec.on_report(rep)
        summary = rec.close()
    rows = read_rows(tmp_path)
    assert [float(r["nees_pose"]) for r in rows] == pytest.approx([1.0, 2.25, 13.0])
    r1 = summary["robots"]["1"]
    assert r1["nees_pose"] == pytest.approx(16.25 / 3)
    assert r1["nees_pose_in95"] == pytest.approx(2 / 3)
    assert r1["nees_landmarks"] == pytest.approx(1 / 3)
    assert r1["nees_landmarks_in95"] == pytest.approx(1 / 3)
    assert summary["totals"]["nees_pose"] == pytest.approx(16.25 / 3)


def test_a_folder_of_an_earlier_version_resumes_with_todays_columns(tmp_path: Path) -> None:
    """A metrics.csv without the columns added since (here the last three) is read by
    its header's names and rewritten with today's, so that appended rows line up."""
    first = Recorder(tmp_path)
    first.on_world(world_info())
    first.on_truth(TRUTHS[0])
    first.on_report(report(1, 0, [0.0, 0.0, 0.0]))
    first.close()
    old = HEADER.split(",")[:-3]
    path = tmp_path / "metrics.csv"
    lines = path.read_text().splitlines()
    path.write_text("\n".join(",".join(line.split(",")[:len(old)]) for line in lines) + "\n")
    assert path.read_text().splitlines()[0] == ",".join(old)
    with Recorder(tmp_path, resume=True) as again:
        assert again.rows_written == 1
        again.on_world(world_info())
        again.on_truth(TRUTHS[1])
        again.on_report(report(1, 1, [0.0, 0.0, 0.0]))
    rows = read_rows(tmp_path)
    assert path.read_text().splitlines()[0] == HEADER
    assert [int(r["timestep"]) for r in rows] == [0, 1]
    assert rows[0]["nees_pose"] == "" and rows[0]["unfused"] == "0"
    assert rows[0]["map_error"] == rows[1]["map_error"]  # the kept values are as written
