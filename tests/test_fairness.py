"""Tests of cslam.fairness: frame segments, aligned ATE and RPE, checked by hand and
against evo (on trajectories with a frame jump, and on the TUM files of a real run)."""

from __future__ import annotations

import copy
import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from evo.core import metrics, sync
from evo.core.trajectory import PoseTrajectory3D
from evo.tools.file_interface import read_tum_trajectory_file

from cslam.fairness import (
    aligned_ate,
    frame_segments,
    pose_pairs,
    relative_errors,
    rmse,
    trajectory_figures,
)
from cslam.metrics import se2_to_world
from cslam.sim import simulate
from tests.factories import scenario_text
from world.scenario import parse_scenario

PERIOD = 0.2
TOL = 1e-6  # m and degrees: evo reads the same numbers


def walk(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Times (n,), a true planar path (n, 3) and a drifting estimate of it (n, 3)."""
    rng = np.random.default_rng(seed)
    steps = np.column_stack([rng.uniform(0.3, 0.8, n), np.zeros(n), rng.normal(0, 0.1, n)])
    ref = np.zeros((n, 3))
    est = np.zeros((n, 3))
    for k in range(1, n):
        ref[k] = se2_to_world(ref[k - 1], steps[k])
        est[k] = se2_to_world(est[k - 1], steps[k] + rng.normal(0, [0.05, 0.02, 0.02]))
    return np.arange(n) * PERIOD, ref, est


def evo_traj(times: np.ndarray, poses: np.ndarray) -> PoseTrajectory3D:
    n = len(poses)
    xyz = np.column_stack([poses[:, 0], poses[:, 1], np.zeros(n)])
    half = poses[:, 2] / 2
    wxyz = np.column_stack([np.cos(half), np.zeros(n), np.zeros(n), np.sin(half)])
    return PoseTrajectory3D(xyz, wxyz, times)


def evo_ape_aligned(ref: PoseTrajectory3D, est: PoseTrajectory3D,
                    turned_over: bool = False) -> float:
    """``evo_ape --align``'s RMSE; checks whether evo's 3-D fit turned the estimate over
    (mirrored it in the plane), which an SE(2) fit cannot."""
    est = copy.deepcopy(est)
    rotation, _, _ = est.align(ref)  # Umeyama without scale
    assert (np.linalg.det(rotation[:2, :2]) < 0) == turned_over
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    return ape.get_statistic(metrics.StatisticsType.rmse)


def evo_rpe_errors(ref: PoseTrajectory3D, est: PoseTrajectory3D, frames: int,
                   relation: metrics.PoseRelation) -> np.ndarray:
    """evo's RPE errors of every pose pair ``frames`` apart (none if too short)."""
    if ref.num_poses <= frames:
        return np.empty(0)
    rpe = metrics.RPE(relation, frames, metrics.Unit.frames, all_pairs=True)
    rpe.process_data((ref, est))
    return rpe.error


def crop(traj: PoseTrajectory3D, keep: np.ndarray) -> PoseTrajectory3D:
    return PoseTrajectory3D(traj.positions_xyz[keep], traj.orientations_quat_wxyz[keep],
                            traj.timestamps[keep])


def evo_segmented_rpe(ref: PoseTrajectory3D, est: PoseTrajectory3D, seg: np.ndarray,
                      delta_s: float) -> tuple[float, float]:
    """evo's RPE RMSE (translation, degrees) over pairs ``delta_s`` apart, each segment of
    one frame on its own, so that no pair straddles a frame change."""
    frames = round(delta_s / PERIOD)
    out = []
    for relation in (metrics.PoseRelation.translation_part,
                     metrics.PoseRelation.rotation_angle_deg):
        errors = [evo_rpe_errors(crop(ref, seg == s), crop(est, seg == s), frames, relation)
                  for s in np.unique(seg)]
        out.append(rmse(np.concatenate(errors)))
    return out[0], out[1]


def shifted(poses: np.ndarray, by: tuple[float, float, float]) -> np.ndarray:
    """Poses re-expressed as if their frame's origin were ``by`` (a frame change)."""
    return se2_to_world(np.array(by), poses)


# ---------------------------------------------------------------- by hand


def test_frame_segments() -> None:
    np.testing.assert_array_equal(frame_segments(np.array([1, 1, 2, 2, 2, 1, 1])),
                                  [0, 0, 1, 1, 1, 2, 2])
    assert frame_segments(np.array([], dtype=int)).shape == (0,)


def test_aligned_ate_removes_a_rigid_transform_only() -> None:
    _, ref, est = walk(60, 1)
    assert aligned_ate(shifted(ref, (4.0, -2.0, 2.5)), ref) == pytest.approx(0.0, abs=1e-9)
    moved = aligned_ate(shifted(est, (4.0, -2.0, 2.5)), ref)
    assert moved == pytest.approx(aligned_ate(est, ref), abs=1e-9)
    assert moved > 0.05
    # Two estimates 4 m apart fitted to one true point: 2 m off each.
    assert aligned_ate(np.array([[0.0, 0.0], [0.0, 4.0]]),
                       np.array([[5.0, 5.0], [5.0, 5.0]])) == pytest.approx(2.0)
    # NaN rows are left out; below two rows nothing is fitted.
    est_gap = est.copy()
    est_gap[10] = np.nan
    keep = np.arange(60) != 10
    assert aligned_ate(est_gap, ref) == pytest.approx(aligned_ate(est[keep], ref[keep]))
    assert math.isnan(aligned_ate(est[:1], ref[:1]))


def test_pose_pairs_keep_the_span_and_the_segment() -> None:
    times = np.arange(8) * PERIOD
    seg = np.zeros(8, dtype=np.intp)
    i, j = pose_pairs(times, 0.4, 0.1, seg)
    np.testing.assert_array_equal(i, np.arange(6))
    np.testing.assert_array_equal(j, np.arange(2, 8))
    seg[4:] = 1  # a frame change at row 4: pairs (2, 4) and (3, 5) straddle it
    i, j = pose_pairs(times, 0.4, 0.1, seg)
    np.testing.assert_array_equal(i, [0, 1, 4, 5])
    # A missing row: the pair that needs it is not replaced by a longer or shorter one.
    gap = np.delete(times, 3)
    i, j = pose_pairs(gap, 0.4, 0.1, np.zeros(7, dtype=np.intp))
    assert [(gap[b] - gap[a]) for a, b in zip(i, j, strict=True)] == pytest.approx([0.4] * 4)
    assert pose_pairs(np.empty(0), 1.0, 0.1, np.empty(0, np.intp))[0].size == 0


def test_relative_errors_by_hand_and_under_a_change_of_frame() -> None:
    # The truth goes 1 m ahead; the estimate 1 m ahead and 1 m to the left, turning 30
    # degrees more: 1 m and 30 degrees of error, in whichever frame the estimate is.
    ref = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    est = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, math.radians(30)]])
    for frame in [(0.0, 0.0, 0.0), (7.0, -3.0, 2.0)]:
        trans, rot = relative_errors(shifted(est, frame), ref, np.array([0]), np.array([1]))
        assert trans == pytest.approx([1.0]) and rot == pytest.approx([30.0])
    # A rotation error across +-180 degrees is the short way round.
    est[1, 2], ref[1, 2] = math.radians(175), math.radians(-175)
    assert relative_errors(est, ref, np.array([0]), np.array([1]))[1] == pytest.approx([10.0])
    est[1] = np.nan
    assert relative_errors(est, ref, np.array([0]), np.array([1]))[0].size == 0


def test_rmse() -> None:
    assert rmse(np.array([3.0, 4.0])) == pytest.approx(math.sqrt(12.5))
    assert math.isnan(rmse(np.empty(0)))


# ---------------------------------------------------------------- against evo


def test_figures_equal_evo_on_a_trajectory_with_a_frame_jump() -> None:
    times, ref, est = walk(120, 3)
    frames = np.where(np.arange(120) < 70, 2, 1)  # joins robot 1's group at row 70
    est[70:] = shifted(est[70:], (3.0, 1.5, 0.4))  # the estimate jumps with the frame
    figures = trajectory_figures(times, est, ref, frames)
    r, e = evo_traj(times, ref), evo_traj(times, est)
    after = frames == 1
    assert figures["ate_aligned_m"] == pytest.approx(
        evo_ape_aligned(crop(r, after), crop(e, after)), abs=TOL)
    assert figures["ate_aligned_run_m"] == pytest.approx(evo_ape_aligned(r, e), abs=TOL)
    assert figures["ate_aligned_run_m"] > figures["ate_aligned_m"] + 0.5  # the jump
    seg = frame_segments(frames)
    for delta in (1.0, 10.0):
        trans, rot = evo_segmented_rpe(r, e, seg, delta)
        assert figures[f"rpe_trans_{delta:g}s_m"] == pytest.approx(trans, abs=TOL)
        assert figures[f"rpe_rot_{delta:g}s_deg"] == pytest.approx(rot, abs=TOL)
    # Pairs across the jump would have counted it as motion error.
    trans_all = rmse(relative_errors(est, ref, *pose_pairs(times, 1.0, 0.1,
                                                           np.zeros(120, np.intp)))[0])
    assert trans_all > figures["rpe_trans_1s_m"] + 0.1


def test_an_estimate_is_never_mirrored_as_evo_may() -> None:
    """evo fits planar trajectories in 3-D, where turning one over mirrors it in the
    plane; a mirror image is no change of frame, and the SE(2) fit does not take it."""
    times, ref, _ = walk(60, 2)
    mirrored = ref * [1.0, -1.0, -1.0]
    evo = evo_ape_aligned(evo_traj(times, ref), evo_traj(times, mirrored), turned_over=True)
    assert evo == pytest.approx(0.0, abs=1e-9)
    assert aligned_ate(mirrored, ref) > 1.0


def _tum(path: Path) -> PoseTrajectory3D:
    return read_tum_trajectory_file(str(path))


def test_summary_equals_evo_on_the_tum_files_of_a_run(tmp_path: Path) -> None:
    """A two-robot run in which robot 2 joins robot 1's group: summary.json's figures are
    evo's on the run's TUM files, cut where metrics.csv's frame column changes."""
    sc = parse_scenario(scenario_text(robots=2, steps=80, method="posterior",
                                      iterations=3), "fair.toml")
    summary = simulate(sc, tmp_path / "run")
    assert json.loads((tmp_path / "run/summary.json").read_text()) == summary
    with (tmp_path / "run/metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    changed = False
    for k in ("1", "2"):
        mine = sorted((r for r in rows if r["robot"] == k), key=lambda r: int(r["timestep"]))
        frames = np.array([int(r["frame"]) for r in mine])
        seg = frame_segments(frames)
        ref, est = sync.associate_trajectories(
            _tum(tmp_path / f"run/trajectories/robot{k}.gt.tum"),
            _tum(tmp_path / f"run/trajectories/robot{k}.est.tum"))
        assert ref.num_poses == len(mine)  # every row has its truth
        got = summary["robots"][k]
        last = seg == seg[-1]
        assert got["ate_aligned_m"] == pytest.approx(
            evo_ape_aligned(crop(ref, last), crop(est, last)), abs=TOL)
        assert got["ate_aligned_run_m"] == pytest.approx(evo_ape_aligned(ref, est), abs=TOL)
        for delta in (1.0, 10.0):
            trans, rot = evo_segmented_rpe(ref, est, seg, delta)
            assert got[f"rpe_trans_{delta:g}s_m"] == pytest.approx(trans, abs=TOL)
            assert got[f"rpe_rot_{delta:g}s_deg"] == pytest.approx(rot, abs=TOL)
        if seg[-1]:
            changed = True
            first = int(mine[int(np.flatnonzero(last)[0])]["timestep"])
            assert got["last_frame_change_step"] == first
        else:
            assert got["last_frame_change_step"] is None
            assert got["ate_aligned_m"] == got["ate_aligned_run_m"]
    assert changed  # robot 2 joined: the cut was tested
