"""Frame-fair trajectory figures (DESIGN.md section 6): aligned ATE and RPE.

A robot estimates in the frame of its group's anchor, so its anchor-frame ATE carries
the anchor's drift at the robot's joining, which no robot can observe. These figures do
not: the aligned ATE takes out the best rigid transform first (as ``evo_ape --align``),
and the relative pose error compares motion over a fixed time (as ``evo_rpe``), which a
constant change of frame leaves as it is. Where the estimate jumps (a frame change), no
pose pair may straddle the jump, so the rows of a robot are cut into segments of one
frame each.

Pure numpy. Poses are planar, ``(x, y, heading)``; NaN marks a missing pose.
"""

from __future__ import annotations

import math

import numpy as np

from cslam.metrics import rigid_fit, wrap_angle

RPE_DELTAS_S = (1.0, 10.0)
"""Time spans of the relative pose errors in summary.json (seconds)."""


def frame_segments(frames: np.ndarray) -> np.ndarray:
    """Which run of one frame each row is in: 0 for the first rows, one more after each
    change of frame.

    Parameters: ``frames`` shape (T,), a robot's frame per row in time order.
    Returns an int array of shape (T,).
    """
    frames = np.asarray(frames)
    seg = np.zeros(frames.shape, dtype=np.intp)
    seg[1:] = np.cumsum(frames[1:] != frames[:-1])
    return seg


def aligned_ate(est: np.ndarray, ref: np.ndarray) -> float:
    """RMSE of positions after the rotation and translation of the estimate that best
    fit it to the reference (least squares): ``evo_ape --align``'s figure, for planar
    trajectories whose best fit is a turn in the plane (evo's 3-D fit may instead turn
    a trajectory over, mirroring it, where a mirror image fits better: an estimate far
    off). Rows with a NaN in either are left out; NaN below 2 rows left.

    Parameters: ``est``, ``ref`` shape (T, 2) or (T, 3) (headings ignored), row i of
    one at the time of row i of the other.
    """
    est, ref = _positions(est), _positions(ref)
    ok = np.isfinite(est).all(axis=1) & np.isfinite(ref).all(axis=1)
    if ok.sum() < 2:
        return math.nan
    d = rigid_fit(est[ok], ref[ok]) - ref[ok]
    return float(np.sqrt(np.mean(np.einsum("ij,ij->i", d, d))))


def _positions(poses: np.ndarray) -> np.ndarray:
    return np.asarray(poses, dtype=float)[:, :2]


def pose_pairs(times: np.ndarray, delta: float, tol: float,
               segments: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every pair of rows ``delta`` seconds apart within one segment: for each row i,
    the row j nearest in time to ``times[i] + delta``, if within ``tol`` seconds of it
    and in the same segment.

    Parameters: ``times`` shape (T,), ascending; ``segments`` shape (T,)
    (``frame_segments``). Returns ``(i, j)``, int arrays of shape (P,), i ascending.
    """
    times = np.asarray(times, dtype=float)
    if times.size == 0:
        return np.empty(0, np.intp), np.empty(0, np.intp)
    target = times + delta
    after = np.clip(np.searchsorted(times, target), 0, times.size - 1)
    before = np.clip(after - 1, 0, times.size - 1)
    j = np.where(np.abs(times[after] - target) < np.abs(times[before] - target), after,
                 before)
    i = np.arange(times.size)
    ok = (np.abs(times[j] - target) <= tol) & (j > i) & (segments[j] == segments[i])
    return i[ok], j[ok]


def relative_errors(est: np.ndarray, ref: np.ndarray, i: np.ndarray,
                    j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Relative pose errors of pose pairs, as evo's RPE defines them: with P the
    estimate's and Q the reference's poses, E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j); the
    translation error is the norm of E's translation (``trans_part``), the rotation
    error its angle (``angle_deg``). Pairs with a NaN pose are left out.

    Parameters: ``est``, ``ref`` shape (T, 3); ``i``, ``j`` shape (P,) (``pose_pairs``).
    Returns ``(trans_m, rot_deg)``, each of shape (P',), P' <= P.
    """
    est, ref = np.asarray(est, dtype=float), np.asarray(ref, dtype=float)
    ok = (np.isfinite(est[i]).all(axis=1) & np.isfinite(est[j]).all(axis=1)
          & np.isfinite(ref[i]).all(axis=1) & np.isfinite(ref[j]).all(axis=1))
    i, j = i[ok], j[ok]
    # E's translation is the difference of the two motions seen from pose i, turned by
    # the reference's relative rotation, which leaves its norm as it is.
    d = _local_motion(est, i, j) - _local_motion(ref, i, j)
    turn = (est[j, 2] - est[i, 2]) - (ref[j, 2] - ref[i, 2])
    return np.hypot(d[:, 0], d[:, 1]), np.degrees(np.abs(wrap_angle(turn)))


def _local_motion(poses: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """The translation of P_i^-1 P_j: pose j's position seen from pose i, shape (P, 2)."""
    dx, dy = poses[j, 0] - poses[i, 0], poses[j, 1] - poses[i, 1]
    c, s = np.cos(poses[i, 2]), np.sin(poses[i, 2])
    return np.column_stack([c * dx + s * dy, -s * dx + c * dy])


def rmse(values: np.ndarray) -> float:
    """Root-mean-square of ``values`` (shape (N,)); NaN when empty."""
    values = np.asarray(values, dtype=float)
    return float(np.sqrt(np.mean(values * values))) if values.size else math.nan


def trajectory_figures(times: np.ndarray, est: np.ndarray, ref: np.ndarray,
                       frames: np.ndarray) -> dict[str, float]:
    """A robot's frame-fair figures over its rows in time order.

    ``ate_aligned_m``: ``aligned_ate`` over the rows after its last frame change (all of
    them if it never changed frame); ``ate_aligned_run_m``: the same over every row;
    ``rpe_trans_<D>s_m`` and ``rpe_rot_<D>s_deg`` for D in ``RPE_DELTAS_S``: RMSE of the
    relative errors (``relative_errors``) of every pose pair D seconds apart (within
    half the median time step) and in one frame, over the whole run. NaN where there is
    nothing to compute it from.

    Parameters: ``times`` shape (T,) ascending; ``est``, ``ref`` shape (T, 3), NaN rows
    where a pose is missing; ``frames`` shape (T,).
    """
    times = np.asarray(times, dtype=float)
    seg = frame_segments(frames)
    last = seg == seg[-1] if seg.size else seg.astype(bool)
    out = {"ate_aligned_m": aligned_ate(est[last], ref[last]),
           "ate_aligned_run_m": aligned_ate(est, ref)}
    tol = 0.5 * float(np.median(np.diff(times))) if times.size > 1 else 0.0
    for delta in RPE_DELTAS_S:
        trans, rot = relative_errors(est, ref, *pose_pairs(times, delta, tol, seg))
        out[f"rpe_trans_{delta:g}s_m"] = rmse(trans)
        out[f"rpe_rot_{delta:g}s_deg"] = rmse(rot)
    return out
