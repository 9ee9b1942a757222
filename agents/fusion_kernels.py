"""The consensus kernels (numba): label alignment, the landmark fusion in information
form, the state change, the labels two maps do not share, a particle set's width and
the one-to-one assignment of global data association, as loops. At a few dozen landmarks
per particle numpy spends most of its time between operations; these do the same
arithmetic in one pass. ``agents.consensus`` keeps the numpy functions as the
reference that tests compare these with. Import through ``agents.kernels.fusion``:
this module imports numba. Its kernels call nothing of another file (as
``agents.filter_kernels`` says why).
"""

from __future__ import annotations

import numpy as np

from protocol.jit import njit


@njit(cache=True)
def information(means: np.ndarray, covs: np.ndarray, labels: np.ndarray,
                width: int) -> np.ndarray:
    """Information form (Yxx, Yxy, Yyy, yx, yy) of every used slot (zeros elsewhere).

    means : (N, C, 2);  covs : (N, C, 2, 2);  labels : (N, C)  ->  (N, width, 5)
    """
    n = means.shape[0]
    out = np.zeros((n, width, 5))
    for i in range(n):
        for s in range(width):
            if labels[i, s] < 0:
                continue
            a, b, d = covs[i, s, 0, 0], covs[i, s, 0, 1], covs[i, s, 1, 1]
            det = a * d - b * b
            yxx, yxy, yyy = d / det, -b / det, a / det
            mx, my = means[i, s, 0], means[i, s, 1]
            out[i, s, 0], out[i, s, 1], out[i, s, 2] = yxx, yxy, yyy
            out[i, s, 3] = yxx * mx + yxy * my
            out[i, s, 4] = yxy * mx + yyy * my
    return out

@njit(cache=True)
def fuse_add(acc: np.ndarray, own: np.ndarray, labels: np.ndarray, means: np.ndarray,
             covs: np.ndarray, pair: np.ndarray, align: np.ndarray,
             weight: float) -> None:
    """In place: acc += weight (Y_theirs - Y_own) over our used slots that the
    paired neighbour particle holds.

    acc, own : (N, W, 5);  labels : (N, C);  means : (N', C', 2);
    covs : (N', C', 2, 2);  pair : (N,);  align : (N, C)
    """
    n, width = acc.shape[0], acc.shape[1]
    for i in range(n):
        j = pair[i]
        for s in range(width):
            c = align[i, s]
            if c < 0 or labels[i, s] < 0:
                continue
            a, b, d = covs[j, c, 0, 0], covs[j, c, 0, 1], covs[j, c, 1, 1]
            det = a * d - b * b
            yxx, yxy, yyy = d / det, -b / det, a / det
            mx, my = means[j, c, 0], means[j, c, 1]
            acc[i, s, 0] += weight * (yxx - own[i, s, 0])
            acc[i, s, 1] += weight * (yxy - own[i, s, 1])
            acc[i, s, 2] += weight * (yyy - own[i, s, 2])
            acc[i, s, 3] += weight * ((yxx * mx + yxy * my) - own[i, s, 3])
            acc[i, s, 4] += weight * ((yxy * mx + yyy * my) - own[i, s, 4])

@njit(cache=True)
def fuse_finish(acc: np.ndarray, means: np.ndarray, covs: np.ndarray,
                labels: np.ndarray) -> None:
    """In place: each used slot's mean and covariance from its fused information.

    acc : (N, W, 5);  means : (N, C, 2);  covs : (N, C, 2, 2);  labels : (N, C)
    """
    n, width = acc.shape[0], acc.shape[1]
    for i in range(n):
        for s in range(width):
            if labels[i, s] < 0:
                continue
            yxx, yxy, yyy, yx, yy = (acc[i, s, 0], acc[i, s, 1], acc[i, s, 2],
                                     acc[i, s, 3], acc[i, s, 4])
            det = yxx * yyy - yxy * yxy
            sxx, sxy, syy = yyy / det, -yxy / det, yxx / det
            means[i, s, 0] = sxx * yx + sxy * yy
            means[i, s, 1] = sxy * yx + syy * yy
            covs[i, s, 0, 0], covs[i, s, 1, 1] = sxx, syy
            covs[i, s, 0, 1] = covs[i, s, 1, 0] = sxy

@njit(cache=True)
def _weights(log_w: np.ndarray) -> np.ndarray:
    top = log_w.max()
    w = np.exp(log_w - top)
    return w / w.sum()

@njit(cache=True)
def state_change(log_w_a: np.ndarray, poses_a: np.ndarray, labels_a: np.ndarray,
                 means_a: np.ndarray, log_w_b: np.ndarray, poses_b: np.ndarray,
                 labels_b: np.ndarray, means_b: np.ndarray, width: int) -> float:
    """``agents.consensus.state_change`` from a to b over the first ``width`` slots
    (both sets hold at least that many).

    log_w_* : (N,);  poses_* : (N, 3);  labels_* : (N, C);  means_* : (N, C, 2)
    """
    n = log_w_a.shape[0]
    wa, wb = _weights(log_w_a), _weights(log_w_b)
    big = 0.0
    for i in range(n):
        big = max(big, abs(wb[i] - wa[i]) * n, abs(poses_b[i, 0] - poses_a[i, 0]),
                  abs(poses_b[i, 1] - poses_a[i, 1]))
        dth = (poses_b[i, 2] - poses_a[i, 2] + np.pi) % (2.0 * np.pi) - np.pi
        big = max(big, abs(dth))
        for s in range(width):
            if labels_a[i, s] != labels_b[i, s]:
                return np.inf
            if labels_a[i, s] < 0:
                continue
            for k in range(2):
                big = max(big, abs(means_b[i, s, k] - means_a[i, s, k]))
    return big

@njit(cache=True)
def change_between(log_w_a: np.ndarray, poses_a: np.ndarray, labels_a: np.ndarray,
                   means_a: np.ndarray, log_w_b: np.ndarray, poses_b: np.ndarray,
                   labels_b: np.ndarray, means_b: np.ndarray) -> float:
    """``agents.consensus.state_change`` from a to b, whole: over the columns either set
    occupies, infinite where one set has other particles or lacks such a column (one
    call where the widths and the change took three)."""
    span = max(width(labels_a), width(labels_b))
    if (labels_a.shape[0] != labels_b.shape[0] or span > labels_a.shape[1]
            or span > labels_b.shape[1]):
        return np.inf
    return state_change(log_w_a, poses_a, labels_a, means_a, log_w_b, poses_b, labels_b,
                        means_b, span)


@njit(cache=True)
def align_labels(labels: np.ndarray, other: np.ndarray) -> np.ndarray:
    """``agents.consensus.align_labels``: per row, a label the other row holds in the
    same slot is found there (the usual case between two states of one robot); any
    other, by a binary search among the other row's sorted labels, sorted only when
    one is needed.  labels : (N, C);  other : (N, C')  ->  (N, C)
    """
    n, c = labels.shape
    c_other = other.shape[1]
    out = np.full((n, c), -1, dtype=np.intp)
    for i in range(n):
        order = np.empty(0, dtype=np.intp)
        keys = np.empty(0, dtype=other.dtype)
        searched = False
        for s in range(c):
            lab = labels[i, s]
            if lab < 0:
                continue
            if s < c_other and other[i, s] == lab:  # labels are unique within a row
                out[i, s] = s
                continue
            if not searched:
                order = np.argsort(other[i])
                keys = other[i][order]
                searched = True
            k = np.searchsorted(keys, lab)
            if k < keys.shape[0] and keys[k] == lab:
                out[i, s] = order[k]
    return out


@njit(cache=True)
def missing(labels: np.ndarray, means: np.ndarray, covs: np.ndarray, width: int,
            their_labels: np.ndarray, their_counts: np.ndarray, their_means: np.ndarray,
            their_covs: np.ndarray, pair: np.ndarray, align: np.ndarray, min_count: int,
            gate: float, floor2: float) -> np.ndarray:
    """``agents.consensus._missing`` (the search of ``add_missing_landmarks``),
    compiled: the (particle, slot of its paired neighbour particle) of each landmark
    that particle holds, confirmed at
    least ``min_count`` times, that ours lacks and that lies, if ``gate`` >= 0, beyond
    that Mahalanobis distance of every landmark ours holds (under the two covariances
    plus ``floor2`` I); in row-major order.

    labels : (N, C);  means : (N, C, 2);  covs : (N, C, 2, 2);  their_* : (N', C', ...);
    pair : (N,);  align : (N, C)  ->  (K, 2)
    """
    n, their_width = pair.shape[0], their_labels.shape[1]
    out = np.empty((n * their_width, 2), dtype=np.int64)
    present = np.zeros(their_width, dtype=np.bool_)
    k = 0
    for i in range(n):
        present[:] = False
        for s in range(align.shape[1]):
            if align[i, s] >= 0:
                present[align[i, s]] = True
        j = pair[i]
        for c in range(their_width):
            if their_labels[j, c] < 0 or present[c] or their_counts[j, c] < min_count:
                continue
            near = False
            if gate >= 0.0:
                for s in range(width):
                    if labels[i, s] < 0:
                        continue
                    # As agents.linalg.inv2 and mahalanobis2 compute it.
                    a = covs[i, s, 0, 0] + their_covs[j, c, 0, 0] + floor2
                    b = covs[i, s, 0, 1] + their_covs[j, c, 0, 1]
                    cc = covs[i, s, 1, 0] + their_covs[j, c, 1, 0]
                    d = covs[i, s, 1, 1] + their_covs[j, c, 1, 1] + floor2
                    det = a * d - b * cc
                    i00, i01, i10, i11 = d / det, -b / det, -cc / det, a / det
                    nx = means[i, s, 0] - their_means[j, c, 0]
                    ny = means[i, s, 1] - their_means[j, c, 1]
                    if nx * (i00 * nx + i01 * ny) + ny * (i10 * nx + i11 * ny) < gate:
                        near = True
                        break
            if not near:
                out[k, 0], out[k, 1] = i, c
                k += 1
    return out[:k]


@njit(cache=True)
def width(labels: np.ndarray) -> int:
    """``agents.particles.ParticleSet.width``: one past the last column with an
    occupied slot, searched from the right.  labels : (N, C)"""
    n, c = labels.shape
    for s in range(c - 1, -1, -1):
        for i in range(n):
            if labels[i, s] >= 0:
                return s + 1
    return 0


@njit(cache=True)
def _absent(labels: np.ndarray, others: np.ndarray) -> np.ndarray:
    """Indices, ascending, of the entries of ``labels`` that ``others`` lacks."""
    keys = np.sort(others)
    out = np.empty(labels.shape[0], dtype=np.intp)
    k = 0
    for i in range(labels.shape[0]):
        j = np.searchsorted(keys, labels[i])
        if j >= keys.shape[0] or keys[j] != labels[i]:
            out[k] = i
            k += 1
    return out[:k]


@njit(cache=True)
def unshared(labels_a: np.ndarray, labels_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The first step of ``agents.global_association.match_indices``: indices of the
    labels of ``a`` that ``b`` lacks, and of those of ``b`` that ``a`` lacks, each
    ascending, by binary search.  labels_a : (A,);  labels_b : (B,)"""
    return _absent(labels_a, labels_b), _absent(labels_b, labels_a)


@njit(cache=True)
def _assign_wide(cost: np.ndarray) -> np.ndarray:
    """For ``cost`` (R, C) with R <= C and finite entries: the column of each row in a
    one-to-one assignment of least total cost, by shortest augmenting paths with dual
    potentials (Jonker and Volgenant; Crouse, IEEE TAES 2016), one row at a time.
    ->  int array, shape (R,)"""
    nr, nc = cost.shape
    u, v = np.zeros(nr), np.zeros(nc)
    col_of, row_of = np.full(nr, -1, np.int64), np.full(nc, -1, np.int64)
    shortest, via, left = np.empty(nc), np.empty(nc, np.int64), np.empty(nc, np.int64)
    in_rows, in_cols = np.empty(nr, np.bool_), np.empty(nc, np.bool_)
    for start in range(nr):
        # Dijkstra over the reduced costs from the free row ``start`` to a free column.
        shortest[:], via[:], in_rows[:], in_cols[:] = np.inf, -1, False, False
        for k in range(nc):
            left[k] = nc - 1 - k  # the columns not yet reached
        n_left, reach, i, sink = nc, 0.0, start, -1
        while sink < 0:
            in_rows[i] = True
            best, at = np.inf, -1
            for k in range(n_left):
                j = left[k]
                r = reach + cost[i, j] - u[i] - v[j]
                if r < shortest[j]:
                    via[j], shortest[j] = i, r
                # on a tie, a free column: the path ends sooner
                if shortest[j] < best or (shortest[j] == best and row_of[j] < 0):
                    best, at = shortest[j], k
            reach = best
            j = left[at]
            in_cols[j] = True
            n_left -= 1
            left[at] = left[n_left]
            if row_of[j] < 0:
                sink = j
            else:
                i = row_of[j]
        # Potentials that keep every reduced cost >= 0 and the path's at 0.
        u[start] += reach
        for r_ in range(nr):
            if in_rows[r_] and r_ != start:
                u[r_] += reach - shortest[col_of[r_]]
        for c_ in range(nc):
            if in_cols[c_]:
                v[c_] -= reach - shortest[c_]
        j = sink  # flip the path's pairs
        while True:
            i = via[j]
            row_of[j] = i
            col_of[i], j = j, col_of[i]
            if i == start:
                break
    return col_of


@njit(cache=True)
def assign(cost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``scipy.optimize.linear_sum_assignment`` of a finite ``cost`` (R, C): the rows
    and columns of a one-to-one assignment of min(R, C) pairs of least total cost,
    in ascending rows (on equal costs, the same pairs). Here because importing
    ``scipy.optimize`` took a tenth of an agent process's start-up.
    ->  two int arrays, shape (min(R, C),); ValueError if a cost is not finite (the
    search would not end)"""
    if not np.isfinite(cost).all():
        raise ValueError("assignment costs must be finite")
    nr, nc = cost.shape
    if nr <= nc:
        return np.arange(nr), _assign_wide(cost)
    rows = _assign_wide(cost.T.copy())  # the row of each column
    order = np.argsort(rows)
    return rows[order], order
