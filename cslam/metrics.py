"""Evaluation metrics (DESIGN.md section 6): frame mapping, landmark matching, errors.

Pure numpy/scipy. An estimate expressed in the local frame of a robot is mapped into the
world frame with that robot's true start pose (world = start (+) local); estimated
landmarks are matched one-to-one to the true ones by an optimal assignment with a
distance gate. Map error is the paper's (40), localisation error its (41).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

_NO_MATCH = np.empty(0, dtype=np.intp)


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Wrap angles to [-pi, pi).

    Parameters: ``a`` array-like, shape (...). Returns an array of shape (...).
    """
    w = np.mod(np.asarray(a, dtype=float) + np.pi, 2.0 * np.pi) - np.pi
    # np.mod of a tiny negative number rounds up to 2 pi, which would give +pi.
    return np.where(w >= np.pi, w - 2.0 * np.pi, w)


def _rotation(start: np.ndarray) -> tuple[np.ndarray, float, float]:
    start = np.asarray(start, dtype=float)
    if start.shape != (3,):
        raise ValueError(f"start must have shape (3,), got {start.shape}")
    return start, math.cos(start[2]), math.sin(start[2])


def se2_to_world(start: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Compose poses expressed in a robot's local frame with its start pose.

    Parameters: ``start`` shape (3,) — the true start pose (x, y, heading) of the robot
    whose local frame ``poses`` are in; ``poses`` shape (..., 3).
    Returns ``start (+) poses``, shape (..., 3), headings wrapped to [-pi, pi).
    """
    start, c, s = _rotation(start)
    poses = np.asarray(poses, dtype=float)
    out = np.empty(poses.shape)
    out[..., 0] = start[0] + c * poses[..., 0] - s * poses[..., 1]
    out[..., 1] = start[1] + s * poses[..., 0] + c * poses[..., 1]
    out[..., 2] = wrap_angle(start[2] + poses[..., 2])
    return out


def points_to_world(start: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Map points from a robot's local frame to the world frame.

    Parameters: ``start`` shape (3,); ``pts`` shape (..., 2). Returns shape (..., 2).
    """
    start, c, s = _rotation(start)
    pts = np.asarray(pts, dtype=float)
    out = np.empty(pts.shape)
    out[..., 0] = start[0] + c * pts[..., 0] - s * pts[..., 1]
    out[..., 1] = start[1] + s * pts[..., 0] + c * pts[..., 1]
    return out


def covs_to_world(start: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """Rotate 2x2 covariances from a robot's local frame into the world frame.

    Parameters: ``start`` shape (3,); ``covs`` shape (..., 3), the unique entries
    ``sxx, sxy, syy``. Returns ``R S R^T`` as ``sxx, sxy, syy``, shape (..., 3).
    """
    _, c, s = _rotation(start)
    covs = np.asarray(covs, dtype=float)
    sxx, sxy, syy = covs[..., 0], covs[..., 1], covs[..., 2]
    out = np.empty(covs.shape)
    out[..., 0] = c * c * sxx - 2.0 * c * s * sxy + s * s * syy
    out[..., 1] = c * s * (sxx - syy) + (c * c - s * s) * sxy
    out[..., 2] = s * s * sxx + 2.0 * c * s * sxy + c * c * syy
    return out


def match_landmarks(est: np.ndarray, truth: np.ndarray,
                    gate: float) -> tuple[np.ndarray, np.ndarray]:
    """Optimal one-to-one matching of estimated to true landmarks within a distance gate.

    Parameters: ``est`` shape (M, 2) and ``truth`` shape (L, 2), same frame; ``gate`` in
    metres (pairs farther apart are never matched).
    Returns ``(est_idx, true_idx)``, two int arrays of shape (P,), P <= min(M, L): the
    matching with the most pairs within the gate and, among those, the least total
    Euclidean distance. Pairs are in ascending ``est_idx``.
    """
    est = np.asarray(est, dtype=float).reshape(-1, 2)
    truth = np.asarray(truth, dtype=float).reshape(-1, 2)
    finite = np.isfinite(est).all(axis=1)
    if not (finite.any() and len(truth)):
        return _NO_MATCH, _NO_MATCH
    # Only true landmarks in the estimates' bounding box (grown by the gate) can match:
    # a robot's map covers a part of a large world.
    kept = est[finite]
    lo, hi = kept.min(axis=0) - gate, kept.max(axis=0) + gate
    near = np.flatnonzero(((truth >= lo) & (truth <= hi)).all(axis=1))
    d = cdist(est, truth[near])  # (M, L')
    ok = d <= gate  # NaN distances are never within the gate
    # Only estimates and landmarks with some partner inside the gate take part.
    rows = np.flatnonzero(ok.any(axis=1))
    if not rows.size:
        return _NO_MATCH, _NO_MATCH
    cols = np.flatnonzero(ok.any(axis=0))
    ok = ok[rows][:, cols]
    d = d[rows][:, cols]
    # An estimate and a landmark that are each other's only partner within the gate are
    # paired in every best matching (landmarks are usually farther apart than the gate,
    # so most are); the assignment solves the rest.
    only = ok.argmax(axis=1)
    alone = (ok.sum(axis=1) == 1) & (ok.sum(axis=0)[only] == 1)
    rest_r = np.flatnonzero(~alone)
    rest_c = np.ones(cols.size, dtype=bool)
    rest_c[only[alone]] = False
    rest_c = np.flatnonzero(rest_c)
    r, c = np.flatnonzero(alone), only[alone]
    if rest_r.size:
        ok, d = ok[rest_r][:, rest_c], d[rest_r][:, rest_c]
        # A gated pair costs more than all feasible pairs together, so the assignment
        # first maximises the number of pairs within the gate: a gated-out estimate can
        # neither be matched nor push another estimate off its landmark.
        big = (min(ok.shape) + 1) * max(float(d[ok].max()), 1.0)
        rr, cc = linear_sum_assignment(np.where(ok, d, big))
        keep = ok[rr, cc]
        r = np.concatenate([r, rest_r[rr[keep]]])
        c = np.concatenate([c, rest_c[cc[keep]]])
    order = np.argsort(r)
    return rows[r[order]], near[cols[c[order]]]


@dataclass(frozen=True, slots=True)
class MapMetrics:
    """Map quality of one estimate against the true landmarks.

    ``mean_error``: mean Euclidean error over matched landmarks, the paper's (40) (m;
    NaN when nothing matched). ``rmse``: root-mean-square of the same errors (m; NaN when
    nothing matched). ``coverage``: matched landmarks. ``spurious``: unmatched estimates.
    """

    mean_error: float
    rmse: float
    coverage: int
    spurious: int


def map_metrics(est_world: np.ndarray, truth: np.ndarray, gate: float) -> MapMetrics:
    """Map error (40), RMSE, coverage and spurious count of an estimated map.

    Parameters: ``est_world`` shape (M, 2) and ``truth`` shape (L, 2), both in the world
    frame; ``gate`` the matching distance gate in metres.
    """
    est_world = np.asarray(est_world, dtype=float).reshape(-1, 2)
    truth = np.asarray(truth, dtype=float).reshape(-1, 2)
    ei, ti = match_landmarks(est_world, truth, gate)
    if not ei.size:
        return MapMetrics(math.nan, math.nan, 0, len(est_world))
    diff = est_world[ei] - truth[ti]
    err = np.hypot(diff[:, 0], diff[:, 1])
    return MapMetrics(float(err.mean()), float(np.sqrt(np.mean(err * err))), int(ei.size),
                      len(est_world) - int(ei.size))


def aligned_map_error(est_world: np.ndarray, truth: np.ndarray, gate: float) -> float:
    """Mean error of the matched landmarks after the rigid transform that best aligns
    them with the truth (least squares): the map's shape error without its registration
    error — how far the whole map is shifted and turned against the frame it is judged
    in, which (40) includes and which no robot can observe. NaN below 3 matches.

    Parameters: ``est_world`` shape (M, 2), ``truth`` shape (L, 2), ``gate`` in metres.
    """
    est_world = np.asarray(est_world, dtype=float).reshape(-1, 2)
    truth = np.asarray(truth, dtype=float).reshape(-1, 2)
    ei, ti = match_landmarks(est_world, truth, gate)
    return rigid_fit_error(est_world[ei], truth[ti])


def rigid_fit(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Points ``a`` moved by the rotation and translation that best align them with
    their partners ``b`` (least squares; Umeyama's fit without scale, in the plane).

    Parameters: ``a``, ``b`` shape (P, 2), P >= 1, row i of one the partner of row i of
    the other. Returns shape (P, 2).
    """
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    u, v = a - ca, b - cb
    th = math.atan2(float((u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]).sum()),
                    float((u * v).sum()))
    c, s = math.cos(th), math.sin(th)
    return (u @ np.array([[c, s], [-s, c]])) + cb


def rigid_fit_error(a: np.ndarray, b: np.ndarray) -> float:
    """Mean distance of points ``a`` to their partners ``b`` after the rigid transform
    of ``a`` that best aligns them (``rigid_fit``). NaN below 3 pairs.

    Parameters: ``a``, ``b`` shape (P, 2), row i of one the partner of row i of the
    other.
    """
    if a.shape[0] < 3:
        return math.nan
    return float(np.hypot(*(rigid_fit(a, b) - b).T).mean())


def position_error(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Euclidean position error of poses, the paper's (41).

    Parameters: ``est``, ``truth`` shape (..., 3) (or (..., 2)); headings are ignored.
    Returns shape (...).
    """
    est = np.asarray(est, dtype=float)
    truth = np.asarray(truth, dtype=float)
    return np.hypot(est[..., 0] - truth[..., 0], est[..., 1] - truth[..., 1])


def ate_rmse(errors: np.ndarray) -> float:
    """Absolute trajectory error: root-mean-square of position errors, over the finite
    ones (a NaN marks a timestep without ground truth).

    Parameters: ``errors`` shape (T,) in metres. Returns NaN when none is finite.
    """
    errors = np.asarray(errors, dtype=float).ravel()
    errors = errors[np.isfinite(errors)]
    if not errors.size:
        return math.nan
    return float(np.sqrt(np.mean(errors * errors)))
