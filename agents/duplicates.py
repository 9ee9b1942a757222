"""Duplicate landmarks in one robot's map: find them and merge them.

A landmark is mapped twice when an observation of it fell outside every gate (a robot
back after a loop with drift) or when a neighbour's estimate of it was not paired with
ours (the transform between the maps was off). Two estimates are taken for one landmark
when they are compatible with each other (Mahalanobis, with a floor for the error that
the claimed covariances leave out: FastSLAM's are conditional on each particle's pose)
and were never observed in the same scan: a sensor sees a landmark once per scan, so
two labels matched to distinct observations of one scan are two landmarks, however close.
"""

from __future__ import annotations

import numpy as np

from agents.fastslam import observation_model
from agents.global_association import relabel
from agents.linalg import inv2, mahalanobis2
from agents.particles import ParticleSet
from agents.se2 import wrap_angle


def scan_matches(pose: np.ndarray, means: np.ndarray, covs: np.ndarray, obs: np.ndarray,
                 R: np.ndarray, gate: float, reach: float) -> np.ndarray:
    """The landmarks that a scan's observations match one to one (the likeliest pair
    first, within ``gate``) from ``pose``: those seen in that scan. Landmarks farther
    than ``reach`` from the pose are not candidates.

    pose : shape (3,);  means : shape (M, 2);  covs : shape (M, 2, 2);
    obs : shape (Z, 2) range, bearing;  R : shape (2, 2)  ->  indices into M, shape (K,)
    """
    d = means - pose[:2]
    cand = np.nonzero((d * d).sum(-1) < reach**2)[0]
    if not (cand.size and obs.shape[0]):
        return np.zeros(0, np.intp)
    zhat, _, S = observation_model(pose[None, :], means[cand], covs[cand], R)
    S_inv, det = inv2(S)
    nu = obs[:, None, :] - zhat[None, :, :]  # (Z, K, 2)
    nu[..., 1] = wrap_angle(nu[..., 1])
    d2 = mahalanobis2(nu, S_inv[None])
    score = np.where(d2 < gate, d2 + np.log(det)[None, :], np.inf)  # (Z, K)
    # ``fastslam.assign_one_to_one`` for one particle: the gated pairs best first (ties
    # in row-major order, as its argmin takes them), each observation and landmark once.
    flat = np.nonzero(np.isfinite(score.ravel()))[0]
    flat = flat[np.argsort(score.ravel()[flat], kind="stable")]
    z_used, k_used, seen = set(), set(), []
    for z, k in zip(*np.divmod(flat, score.shape[1]), strict=True):
        if z not in z_used and k not in k_used:
            z_used.add(z)
            k_used.add(k)
            seen.append(cand[k])
    return np.array(seen, dtype=np.intp)


class CoSeen:
    """Pairs of labels observed in one scan, so known to be distinct landmarks. Only
    pairs nearer than ``radius`` metres are kept: farther ones are never merge
    candidates."""

    def __init__(self, radius: float) -> None:
        self.radius = radius
        self._pairs: set[tuple[int, int]] = set()

    def __len__(self) -> int:
        return len(self._pairs)

    def add_scan(self, labels: np.ndarray, means: np.ndarray) -> None:
        """Record every pair among one scan's landmarks within ``radius``.

        labels : shape (K,);  means : shape (K, 2) their positions
        """
        if labels.shape[0] < 2:
            return
        d = means[:, None, :] - means[None, :, :]
        i, j = np.nonzero(np.triu((d * d).sum(-1) < self.radius**2, k=1))
        a, b = labels[i], labels[j]
        self._pairs.update(zip(np.minimum(a, b).tolist(), np.maximum(a, b).tolist(),
                               strict=True))

    def contains(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Whether each pair (a[i], b[i]) was seen together.  ->  bool, shape (P,)"""
        lo, hi = np.minimum(a, b).tolist(), np.maximum(a, b).tolist()
        return np.array([p in self._pairs for p in zip(lo, hi, strict=True)], dtype=bool)

    def relabel(self, old: np.ndarray, new: np.ndarray) -> None:
        """Label old[j] is now new[j] (a merge, or the min-consensus of labels)."""
        if old.size == 0 or not self._pairs:
            return
        pairs = np.array(sorted(self._pairs), dtype=np.int64)
        pairs = relabel(pairs, old, new)
        keep = pairs[:, 0] != pairs[:, 1]
        self._pairs = set(zip(pairs[keep].min(axis=1).tolist(),
                              pairs[keep].max(axis=1).tolist(), strict=True))


def find_duplicates(means: np.ndarray, covs: np.ndarray, labels: np.ndarray,
                    coseen: CoSeen, gate: float, floor: float) -> np.ndarray:
    """Pairs of labels of one map that stand for one landmark: within ``gate``
    (chi-square, 2 dof) under the sum of their covariances plus ``floor``^2 I, and never
    seen in one scan (nor farther apart than ``coseen.radius``, beyond which it does not
    record). Each label is in one pair at most, the nearest pairs first.

    means : shape (M, 2);  covs : shape (M, 2, 2);  labels : shape (M,)
    ->  shape (P, 2) int64: (label kept, label merged into it); the kept is the smaller
    """
    m = means.shape[0]
    if m < 2:
        return np.zeros((0, 2), np.int64)
    d = means[:, None, :] - means[None, :, :]
    i, j = np.nonzero(np.triu((d * d).sum(-1) < coseen.radius**2, k=1))
    S_inv, _ = inv2(covs[i] + covs[j] + floor**2 * np.eye(2))
    d2 = mahalanobis2(means[i] - means[j], S_inv)
    ok = d2 < gate
    i, j, d2 = i[ok], j[ok], d2[ok]
    if i.size == 0:
        return np.zeros((0, 2), np.int64)
    ok = ~coseen.contains(labels[i], labels[j])
    i, j, d2 = i[ok], j[ok], d2[ok]
    order = np.argsort(d2, kind="stable")
    used = np.zeros(m, dtype=bool)
    pairs = []
    for a, b in zip(i[order].tolist(), j[order].tolist(), strict=True):
        if not (used[a] or used[b]):
            used[a] = used[b] = True
            pairs.append((min(labels[a], labels[b]), max(labels[a], labels[b])))
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


def merge_labels(ps: ParticleSet, pairs: np.ndarray) -> int:
    """Merge each pair (keep, drop) of labels in every particle: where a particle holds
    both, the estimate with the larger existence count stays, under ``keep``; where it
    holds ``drop`` alone, that becomes ``keep``. Returns the slots emptied.

    pairs : shape (P, 2), labels unique across the array
    """
    if pairs.size == 0:
        return 0
    width = ps.width
    labels = ps.labels[:, :width]
    keep, drop = pairs[:, 0], pairs[:, 1]
    # Per particle and pair, the slot of each label (-1: absent).
    hit_k = labels[:, :, None] == keep[None, None, :]  # (N, W, P)
    hit_d = labels[:, :, None] == drop[None, None, :]
    slot_k = np.where(hit_k.any(axis=1), hit_k.argmax(axis=1), -1)  # (N, P)
    slot_d = np.where(hit_d.any(axis=1), hit_d.argmax(axis=1), -1)
    counts = ps.counts[:, :width]
    rows = np.arange(ps.n)[:, None]
    both = (slot_k >= 0) & (slot_d >= 0)
    c_k = np.where(both, counts[rows, np.maximum(slot_k, 0)], 0)
    c_d = np.where(both, counts[rows, np.maximum(slot_d, 0)], 0)
    dead = np.zeros(ps.labels.shape, dtype=bool)
    lose_k = both & (c_d > c_k)
    r, p = np.nonzero(both & ~lose_k)
    dead[r, slot_d[r, p]] = True
    r, p = np.nonzero(lose_k)
    dead[r, slot_k[r, p]] = True
    ps.labels[:, :width] = relabel(labels, drop, keep)  # survivors carry ``keep``
    ps.delete(dead)
    return int(dead.sum())
