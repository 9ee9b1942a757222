"""Global data association (20)-(22): which landmarks of two robots are the same.

Landmarks already carrying the same label are the same. The others are paired by a
gated, one-to-one nearest-neighbour assignment on the Mahalanobis distance of the two
best particles' estimates (in the common frame); a pair then takes the smaller of its
two labels on both robots, so that the label tables converge by min-consensus (22).
"""

from __future__ import annotations

import numpy as np

from agents import kernels
from agents.linalg import inv2, mahalanobis2
from agents.particles import ParticleSet

_FAR = 1e12


def unshared(labels_a: np.ndarray, labels_b: np.ndarray, compiled: bool = False
             ) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the labels of ``a`` that ``b`` lacks and of those of ``b`` that ``a``
    lacks, each ascending. ``compiled``: through ``agents.fusion_kernels``.

    labels_a : shape (A,);  labels_b : shape (B,)  ->  two int arrays
    """
    if compiled:
        return kernels.fusion().unshared(labels_a, labels_b)
    # A few hundred labels at most: the full comparison beats np.isin's sorting.
    same = labels_a[:, None] == labels_b[None, :]
    return np.nonzero(~same.any(axis=1))[0], np.nonzero(~same.any(axis=0))[0]


def pairwise_d2(means_a: np.ndarray, covs_a: np.ndarray, means_b: np.ndarray,
                covs_b: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis distance of every landmark of ``a`` to every one of ``b``
    under the sum of their covariances.

    means_* : shape (A, 2) / (B, 2);  covs_* : shape (A, 2, 2) / (B, 2, 2)  ->  (A, B)
    """
    S_inv, _ = inv2(covs_a[:, None] + covs_b[None, :])
    return mahalanobis2(means_a[:, None, :] - means_b[None, :, :], S_inv)


def assignment(cost: np.ndarray, compiled: bool) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of the one-to-one assignment of least total cost, ascending rows:
    ``scipy.optimize.linear_sum_assignment`` (the reference, imported only here: its
    import took a tenth of an agent's start-up), or the same search compiled
    (``compiled``, the same pairs).

    cost : shape (R, C), finite  ->  two int arrays, shape (min(R, C),)
    """
    if compiled:
        return kernels.fusion().assign(cost)
    from scipy.optimize import linear_sum_assignment
    return linear_sum_assignment(cost)


def match_indices(means_a: np.ndarray, covs_a: np.ndarray, labels_a: np.ndarray,
                  means_b: np.ndarray, covs_b: np.ndarray, labels_b: np.ndarray,
                  gate: float, compiled: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Indices (ia, ib) of landmarks judged the same, among those whose labels the other
    map lacks: a one-to-one assignment on the Mahalanobis distance, within ``gate``.
    ``compiled``: the labels compared and the assignment solved through
    ``agents.fusion_kernels`` (the same pairs).

    means_* : shape (A, 2) / (B, 2);  covs_* : shape (A, 2, 2) / (B, 2, 2);
    labels_* : shape (A,) / (B,);  gate : chi-square bound  ->  two int arrays, shape (P,)
    """
    ia, ib = unshared(labels_a, labels_b, compiled)
    return match_among(means_a, covs_a, ia, means_b, covs_b, ib, gate, compiled)


def match_among(means_a: np.ndarray, covs_a: np.ndarray, ia: np.ndarray,
                means_b: np.ndarray, covs_b: np.ndarray, ib: np.ndarray, gate: float,
                compiled: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """``match_indices`` once its candidates are known: the landmarks ``ia`` of a and
    ``ib`` of b (``unshared``). ->  two int arrays, shape (P,), of indices into a and b
    """
    if ia.size == 0 or ib.size == 0:
        return ia[:0], ib[:0]
    d2 = pairwise_d2(means_a[ia], covs_a[ia], means_b[ib], covs_b[ib])
    # NaN, +inf and -inf (a covariance sum that is singular in floating point) never
    # match: the assignment is defined for finite costs only.
    cost = np.where(np.isfinite(d2) & (d2 < gate), d2, _FAR)
    rows, cols = assignment(cost, compiled)
    ok = cost[rows, cols] < _FAR
    return ia[rows[ok]], ib[cols[ok]]


def unambiguous_pairs(means_a: np.ndarray, covs_a: np.ndarray, means_b: np.ndarray,
                      covs_b: np.ndarray, gate: float, margin: float
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Indices (ia, ib) of the pairs of landmarks within ``gate`` (Mahalanobis,
    chi-square) whose d2 is at least ``margin`` (> 0) below that of every other pair of
    either landmark: where a landmark has two candidates about as near, no assignment
    can tell which is right.

    means_* : shape (A, 2) / (B, 2);  covs_* : shape (A, 2, 2) / (B, 2, 2)
    ->  two int arrays, shape (P,), ``ia`` ascending
    """
    if len(means_a) == 0 or len(means_b) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    d2 = pairwise_d2(means_a, covs_a, means_b, covs_b)  # (A, B)
    ia = np.arange(len(means_a))
    ib = np.argmin(d2, axis=1)
    best = d2[ia, ib]
    # The runner-up of each row and of each column (+inf where there is none); a pair
    # that beats both by the margin is its row's and its column's minimum.
    row2 = np.partition(d2, 1, axis=1)[:, 1] if d2.shape[1] > 1 else np.full(len(ia), np.inf)
    col2 = (np.partition(d2, 1, axis=0)[1] if d2.shape[0] > 1
            else np.full(d2.shape[1], np.inf))[ib]
    keep = (best < gate) & (row2 - best >= margin) & (col2 - best >= margin)
    return ia[keep], ib[keep]


def best_map(ps: ParticleSet) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The best particle's landmarks: means (M, 2), covs (M, 2, 2), labels (M,)."""
    i = ps.best()
    used = ps.labels[i] >= 0
    return ps.means[i, used], ps.covs[i, used], ps.labels[i, used]


def best_labels(ps: ParticleSet) -> np.ndarray:
    """The labels of ``best_map`` alone, shape (M,)."""
    labels = ps.labels[ps.best()]
    return labels[labels >= 0]


def relabel(labels: np.ndarray, old: np.ndarray, new: np.ndarray) -> np.ndarray:
    """Replace label old[j] by new[j] everywhere.

    labels : shape (...);  old, new : shape (P,), old unique  ->  shape (...)
    """
    if old.size == 0:
        return labels
    order = np.argsort(old)
    old_s, new_s = old[order], new[order]
    pos = np.searchsorted(old_s, labels).clip(0, old_s.size - 1)
    hit = old_s[pos] == labels
    return np.where(hit, new_s[pos], labels)


def duplicate_slots(labels: np.ndarray) -> np.ndarray:
    """Slots whose label already occurs at a lower slot of the same particle.

    labels : shape (N, C)  ->  bool, shape (N, C)
    """
    order = np.argsort(labels, axis=1, kind="stable")
    s = np.take_along_axis(labels, order, axis=1)
    dup_sorted = np.zeros(labels.shape, dtype=bool)
    dup_sorted[:, 1:] = (s[:, 1:] == s[:, :-1]) & (s[:, 1:] >= 0)
    dup = np.zeros(labels.shape, dtype=bool)
    np.put_along_axis(dup, order, dup_sorted, axis=1)
    return dup


def unify(ps: ParticleSet, pairs: np.ndarray, mine_first: bool = True) -> int:
    """Give each matched pair the smaller of its labels in this robot's particles.

    pairs : shape (P, 2) of (this robot's label, the neighbour's label) if
    ``mine_first``, else the reverse. Returns the number of slots dropped because a
    particle then held one label twice.
    """
    if pairs.size == 0:
        return 0
    mine = pairs[:, 0] if mine_first else pairs[:, 1]
    target = pairs.min(axis=1)
    change = mine != target
    ps.labels = relabel(ps.labels, mine[change], target[change])
    dup = duplicate_slots(ps.labels)
    ps.delete(dup)
    return int(dup.sum())
