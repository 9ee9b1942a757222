"""Global frame agreement (17)-(19): transforms between robots' local frames from
relative detections, a table of known transforms for robots that meet again without a
detection (communication type 3), and refinement of a transform from shared landmarks.

Convention: a transform ``T`` of frame a "in" frame b is the pose of a's origin in b,
so a pose p given in a is ``compose(T, p)`` in b.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from agents.global_association import match_indices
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
MIN_SHARED = 4  # shared landmarks needed to trust an alignment
MIN_SPREAD = 2.0  # their spread (m, smallest principal axis) so the rotation is defined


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
        frm = np.array([k[0] for k in keys], dtype=np.int32)
        to = np.array([k[1] for k in keys], dtype=np.int32)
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


def align_points(src: np.ndarray, dst: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Least-squares rigid transform T with dst ≈ T ⊕ src (weighted 2-D Procrustes).

    src, dst : shape (P, 2);  weights : shape (P,)  ->  shape (3,)
    """
    w = weights / weights.sum()
    cs, cd = w @ src, w @ dst
    a, b = src - cs, dst - cd
    # Rotation maximising sum w (b · R a): angle of sum w (a x b, a · b).
    num = (w * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])).sum()
    den = (w * (a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1])).sum()
    th = np.arctan2(num, den)
    c, s = np.cos(th), np.sin(th)
    t = cd - np.array([c * cs[0] - s * cs[1], s * cs[0] + c * cs[1]])
    return np.array([t[0], t[1], wrap_angle(th)])


def refine_transform(T: np.ndarray, mine: tuple[np.ndarray, np.ndarray, np.ndarray],
                     theirs: tuple[np.ndarray, np.ndarray, np.ndarray], known: bool,
                     gate: float, rounds: int = 3) -> np.ndarray:
    """Improve T (the neighbour's frame in mine) by aligning the landmarks both maps
    share: a detection fixes the relative heading only to a few degrees, which the
    shared landmarks pin down far better. Shared landmarks are those with the same
    label (known association) or gated nearest neighbours under T; with too few of
    them, or too little spread to fix a rotation, T is kept.

    mine, theirs : (means (A, 2), covs (A, 2, 2), labels (A,)), each in its own frame
    ->  shape (3,)
    """
    m_means, m_covs, m_labels = mine
    t_means, t_covs, t_labels = theirs
    for _ in range(rounds):
        inv = inverse(T)  # my frame in theirs
        if known:
            _, ia, ib = np.intersect1d(m_labels, t_labels, return_indices=True)
        else:
            pts = transform_points(inv, m_means)
            covs = transform_covs(inv, m_covs) + TRANSFORM_SLACK * np.eye(2)
            # Labels are ignored here: under a wrong T, shared labels may be wrong too.
            none = np.full(m_labels.shape, -1), np.full(t_labels.shape, -2)
            ia, ib = match_indices(pts, covs, none[0], t_means, t_covs, none[1], gate)
        if ia.size < MIN_SHARED:
            return T
        src = m_means[ia]
        spread = np.linalg.eigvalsh(np.cov(src.T))[0] if ia.size > 2 else 0.0
        if np.sqrt(max(spread, 0.0)) < MIN_SPREAD:
            return T
        w = 1.0 / np.trace(m_covs[ia] + t_covs[ib], axis1=1, axis2=2)
        T = inverse(align_points(src, t_means[ib], w))
    return T
