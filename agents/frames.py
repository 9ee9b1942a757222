"""Global frame agreement (17)-(19): transforms between robots' local frames from
relative detections, a table of known transforms for robots that meet again without a
detection (communication type 3), and the fusion of such a transform with the
landmarks both maps share.

Convention: a transform ``T`` of frame a "in" frame b is the pose of a's origin in b,
so a pose p given in a is ``compose(T, p)`` in b.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from agents.global_association import match_indices, unambiguous_pairs
from agents.se2 import (
    compose,
    inverse,
    mean_pose,
    pose_from_detection,
    transform_covs,
    transform_points,
    wrap_angle,
)

# How far a detection-based transform may be off, as an isotropic landmark position
# uncertainty added while looking for shared landmarks (m^2).
TRANSFORM_SLACK = 4.0
# Uncertainty of a transform taken from the frame table (its origin is not tracked).
TABLE_COV = np.diag([1.0, 1.0, np.deg2rad(3.0) ** 2])
# A frame is adopted once the detections gathered give its heading to this accuracy (or
# as well as the robots' own heading uncertainty allows), or after this many timesteps
# of detections: one detection fixes the relative heading only to a few degrees, which
# would rotate a whole merged map.
ADOPT_SIGMA_HEADING = np.deg2rad(1.0)
ADOPT_MAX_DETECTIONS = 25
# Detections without heading: how many are kept, and how far apart (m, along their
# main axis) the detected positions must lie before they define a rotation (points
# on a line do; points bunched together do not).
POINT_WINDOW = 60
POINT_MIN_SPREAD = 1.0


def transform_from_detections(my_pose: np.ndarray, their_pose: np.ndarray,
                              mine: np.ndarray | None, theirs: np.ndarray | None
                              ) -> np.ndarray | None:
    """The neighbour's frame expressed in mine (18): T = x_k ⊕ rho ⊖ x_k'.

    my_pose, their_pose : shape (3,), each robot's pose estimate in its own frame;
    mine : shape (3,) my detection of the neighbour (range, bearing, relative heading);
    theirs : shape (3,) the neighbour's detection of me. Either may be None; with both
    (communication type 1) the two estimates are averaged.  ->  shape (3,) or None
    """
    estimates = []
    if mine is not None:
        them_in_mine = compose(my_pose, pose_from_detection(mine))
        estimates.append(compose(them_in_mine, inverse(their_pose)))
    if theirs is not None:
        me_in_theirs = compose(their_pose, pose_from_detection(theirs))
        estimates.append(compose(my_pose, inverse(me_in_theirs)))
    if not estimates:
        return None
    if len(estimates) == 1:
        return estimates[0]
    return mean_pose(np.array(estimates), np.full(len(estimates), 1.0 / len(estimates)))


class TransformEvidence:
    """Estimates of one transform from successive detections, fused in information
    form around the first (headings wrapped). Only the detection noise is independent
    from one detection to the next: the robots' pose errors in their own frames persist
    over many timesteps, so their share of the covariance does not shrink as
    detections accumulate."""

    def __init__(self, T: np.ndarray, P_pose: np.ndarray, P_det: np.ndarray) -> None:
        self._ref = T.copy()
        self._Y = np.zeros((3, 3))
        self._y = np.zeros(3)
        self._Y_det = np.zeros((3, 3))
        self._P_pose = np.zeros((3, 3))
        self.count = 0
        self.add(T, P_pose, P_det)

    def add(self, T: np.ndarray, P_pose: np.ndarray, P_det: np.ndarray) -> None:
        d = T - self._ref
        d[2] = wrap_angle(d[2])
        Yi = np.linalg.inv(P_pose + P_det)
        self._Y += Yi
        self._y += Yi @ d
        self._Y_det += np.linalg.inv(P_det)
        self._P_pose += P_pose
        self.count += 1

    def estimate(self) -> tuple[np.ndarray, np.ndarray]:
        """The fused transform, shape (3,), and its covariance, shape (3, 3): the
        detection noise averaged down, plus the pose uncertainty of a single detection
        (the mean over detections)."""
        T = self._ref + np.linalg.solve(self._Y, self._y)
        T[2] = wrap_angle(T[2])
        P = np.linalg.inv(self._Y_det) + self._P_pose / self.count
        return T, 0.5 * (P + P.T)

    def ready(self) -> bool:
        """Whether the estimate is good enough to adopt the frame: the heading known to
        ``ADOPT_SIGMA_HEADING``, or the detection noise averaged down below the robots'
        own heading uncertainty (more detections would hardly help), or enough
        detections."""
        heading_det = np.linalg.inv(self._Y_det)[2, 2]
        heading_pose = self._P_pose[2, 2] / self.count
        return bool(self.count >= ADOPT_MAX_DETECTIONS
                    or heading_det + heading_pose <= ADOPT_SIGMA_HEADING**2
                    or heading_det <= heading_pose)


class FrameTable:
    """Transforms between frames learnt from detections, shared with neighbours.

    Entries are (a, b) -> T: frame a expressed in frame b. ``find`` chains them (and
    their inverses) breadth-first.
    """

    def __init__(self) -> None:
        self._table: dict[tuple[int, int], np.ndarray] = {}

    def add(self, a: int, b: int, T: np.ndarray) -> None:
        if a != b:
            self._table[(a, b)] = np.asarray(T, dtype=float).copy()

    def merge(self, frm: np.ndarray, to: np.ndarray, Ts: np.ndarray) -> None:
        """Add entries another robot knows, keeping our own where both know one.

        frm, to : shape (F,);  Ts : shape (F, 3)
        """
        for a, b, T in zip(frm.tolist(), to.tolist(), Ts, strict=True):
            if (a, b) not in self._table and (b, a) not in self._table:
                self.add(a, b, T)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The table as (from (F,), to (F,), T (F, 3)) arrays, in a fixed order."""
        keys = sorted(self._table)
        frm = np.array([k[0] for k in keys], dtype=np.int64)
        to = np.array([k[1] for k in keys], dtype=np.int64)
        Ts = np.array([self._table[k] for k in keys], dtype=float).reshape(-1, 3)
        return frm, to, Ts

    def find(self, a: int, b: int) -> np.ndarray | None:
        """Frame a expressed in frame b, chaining known transforms; None if unknown."""
        if a == b:
            return np.zeros(3)
        edges: dict[int, list[tuple[int, np.ndarray]]] = {}
        for (x, y), T in sorted(self._table.items()):
            edges.setdefault(x, []).append((y, T))
            edges.setdefault(y, []).append((x, inverse(T)))
        seen = {a: np.zeros(3)}
        queue = deque([a])
        while queue:
            x = queue.popleft()
            for y, T in edges.get(x, []):
                if y not in seen:
                    # x in y is T; a in x is seen[x]; so a in y is T ⊕ seen[x].
                    seen[y] = compose(T, seen[x])
                    if y == b:
                        return seen[y]
                    queue.append(y)
        return None

    def __len__(self) -> int:
        return len(self._table)


def detection_transform(my_pose: np.ndarray, my_cov: np.ndarray, their_pose: np.ndarray,
                        their_cov: np.ndarray, mine: np.ndarray | None,
                        theirs: np.ndarray | None, det_cov: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The transform of ``transform_from_detections`` and its covariance, propagated
    (by a numerical Jacobian) from both robots' pose uncertainty and from the detection
    noise, the two parts apart.

    my_cov, their_cov, det_cov : shape (3, 3)
    ->  (T shape (3,), P_pose shape (3, 3), P_det shape (3, 3)) or None
    """
    T = transform_from_detections(my_pose, their_pose, mine, theirs)
    if T is None:
        return None
    dets = [d for d in (mine, theirs) if d is not None]
    x0 = np.concatenate([my_pose, their_pose, *dets])
    C = np.zeros((x0.size, x0.size))
    for k, c in enumerate([my_cov, their_cov] + [det_cov] * len(dets)):
        C[3 * k:3 * k + 3, 3 * k:3 * k + 3] = c

    def f(x: np.ndarray) -> np.ndarray:
        d = iter(np.split(x[6:], len(dets)))
        out = transform_from_detections(x[:3], x[3:6],
                                        next(d) if mine is not None else None,
                                        next(d) if theirs is not None else None)
        assert out is not None
        out[2] = wrap_angle(out[2] - T[2])
        return out

    h = 1e-6
    J = np.empty((3, x0.size))
    for i in range(x0.size):
        e = np.zeros(x0.size)
        e[i] = h
        J[:, i] = (f(x0 + e) - f(x0 - e)) / (2 * h)
    P_pose = J[:, :6] @ C[:6, :6] @ J[:, :6].T
    P_det = J[:, 6:] @ C[6:, 6:] @ J[:, 6:].T
    return T, 0.5 * (P_pose + P_pose.T), 0.5 * (P_det + P_det.T)


def fuse_transform(T0: np.ndarray, P0: np.ndarray,
                   mine: tuple[np.ndarray, np.ndarray, np.ndarray],
                   theirs: tuple[np.ndarray, np.ndarray, np.ndarray], known: bool,
                   gate: float, margin: float = 0.0, rounds: int = 5,
                   compiled: bool = False) -> np.ndarray:
    """The transform T (the neighbour's frame in mine) that best agrees with both its
    prior estimate T0 (covariance P0: from a detection or the frame table) and the
    landmarks both maps hold: Gauss-Newton on

        (T - T0)^T P0^-1 (T - T0) + sum_f r_f^T (Sigma_f + R Sigma'_f R^T)^-1 r_f,
        r_f = T ⊕ q_f - p_f  (q_f theirs in their frame, p_f mine in my frame).

    Shared landmarks are those with the same label (known association) or, under T0,
    the pairs of a gated one-to-one assignment (unknown association); with ``margin``
    > 0 only pairs whose d2 is at least ``margin`` below that of every other pair of
    either landmark (``unambiguous_pairs``): in a map whose landmarks stand closer than
    their spread, an assignment pairs them at random and turns the frame. With none,
    T0 is returned. ``compiled``: the assignment through ``agents.fusion_kernels``.

    mine, theirs : (means (A, 2), covs (A, 2, 2), labels (A,)), each in its own frame
    ->  shape (3,)
    """
    p_means, p_covs, p_labels = mine
    q_means, q_covs, q_labels = theirs
    if known:
        _, ia, ib = np.intersect1d(p_labels, q_labels, return_indices=True)
    else:
        pts = transform_points(T0, q_means)
        covs = transform_covs(T0, q_covs) + TRANSFORM_SLACK * np.eye(2)
        # Labels are ignored here: under a wrong T0, shared labels may be wrong too.
        if margin > 0:
            ia, ib = unambiguous_pairs(p_means, p_covs, pts, covs, gate, margin)
        else:
            ia, ib = match_indices(p_means, p_covs, np.full(p_labels.shape, -1), pts, covs,
                                   np.full(q_labels.shape, -2), gate, compiled)
    if ia.size == 0:
        return T0
    T, _ = solve_rigid(T0, p_means[ia], q_means[ib], p_covs[ia], q_covs[ib],
                       (T0, np.linalg.inv(P0)), rounds)
    return T


def solve_rigid(T: np.ndarray, p: np.ndarray, q: np.ndarray, p_covs: np.ndarray,
                q_covs: np.ndarray, prior: tuple[np.ndarray, np.ndarray] | None = None,
                rounds: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton for the rigid transform T with p_i ≈ T ⊕ q_i, each pair weighted by
    (Sigma_p + R Sigma_q R^T)^-1, optionally with a prior (T0, information Y0).

    T : shape (3,) start;  p, q : shape (P, 2);  p_covs, q_covs : shape (P, 2, 2)
    ->  T shape (3,), its information matrix shape (3, 3)
    """
    T = T.copy()
    H = np.zeros((3, 3))
    for _ in range(rounds):
        c, s = np.cos(T[2]), np.sin(T[2])
        R = np.array([[c, -s], [s, c]])
        r = T[:2] + q @ R.T - p  # (P, 2)
        W = np.linalg.inv(p_covs + R @ q_covs @ R.T)  # (P, 2, 2)
        J = np.zeros((p.shape[0], 2, 3))
        J[:, 0, 0] = J[:, 1, 1] = 1.0
        J[:, 0, 2] = -s * q[:, 0] - c * q[:, 1]
        J[:, 1, 2] = c * q[:, 0] - s * q[:, 1]
        Jt_W = np.swapaxes(J, 1, 2) @ W  # (P, 3, 2)
        H = (Jt_W @ J).sum(axis=0)
        g = (Jt_W @ r[:, :, None])[:, :, 0].sum(axis=0)
        if prior is not None:
            d = T - prior[0]
            d[2] = wrap_angle(d[2])
            H = H + prior[1]
            g = g + prior[1] @ d
        T = T - np.linalg.solve(H, g)
        T[2] = wrap_angle(T[2])
    return T, H


def procrustes(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Least-squares rigid transform T with p ≈ T ⊕ q (unweighted, closed form).

    p, q : shape (P, 2)  ->  shape (3,)
    """
    cp, cq = p.mean(axis=0), q.mean(axis=0)
    a, b = q - cq, p - cp
    th = np.arctan2((a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum(), (a * b).sum())
    c, s = np.cos(th), np.sin(th)
    t = cp - np.array([c * cq[0] - s * cq[1], s * cq[0] + c * cq[1]])
    return np.array([t[0], t[1], wrap_angle(th)])


class PointEvidence:
    """Detections that give range and bearing but no relative heading (recorded data):
    each pairs one robot's position seen in both frames (p in mine, q in the
    neighbour's). A window of them fixes the transform by least squares once the
    detected positions are spread out enough to define a rotation."""

    def __init__(self, window: int = POINT_WINDOW) -> None:
        self._pairs: deque[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = \
            deque(maxlen=window)

    def __len__(self) -> int:
        return len(self._pairs)

    def add(self, p: np.ndarray, q: np.ndarray, p_cov: np.ndarray, q_cov: np.ndarray) -> None:
        """p, q : shape (2,) the same point in my frame and in the neighbour's;
        p_cov, q_cov : shape (2, 2) their covariances."""
        self._pairs.append((p, q, p_cov, q_cov))

    def estimate(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The transform (neighbour's frame in mine) and its covariance, or None while
        there are fewer than three pairs or their geometry is degenerate (the points
        bunched together: no rotation is defined)."""
        if len(self._pairs) < 3:
            return None
        p, q, p_covs, q_covs = (np.array(x) for x in zip(*self._pairs, strict=True))
        if np.sqrt(max(np.linalg.eigvalsh(np.cov(q.T))[-1], 0.0)) < POINT_MIN_SPREAD:
            return None
        T, H = solve_rigid(procrustes(p, q), p, q, p_covs, q_covs)
        return T, np.linalg.inv(H)

    def ready(self) -> bool:
        found = self.estimate()
        return found is not None and bool(found[1][2, 2] <= ADOPT_SIGMA_HEADING**2
                                          or len(self) >= ADOPT_MAX_DETECTIONS)
