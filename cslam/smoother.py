"""A batch least-squares smoother for one robot's data (known association): the most
probable trajectory and map given every control and observation of the run at once.

It is a reference, not a method of the paper: it sees the whole run before it answers
and re-linearises as often as it needs, which no filter does. What it reaches tells how
much of a filter's error the data impose and how much the filter adds.

The problem is the one FastSLAM solves, with the same models (the filter's
``FilterParams``): a pose per timestep with controls, the first one reached from the
origin of the robot's frame (its start pose), each next one from the one before; the
motion between two poses is the noise-free integration of the reported controls, with
the covariance of their noise linearised (``agents.fastslam.predict_moments``); every
observation is range and bearing (38) of a landmark with the sensor noise.
Gauss-Newton with Levenberg-Marquardt damping on the sparse normal equations, from a
given start or from dead reckoning, a window of poses at a time.

The cost has more than one minimum on long runs: starts may end in different ones, and
the lower cost is the better answer (``benchmarks/floor.py`` tries two).

Shapes: T timesteps, V poses (V <= T), Z observations, L landmarks seen.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve

from agents.fastslam import FilterParams, predict_moments
from agents.se2 import compose, wrap_angle
from protocol.messages import SensorData

WINDOW = 40  # poses added to the trajectory between two solves
MAX_ROUNDS = 100  # Gauss-Newton rounds per solve
TOLERANCE = 1e-9  # a solve ends when the cost falls by less than this share
# Observations nearer than this (m) are left out: a landmark the robot drives over has a
# bearing that swings with every centimetre, which no linearisation follows.
MIN_RANGE = 1.0


@dataclass(frozen=True, slots=True)
class Problem:
    """One robot's run as least-squares terms. A pose is a variable for each timestep
    with controls; a timestep without any (the first one of a simulated run) shares
    the pose before it, the origin of the robot's frame for the first.

    odometry : (V, 3) the motion to each pose in the frame of the pose before it;
    odometry_w : (V, 3, 3) its square-root information (W^T W = covariance^-1);
    pose_of : (T,) the pose of each timestep (-1: the origin);
    obs_v, obs_l : (Z,) the pose (-1: the origin) and the landmark index of each
    observation;  obs : (Z, 2) range, bearing;  sigma : (2,) their noise;
    ids : (L,) the true landmark id of each landmark index.
    """

    odometry: np.ndarray
    odometry_w: np.ndarray
    pose_of: np.ndarray
    obs_v: np.ndarray
    obs_l: np.ndarray
    obs: np.ndarray
    sigma: np.ndarray
    ids: np.ndarray

    @property
    def poses(self) -> int:
        return self.odometry.shape[0]

    def residual_count(self, poses: int) -> int:
        """The number of residuals that involve only the first ``poses`` poses."""
        return 3 * poses + 2 * int((self.obs_v < poses).sum())


def problem(seq: Sequence[SensorData], p: FilterParams) -> Problem:
    """The least-squares terms of a robot's data, timestep by timestep.

    Raises ``ValueError`` unless every observation names its landmark (known
    association)."""
    odo, w, pose_of = [], [], np.empty(len(seq), dtype=np.int64)
    for t, s in enumerate(seq):
        if s.dts.size:
            mean, cov = predict_moments(np.zeros((1, 3)), s.dts, s.controls, p)
            odo.append(mean[0])
            w.append(np.linalg.cholesky(np.linalg.inv(cov[0])).T)
        pose_of[t] = len(odo) - 1
    obs_v = np.concatenate([np.full(len(s.obs_ids), pose_of[t]) for t, s in enumerate(seq)])
    obs_ids = np.concatenate([s.obs_ids for s in seq]).astype(np.int64)
    obs = np.concatenate([s.obs for s in seq]).reshape(-1, 2)
    if (obs_ids < 0).any():
        raise ValueError("the smoother needs known association: observations without "
                         "landmark ids")
    far = obs[:, 0] >= MIN_RANGE
    obs_v, obs_ids, obs = obs_v[far], obs_ids[far], obs[far]
    ids, obs_l = np.unique(obs_ids, return_inverse=True)
    return Problem(odometry=np.array(odo).reshape(-1, 3),
                   odometry_w=np.array(w).reshape(-1, 3, 3), pose_of=pose_of,
                   obs_v=obs_v.astype(np.int64), obs_l=obs_l.astype(np.int64),
                   obs=obs, sigma=np.sqrt(np.diag(p.R)), ids=ids)


def residuals(prob: Problem, X: np.ndarray, M: np.ndarray, jacobian: bool = True
              ) -> tuple[np.ndarray, sp.csr_matrix | None]:
    """Whitened residuals of the terms that involve only the first ``len(X)`` poses
    and, if asked, their Jacobian with respect to (X row by row, then M row by row).

    X : (V', 3) poses;  M : (L, 2) landmarks  ->  residuals (R,), Jacobian (R, 3V' + 2L)
    """
    n = X.shape[0]
    with_origin = np.vstack([np.zeros((1, 3)), X])
    prev = with_origin[:-1]
    c, s = np.cos(prev[:, 2]), np.sin(prev[:, 2])
    d = X[:, :2] - prev[:, :2]
    rel = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1],
                    X[:, 2] - prev[:, 2]], axis=1)
    e = rel - prob.odometry[:n]
    e[:, 2] = wrap_angle(e[:, 2])
    W = prob.odometry_w[:n]
    r_odo = np.einsum("tij,tj->ti", W, e).ravel()

    keep = prob.obs_v < n
    ov, ol, z = prob.obs_v[keep], prob.obs_l[keep], prob.obs[keep]
    pose = with_origin[ov + 1]
    dl = M[ol] - pose[:, :2]
    q = (dl**2).sum(axis=1)
    r = np.sqrt(q)
    ez = z - np.stack([r, np.arctan2(dl[:, 1], dl[:, 0]) - pose[:, 2]], axis=1)
    ez[:, 1] = wrap_angle(ez[:, 1])
    res = np.concatenate([r_odo, (ez / prob.sigma).ravel()])
    if not jacobian:
        return res, None

    # Odometry: d rel / d previous pose (x, y, th) and d rel / d this pose, whitened.
    Jp = np.zeros((n, 3, 3))
    Jp[:, 0, 0], Jp[:, 0, 1], Jp[:, 1, 0], Jp[:, 1, 1] = -c, -s, s, -c
    Jp[:, 0, 2] = -s * d[:, 0] + c * d[:, 1]
    Jp[:, 1, 2] = -c * d[:, 0] - s * d[:, 1]
    Jp[:, 2, 2] = -1.0
    Jc = np.zeros((n, 3, 3))
    Jc[:, 0, 0], Jc[:, 0, 1], Jc[:, 1, 0], Jc[:, 1, 1] = c, s, -s, c
    Jc[:, 2, 2] = 1.0
    Jp, Jc = W @ Jp, W @ Jc
    v = np.arange(n)
    ri = (3 * v)[:, None, None] + np.arange(3)[None, :, None]
    ci = (3 * v)[:, None, None] + np.arange(3)[None, None, :]
    # the first pose's predecessor is the origin, which does not move
    blocks = [(ri, ci, Jc), (ri[1:], ci[:-1], Jp[1:])]

    # Observations: minus d h / d pose and d h / d landmark, over the noise.
    k = ov.size
    dh_l = np.empty((k, 2, 2))
    dh_l[:, 0] = dl / r[:, None]
    dh_l[:, 1, 0], dh_l[:, 1, 1] = -dl[:, 1] / q, dl[:, 0] / q
    dh_p = np.zeros((k, 2, 3))
    dh_p[:, :, :2] = -dh_l
    dh_p[:, 1, 2] = -1.0
    scale = -1.0 / prob.sigma[None, :, None]
    ro = 3 * n + 2 * np.arange(k)[:, None, None] + np.arange(2)[None, :, None]
    moving = ov >= 0
    blocks += [(ro[moving], (3 * ov[moving])[:, None, None] + np.arange(3)[None, None, :],
                dh_p[moving] * scale),
               (ro, 3 * n + (2 * ol)[:, None, None] + np.arange(2)[None, None, :],
                dh_l * scale)]
    J = sp.csr_matrix(
        (np.concatenate([b[2].ravel() for b in blocks]),
         (np.concatenate([np.broadcast_to(b[0], b[2].shape).ravel() for b in blocks]),
          np.concatenate([np.broadcast_to(b[1], b[2].shape).ravel() for b in blocks]))),
        shape=(res.size, 3 * n + 2 * M.shape[0]))
    return res, J


def solve(prob: Problem, X: np.ndarray, M: np.ndarray, rounds: int = MAX_ROUNDS
          ) -> tuple[np.ndarray, np.ndarray, float]:
    """Levenberg-Marquardt from (X, M) over the first ``len(X)`` poses; only the
    landmarks observed from them move.  ->  X (V', 3), M (L, 2), the final cost."""
    res, J = residuals(prob, X, M)
    cost = float(res @ res)
    lam = 1e-4
    for _ in range(rounds):
        assert J is not None
        H = (J.T @ J).tocsc()
        diag = H.diagonal()
        unseen = diag == 0.0  # landmarks not observed yet: held where they are
        step = spsolve(H + sp.diags(lam * diag + unseen), -(J.T @ res))
        X_new = X + step[:3 * len(X)].reshape(-1, 3)
        X_new[:, 2] = wrap_angle(X_new[:, 2])
        M_new = M + step[3 * len(X):].reshape(-1, 2)
        res_new, _ = residuals(prob, X_new, M_new, jacobian=False)
        cost_new = float(res_new @ res_new)
        if cost_new < cost:
            converged = cost - cost_new < TOLERANCE * cost
            X, M, cost = X_new, M_new, cost_new
            if converged:
                break
            res, J = residuals(prob, X, M)
            lam = max(lam / 4.0, 1e-12)
        else:
            lam *= 8.0
    return X, M, cost


def _dead_reckoning(prob: Problem, start: np.ndarray, poses: range) -> np.ndarray:
    """The ``poses`` composed from ``start`` (the pose before the first of them) by
    their odometry alone."""
    out, pose = [], start
    for v in poses:
        pose = compose(pose, prob.odometry[v])
        out.append(pose)
    return np.array(out).reshape(-1, 3)


def _first_sightings(prob: Problem, X: np.ndarray, M: np.ndarray, known: np.ndarray
                     ) -> None:
    """Place each landmark not yet ``known`` that the poses X observe, where its first
    observation puts it (in place)."""
    seen = np.flatnonzero(prob.obs_v < len(X))
    _, first = np.unique(prob.obs_l[seen], return_index=True)
    with_origin = np.vstack([np.zeros((1, 3)), X])
    for n in seen[first]:
        j = prob.obs_l[n]
        if not known[j]:
            pose, (rng, bearing) = with_origin[prob.obs_v[n] + 1], prob.obs[n]
            M[j] = pose[:2] + rng * np.array([np.cos(pose[2] + bearing),
                                              np.sin(pose[2] + bearing)])
            known[j] = True


def initial_guess(prob: Problem, poses: np.ndarray, landmarks: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """A start for ``solve`` from a pose per timestep (T, 3) and a position per landmark
    id (>= max id + 1, 2), all in the robot's frame  ->  X (V, 3), M (L, 2)."""
    first = np.searchsorted(prob.pose_of, np.arange(prob.poses))
    return poses[first].copy(), landmarks[prob.ids].copy()


@dataclass(frozen=True, slots=True)
class Smoothed:
    """The smoother's answer, in the robot's frame: the pose of each timestep (T, 3),
    the landmarks (L, 2) with their true ids (L,), and the final cost over the number
    of residuals (about 1 when the models fit the data)."""

    poses: np.ndarray
    landmarks: np.ndarray
    ids: np.ndarray
    cost_per_residual: float


def smooth(prob: Problem, start: tuple[np.ndarray, np.ndarray] | None = None,
           window: int = WINDOW) -> Smoothed:
    """The most probable trajectory and map of the whole run: from ``start`` (X, M, see
    ``initial_guess``) if given, else built up ``window`` poses at a time, each new
    window started by dead reckoning and its new landmarks where first seen."""
    if start is not None:
        X, M, cost = solve(prob, *start)
    else:
        X, M = np.zeros((0, 3)), np.zeros((prob.ids.size, 2))
        known = np.zeros(prob.ids.size, dtype=bool)
        for end in range(window, prob.poses + window, window):
            last = X[-1] if len(X) else np.zeros(3)
            X = np.vstack([X, _dead_reckoning(prob, last, range(len(X), min(end, prob.poses)))])
            _first_sightings(prob, X, M, known)
            X, M, cost = solve(prob, X, M)
    with_origin = np.vstack([np.zeros((1, 3)), X])
    return Smoothed(poses=with_origin[prob.pose_of + 1], landmarks=M, ids=prob.ids,
                    cost_per_residual=cost / max(prob.residual_count(prob.poses), 1))
