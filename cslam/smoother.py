"""A batch least-squares smoother (known association): the most probable trajectories
and map given every control, observation and detection of a run at once, for one robot
or for a group of robots in the first one's frame.

It is a reference, not a method of the paper: it sees the whole run before it answers
and re-linearises as often as it needs, which no filter does. What it reaches tells how
much of a filter's error the data impose and how much the filter adds.

The problem is the one FastSLAM solves, with the same models (the filter's
``FilterParams``): a pose per timestep with controls, the first one reached from the
origin of the robot's frame (its start pose), each next one from the one before; the
motion between two poses is the noise-free integration of the reported controls, with
the covariance of their noise linearised (``agents.fastslam.predict_moments``); every
observation is range and bearing (38) of a landmark with the sensor noise; a detection
is range, bearing and relative heading of another robot with the detector's noise.
Gauss-Newton with Levenberg-Marquardt damping on the sparse normal equations, from a
given start or from dead reckoning, a window of poses at a time; a group from its
robots' own answers placed by their detections (``group_start``).

Shapes: T timesteps, V poses (one per timestep with controls, and a start pose for
each robot but the first), Z observations, L landmarks seen, D detections.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve

from agents.fastslam import FilterParams, predict_moments
from agents.frames import FrameTable, transform_from_detections
from agents.se2 import compose, inverse, mean_pose, transform_points, wrap_angle
from protocol.messages import SensorData

WINDOW = 40  # poses added to the trajectory between two solves
MAX_ROUNDS = 100  # Gauss-Newton rounds per solve
TOLERANCE = 1e-9  # a solve ends when the cost falls by less than this share
MAX_DAMPING = 1e8  # ... or when a step this damped does not lower it
# Observations and detections within this many range sigmas of zero are left out: the
# simulator folds a negative noisy range over (turning the bearing by pi), and at such
# ranges the bearing swings with every centimetre; neither fits a Gaussian model.
MIN_RANGE_SIGMAS = 3.0


@dataclass(frozen=True, slots=True)
class Problem:
    """A run as least-squares terms: pose chains, landmark observations and, between
    robots, detections. A pose is a variable for each timestep with controls; a
    timestep without any (the first one of a simulated run) shares the pose before it.
    Each chain starts at the origin of the frame (the first robot's start pose) or at a
    free start pose (another robot's start, which no term but what follows fixes).

    odometry : (V, 3) the motion to each pose in the frame of the pose before it;
    odometry_w : (V, 3, 3) its square-root information (W^T W = covariance^-1), zero for
    a free start pose;  prev : (V,) the pose before each (-1: the origin);
    obs_v, obs_l : (Z,) the pose (-1: the origin) and the landmark index of each
    observation;  obs : (Z, 2) range, bearing;  sigma : (2,) their noise;
    ids : (L,) the true landmark id of each landmark index;
    det_a, det_b : (D,) the detecting and the detected pose of each detection;
    det : (D, 3) range, bearing, relative heading;  det_w : (D, 3) one over their noise
    (0 for a heading not measured).
    """

    odometry: np.ndarray
    odometry_w: np.ndarray
    prev: np.ndarray
    obs_v: np.ndarray
    obs_l: np.ndarray
    obs: np.ndarray
    sigma: np.ndarray
    ids: np.ndarray
    det_a: np.ndarray
    det_b: np.ndarray
    det: np.ndarray
    det_w: np.ndarray

    @property
    def poses(self) -> int:
        return self.odometry.shape[0]

    def residual_count(self, poses: int) -> int:
        """The number of residuals that constrain anything and involve only the first
        ``poses`` poses (a free start pose's three zero rows do not count)."""
        odo = int((self.odometry_w[:poses] != 0).any(axis=(1, 2)).sum())
        dets = (self.det_a < poses) & (self.det_b < poses)
        return (3 * odo + 2 * int((self.obs_v < poses).sum())
                + int((self.det_w[dets] != 0).sum()))


@dataclass(frozen=True, slots=True)
class _Chain:
    """One robot's poses: odometry (V, 3), its square roots of information (V, 3, 3),
    and the pose of each timestep (T,) counted within the chain (-1: where it
    starts)."""

    odometry: np.ndarray
    odometry_w: np.ndarray
    pose_of: np.ndarray


def _chain(seq: Sequence[SensorData], p: FilterParams) -> _Chain:
    odo, w, pose_of = [], [], np.empty(len(seq), dtype=np.int64)
    for t, s in enumerate(seq):
        if s.dts.size:
            mean, cov = predict_moments(np.zeros((1, 3)), s.dts, s.controls, p)
            odo.append(mean[0])
            w.append(np.linalg.cholesky(np.linalg.inv(cov[0])).T)
        pose_of[t] = len(odo) - 1
    return _Chain(np.array(odo).reshape(-1, 3), np.array(w).reshape(-1, 3, 3), pose_of)


def problem(seq: Sequence[SensorData], p: FilterParams) -> tuple[Problem, np.ndarray]:
    """One robot's data, timestep by timestep, its chain from the origin (its
    detections of others left out).

    ->  the problem, and the pose of each timestep (T,) (-1: the origin)
    Raises ``ValueError`` unless every observation names its landmark (known
    association)."""
    prob, pose_of = joint_problem({0: list(seq)}, p, None)
    return prob, pose_of[0]


def joint_problem(seqs: dict[int, list[SensorData]], p: FilterParams,
                  det_sigma: np.ndarray | None) -> tuple[Problem, dict[int, np.ndarray]]:
    """The data of several robots, the same timesteps each, as one problem in the frame
    of the lowest id: its chain starts at the origin, each other's at a free start pose;
    their detections of each other join them. ``det_sigma`` (3,): detection noise
    (None: detections left out).

    ->  the problem, and each robot's pose of each timestep (T,) (-1: the origin)
    Raises ``ValueError`` unless every observation names its landmark."""
    robots = sorted(seqs)
    odo, w, prev, pose_of = [], [], [], {}
    for k in robots:
        chain = _chain(seqs[k], p)
        n = chain.odometry.shape[0]
        if k == robots[0]:
            first = -1
        else:  # a free start pose: no term of its own
            odo.append(np.zeros((1, 3)))
            w.append(np.zeros((1, 3, 3)))
            prev.append(np.array([-1]))
            first = sum(len(x) for x in prev) - 1
        base = sum(len(x) for x in prev)
        odo.append(chain.odometry)
        w.append(chain.odometry_w)
        prev.append(np.concatenate([[first], base + np.arange(n - 1)]).astype(np.int64)
                    if n else np.zeros(0, dtype=np.int64))
        pose_of[k] = np.where(chain.pose_of >= 0, base + chain.pose_of, first)

    obs_v, obs_ids, obs = [], [], []
    for k in robots:
        for t, s in enumerate(seqs[k]):
            obs_v.append(np.full(len(s.obs_ids), pose_of[k][t]))
            obs_ids.append(s.obs_ids.astype(np.int64))
            obs.append(s.obs.reshape(-1, 2))
    obs_v_a, ids_a, obs_a = np.concatenate(obs_v), np.concatenate(obs_ids), np.concatenate(obs)
    if (ids_a < 0).any():
        raise ValueError("the smoother needs known association: observations without "
                         "landmark ids")
    far = obs_a[:, 0] >= MIN_RANGE_SIGMAS * np.sqrt(p.R[0, 0])
    ids, obs_l = np.unique(ids_a[far], return_inverse=True)

    det_a, det_b, det, det_w = [], [], [], []
    for k in robots if det_sigma is not None else ():
        for t, s in enumerate(seqs[k]):
            for j, other in enumerate(s.det_ids.tolist()):
                if other in pose_of and s.det[j, 0] >= MIN_RANGE_SIGMAS * det_sigma[0]:
                    det_a.append(pose_of[k][t])
                    det_b.append(pose_of[other][t])
                    det.append(s.det[j])
                    det_w.append(np.where([True, True, bool(s.det_has_heading[j])],
                                          1.0 / det_sigma, 0.0))
    return Problem(
        odometry=np.concatenate(odo).reshape(-1, 3),
        odometry_w=np.concatenate(w).reshape(-1, 3, 3),
        prev=np.concatenate(prev).astype(np.int64),
        obs_v=obs_v_a[far].astype(np.int64), obs_l=obs_l.astype(np.int64),
        obs=obs_a[far], sigma=np.sqrt(np.diag(p.R)), ids=ids,
        det_a=np.array(det_a, dtype=np.int64), det_b=np.array(det_b, dtype=np.int64),
        det=np.array(det, dtype=float).reshape(-1, 3),
        det_w=np.array(det_w, dtype=float).reshape(-1, 3)), pose_of


def _blocks_csr(blocks: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
                shape: tuple[int, int]) -> sp.csr_matrix:
    """A sparse matrix from (rows, cols, values) blocks that broadcast together."""
    return sp.csr_matrix(
        (np.concatenate([v.ravel() for _, _, v in blocks]),
         (np.concatenate([np.broadcast_to(r, v.shape).ravel() for r, _, v in blocks]),
          np.concatenate([np.broadcast_to(c, v.shape).ravel() for _, c, v in blocks]))),
        shape=shape)


def _cols(v: np.ndarray, width: int, offset: int = 0) -> np.ndarray:
    """Column indices (K, 1, width) of variables v (K,) of ``width`` entries each."""
    return offset + (width * v)[:, None, None] + np.arange(width)[None, None, :]


def residuals(prob: Problem, X: np.ndarray, M: np.ndarray, jacobian: bool = True
              ) -> tuple[np.ndarray, sp.csr_matrix | None]:
    """Whitened residuals of the terms that involve only the first ``len(X)`` poses
    and, if asked, their Jacobian with respect to (X row by row, then M row by row).

    X : (V', 3) poses;  M : (L, 2) landmarks  ->  residuals (R,), Jacobian (R, 3V' + 2L)
    """
    n = X.shape[0]
    with_origin = np.vstack([np.zeros((1, 3)), X])
    prev_v = prob.prev[:n]
    prev = with_origin[prev_v + 1]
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

    keep_d = (prob.det_a < n) & (prob.det_b < n)
    da, db, zd, wd = (prob.det_a[keep_d], prob.det_b[keep_d], prob.det[keep_d],
                      prob.det_w[keep_d])
    pa, pb = with_origin[da + 1], with_origin[db + 1]
    dd = pb[:, :2] - pa[:, :2]
    qd = (dd**2).sum(axis=1)
    rd = np.sqrt(qd)
    ed = zd - np.stack([rd, np.arctan2(dd[:, 1], dd[:, 0]) - pa[:, 2], pb[:, 2] - pa[:, 2]],
                       axis=1)
    ed[:, 1:] = wrap_angle(ed[:, 1:])
    res = np.concatenate([r_odo, (ez / prob.sigma).ravel(), (ed * wd).ravel()])
    if not jacobian:
        return res, None
    size = 3 * n + 2 * M.shape[0]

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
    moves = prev_v >= 0  # the origin does not move
    blocks = [(ri, _cols(v, 3), Jc), (ri[moves], _cols(prev_v[moves], 3), Jp[moves])]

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
    blocks += [(ro[moving], _cols(ov[moving], 3), dh_p[moving] * scale),
               (ro, _cols(ol, 2, 3 * n), dh_l * scale)]

    # Detections: minus d h / d detecting pose and d h / d detected pose, weighted.
    dh_b = np.zeros((da.size, 3, 3))
    dh_b[:, 0, :2] = dd / rd[:, None]
    dh_b[:, 1, 0], dh_b[:, 1, 1] = -dd[:, 1] / qd, dd[:, 0] / qd
    dh_b[:, 2, 2] = 1.0
    dh_a = -dh_b
    dh_a[:, 1, 2] = -1.0
    weight = -wd[:, :, None]
    rdet = 3 * n + 2 * k + 3 * np.arange(da.size)[:, None, None] + np.arange(3)[None, :, None]
    for poses, dh in ((da, dh_a), (db, dh_b)):
        m = poses >= 0
        blocks.append((rdet[m], _cols(poses[m], 3), dh[m] * weight[m]))
    return res, _blocks_csr(blocks, (res.size, size))


def solve(prob: Problem, X: np.ndarray, M: np.ndarray, rounds: int = MAX_ROUNDS
          ) -> tuple[np.ndarray, np.ndarray, float]:
    """Levenberg-Marquardt from (X, M) over the first ``len(X)`` poses; only the
    landmarks observed from them move. It ends when a step lowers the cost by less than
    ``TOLERANCE`` of it, when no step lowers it at all, or after ``rounds`` steps tried.
    ->  X (V', 3), M (L, 2), the final cost."""
    res, J = residuals(prob, X, M)
    cost = float(res @ res)
    lam = 1e-4
    H, g = None, None
    for _ in range(rounds):
        if H is None:
            assert J is not None
            H = (J.T @ J).tocsc()
            g = J.T @ res
            diag = H.diagonal()
            unseen = diag == 0.0  # landmarks not observed yet: held where they are
        step = spsolve(H + sp.diags(lam * diag + unseen), -g)
        X_new = X + step[:3 * len(X)].reshape(-1, 3)
        X_new[:, 2] = wrap_angle(X_new[:, 2])
        M_new = M + step[3 * len(X):].reshape(-1, 2)
        res_new, _ = residuals(prob, X_new, M_new, jacobian=False)
        cost_new = float(res_new @ res_new)  # NaN for a singular system: not taken
        if cost_new < cost:
            converged = cost - cost_new < TOLERANCE * cost
            X, M, cost = X_new, M_new, cost_new
            if converged:
                break
            res, J = residuals(prob, X, M)
            H = None
            lam = max(lam / 4.0, 1e-12)
        elif lam > MAX_DAMPING:
            break  # not even a tiny step lowers the cost: a minimum
        else:
            lam *= 8.0
    return X, M, cost


def _dead_reckoning(prob: Problem, X: np.ndarray, poses: range) -> np.ndarray:
    """X (the poses before ``poses``) and ``poses`` composed from their predecessors by
    their odometry alone."""
    with_origin = [np.zeros(3), *X]
    for v in poses:
        with_origin.append(compose(with_origin[prob.prev[v] + 1], prob.odometry[v]))
    return np.array(with_origin[1:]).reshape(-1, 3)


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


def initial_guess(prob: Problem, pose_of: dict[int, np.ndarray],
                  poses: dict[int, np.ndarray], landmarks: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """A start for ``solve`` from each robot's pose of each timestep (T, 3), with
    ``pose_of`` as the problem was built, and a position per landmark id (at least
    max id + 1 rows, 2), all in the problem's frame  ->  X (V, 3), M (L, 2). A start
    pose no timestep has is put where its chain's odometry leads back to."""
    X = np.full((prob.poses, 3), np.nan)
    for k, of in pose_of.items():
        X[of[of >= 0]] = poses[k][of >= 0]
    for v in np.flatnonzero(np.isnan(X[:, 0])):
        after = np.flatnonzero(prob.prev == v)
        if not after.size:
            raise ValueError(f"pose {v} is in no timestep and starts no chain")
        X[v] = compose(X[after[0]], inverse(prob.odometry[after[0]]))
    return X, landmarks[prob.ids].copy()


def group_start(seqs: dict[int, list[SensorData]], prob: Problem,
                pose_of: dict[int, np.ndarray], alone: dict[int, tuple[Smoothed, np.ndarray]]
                ) -> tuple[np.ndarray, np.ndarray]:
    """A start for a group's problem (``joint_problem`` of ``seqs``) without the truth:
    each robot's own answer (``alone``: its ``Smoothed`` and ``pose_of``) placed in the
    first robot's frame by the mean transform its detections give, chained from the
    first robot; the landmarks averaged over the robots that have them.

    Raises ``ValueError`` for a robot that no detection links to the first."""
    at = {k: out.at(of) for k, (out, of) in alone.items()}
    found: dict[tuple[int, int], list[np.ndarray]] = {}
    for a, seq in seqs.items():
        for t, s in enumerate(seq):
            for j, b in enumerate(s.det_ids.tolist()):
                if b in at and s.det_has_heading[j]:
                    T = transform_from_detections(at[a][t], at[b][t], s.det[j], None)
                    assert T is not None
                    found.setdefault((a, b), []).append(T)
    table = FrameTable()
    for (a, b), Ts in sorted(found.items()):
        table.add(b, a, mean_pose(np.array(Ts), np.full(len(Ts), 1.0 / len(Ts))))
    first = min(seqs)
    poses, sums = {}, np.zeros((int(prob.ids.max(initial=-1)) + 1, 3))
    for k, (out, _) in alone.items():
        T = table.find(k, first)
        if T is None:
            raise ValueError(f"no detection links robot {k} to robot {first}")
        poses[k] = np.array([compose(T, x) for x in at[k]]).reshape(-1, 3)
        sums[out.ids, :2] += transform_points(T, out.landmarks)
        sums[out.ids, 2] += 1.0
    with np.errstate(invalid="ignore", divide="ignore"):
        landmarks = sums[:, :2] / sums[:, 2:]
    return initial_guess(prob, pose_of, poses, landmarks)


@dataclass(frozen=True, slots=True)
class Smoothed:
    """The smoother's answer, in the problem's frame: the poses (V, 3), the landmarks
    (L, 2) with their true ids (L,), and the final cost per degree of freedom (residuals
    less variables: about 1 where the models fit the data)."""

    poses: np.ndarray
    landmarks: np.ndarray
    ids: np.ndarray
    cost_per_dof: float

    def at(self, pose_of: np.ndarray) -> np.ndarray:
        """The pose of each timestep (T, 3) of the robot whose ``pose_of`` this is."""
        return np.vstack([np.zeros((1, 3)), self.poses])[pose_of + 1]


def smooth(prob: Problem, start: tuple[np.ndarray, np.ndarray] | None = None,
           window: int = WINDOW) -> Smoothed:
    """The most probable trajectory and map of the whole run: from ``start`` (X, M, see
    ``initial_guess``) if given, else built up ``window`` poses at a time, each new
    window started by dead reckoning and its new landmarks where first seen."""
    if start is not None:
        X, M, cost = solve(prob, *start)
    else:
        if (prob.odometry_w == 0).all(axis=(1, 2)).any():
            raise ValueError("dead reckoning cannot place a free start pose: give a start")
        X, M = np.zeros((0, 3)), np.zeros((prob.ids.size, 2))
        known = np.zeros(prob.ids.size, dtype=bool)
        for end in [*range(window, prob.poses, window), prob.poses]:
            X = _dead_reckoning(prob, X, range(len(X), end))
            _first_sightings(prob, X, M, known)
            X, M, cost = solve(prob, X, M)
    dof = prob.residual_count(prob.poses) - X.size - M.size
    return Smoothed(poses=X, landmarks=M, ids=prob.ids, cost_per_dof=cost / max(dof, 1))
