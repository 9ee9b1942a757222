"""The consensus updates of sections 2.F and 2.G, one iteration at a time.

A robot combines its own particle set with those of its neighbours (already in its
frame). Particles are paired by the rank of their weights (2.F, after (31)); a
neighbour's landmark matches one of ours when it has the same label (after global data
association). Averages use Metropolis weights, the form of (8) that converges to the
group average on any connected graph. Landmarks are averaged in information form
(Y = Sigma^-1, y = Y mu): a convex combination of information, i.e. covariance
intersection, so that fusing the same estimates again never makes them more certain.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from agents import kernels
from agents.linalg import inv2, logsumexp, mahalanobis2
from agents.particles import ParticleSet
from agents.se2 import mean_pose, wrap_angle


@dataclass(slots=True, eq=False)
class NeighbourView:
    """One neighbour's particle set as used by one update, aligned to ours.

    weight : its Metropolis weight;  pair : shape (N,), the neighbour particle paired
    with each of ours;  align : shape (N, C), for each of our slots the slot of the
    paired neighbour particle holding the same label (-1: none);  pose_of_me :
    shape (N, 3), the paired neighbour particle's estimate of our pose from its
    detection of us, or None;  pose_of_me_cov : shape (3, 3), its uncertainty.
    """

    robot: int
    weight: float
    log_w: np.ndarray
    poses: np.ndarray
    means: np.ndarray
    covs: np.ndarray
    labels: np.ndarray
    counts: np.ndarray
    pair: np.ndarray
    align: np.ndarray
    pose_of_me: np.ndarray | None = None
    pose_of_me_cov: np.ndarray | None = None


def metropolis_weights(degree: int, neighbour_degrees: np.ndarray) -> tuple[float, np.ndarray]:
    """Metropolis-Hastings weights: w_kj = 1 / (1 + max(d_k, d_j)), w_kk = 1 - sum w_kj.

    neighbour_degrees : shape (J,)  ->  (w_kk, shape (J,))
    """
    w = 1.0 / (1.0 + np.maximum(degree, neighbour_degrees).astype(float))
    return float(1.0 - w.sum()), w


def rank_pairing(log_w_mine: np.ndarray, log_w_theirs: np.ndarray) -> np.ndarray:
    """Pair our r-th heaviest particle with the neighbour's r-th heaviest (scaled by rank
    quantile when the counts differ); ties broken by index.

    log_w_mine : shape (N,);  log_w_theirs : shape (N',)  ->  int array, shape (N,)
    """
    n, m = log_w_mine.shape[0], log_w_theirs.shape[0]
    mine = np.argsort(-log_w_mine, kind="stable")
    theirs = np.argsort(-log_w_theirs, kind="stable")
    pair = np.empty(n, dtype=np.intp)
    pair[mine] = theirs[(np.arange(n) * m) // n]
    return pair


def align_labels(labels: np.ndarray, other: np.ndarray, compiled: bool = False) -> np.ndarray:
    """For each slot of each particle, the slot of the matching row of ``other`` with
    the same label, or -1 (labels are unique within a row). ``compiled``: through
    ``agents.fusion_kernels``.

    labels : shape (N, C);  other : shape (N, C')  ->  int array, shape (N, C)
    """
    if compiled:
        return kernels.fusion().align_labels(labels, other)
    n, c = labels.shape
    out = np.full((n, c), -1, dtype=np.intp)
    va, vb = labels >= 0, other >= 0
    if not va.any() or not vb.any():
        return out
    _, codes = np.unique(np.concatenate([labels[va], other[vb]]), return_inverse=True)
    u = int(codes.max()) + 1
    ra, ca = np.nonzero(va)
    rb, cb = np.nonzero(vb)
    key_a = ra * u + codes[: ra.size]
    key_b = rb * u + codes[ra.size:]
    order = np.argsort(key_b)
    sorted_b = key_b[order]
    pos = np.searchsorted(sorted_b, key_a).clip(0, sorted_b.size - 1)
    hit = sorted_b[pos] == key_a
    out[ra[hit], ca[hit]] = cb[order[pos[hit]]]
    return out


def _gather(arr: np.ndarray, view: NeighbourView, width: int) -> np.ndarray:
    """The paired neighbour particle's value for each of our first ``width`` slots
    (another of its slots where ``align`` is -1; callers mask those, and skip a
    neighbour with no aligned slot at all).  arr : shape (N', C', ...)  ->  shape (N, width, ...)
    """
    n_theirs, c_theirs = arr.shape[:2]
    flat = arr.reshape((n_theirs * c_theirs, *arr.shape[2:]))
    idx = view.pair[:, None] * c_theirs + np.maximum(view.align[:, :width], 0)
    return np.take(flat, idx, axis=0)  # several times faster than flat[idx]


def _information(means: np.ndarray, covs: np.ndarray) -> tuple[np.ndarray, ...]:
    """Information form of 2-D Gaussians, as components (faster than 2x2 blocks).

    means : shape (..., 2);  covs : shape (..., 2, 2)  ->  Yxx, Yxy, Yyy, yx, yy : (...)
    """
    a, b, d = covs[..., 0, 0], covs[..., 0, 1], covs[..., 1, 1]
    det = a * d - b * b
    yxx, yxy, yyy = d / det, -b / det, a / det
    mx, my = means[..., 0], means[..., 1]
    return yxx, yxy, yyy, yxx * mx + yxy * my, yxy * mx + yyy * my


def fuse_landmarks(ps: ParticleSet, views: list[NeighbourView], self_weight: float,
                   compiled: bool = False) -> None:
    """Average each of our landmarks with the neighbours' estimates of it in information
    form; a neighbour lacking it contributes our own estimate (its weight stays home).
    ``compiled``: through the kernels of ``agents.fusion_kernels`` (same arithmetic).

    Y = sum_j w_j Sigma_j^-1,  y = sum_j w_j Sigma_j^-1 mu_j,  Sigma = Y^-1, mu = Sigma y
    """
    width = ps.width
    if width == 0 or not views:
        return
    if compiled:
        k = kernels.fusion()
        own_info = k.information(ps.means, ps.covs, ps.labels, width)
        acc_info = own_info.copy()
        for v in views:
            k.fuse_add(acc_info, own_info, ps.labels, v.means, v.covs, v.pair, v.align,
                       v.weight)
        k.fuse_finish(acc_info, ps.means, ps.covs, ps.labels)
        return
    mine = ps.labels[:, :width] >= 0
    own = _information(ps.means[:, :width], ps.covs[:, :width])
    # Weights sum to one, so Y = Y_own + sum_j w_j [j has it] (Y_j - Y_own).
    acc = [c.copy() for c in own]
    for v in views:
        has = (v.align[:, :width] >= 0) & mine
        if not has.any():
            continue
        with np.errstate(divide="ignore", invalid="ignore"):  # unaligned slots: masked
            theirs = _information(_gather(v.means, v, width), _gather(v.covs, v, width))
        for total, o, t in zip(acc, own, theirs, strict=True):
            total += np.where(has, v.weight * (t - o), 0.0)
    yxx, yxy, yyy, yx, yy = acc
    det = yxx * yyy - yxy * yxy
    sxx, sxy, syy = yyy / det, -yxy / det, yxx / det
    means = ps.means[:, :width]
    covs = ps.covs[:, :width]
    means[..., 0] = np.where(mine, sxx * yx + sxy * yy, means[..., 0])
    means[..., 1] = np.where(mine, sxy * yx + syy * yy, means[..., 1])
    covs[..., 0, 0] = np.where(mine, sxx, covs[..., 0, 0])
    covs[..., 0, 1] = covs[..., 1, 0] = np.where(mine, sxy, covs[..., 0, 1])
    covs[..., 1, 1] = np.where(mine, syy, covs[..., 1, 1])


def add_missing_landmarks(ps: ParticleSet, views: list[NeighbourView], min_count: int = 0,
                          gate: float | None = None, compiled: bool = False,
                          floor: float = 0.0) -> int:
    """Copy into each of our particles the landmarks its paired neighbour particles hold
    and it lacks (the union of the data association tables (20)); a label offered by
    several neighbours is taken from the first. Returns the count added.

    ``min_count``: only landmarks the neighbour has confirmed that often are taken.
    ``gate`` (chi-square): a landmark within this Mahalanobis distance of one the
    particle already holds under another label is the same one seen differently (the
    particle's own association disagreed with the best particle's), so it is not added;
    ``floor`` (m) is added to both covariances' spread there, for the error they leave out.
    ``compiled``: the search through ``agents.fusion_kernels.missing`` (same result).
    """
    if compiled:
        width, near = ps.width, -1.0 if gate is None else gate
        found = [(rc[:, 0], rc[:, 1]) for rc in (
            kernels.fusion().missing(ps.labels, ps.means, ps.covs, width, v.labels, v.counts,
                                     v.means, v.covs, v.pair, v.align, min_count, near,
                                     floor**2)
            for v in views)]
    else:
        found = [_missing(ps, v, min_count, gate, floor) for v in views]
    if not any(r.size for r, _ in found):  # the usual case, once the maps are merged
        return 0
    rows, labels, sources = [], [], []
    for k, (v, (r, c)) in enumerate(zip(views, found, strict=True)):
        rows.append(r)
        labels.append(v.labels[v.pair[r], c])
        sources.append(np.column_stack([np.full(r.size, k), v.pair[r], c]))
    row, label = np.concatenate(rows), np.concatenate(labels)
    src = np.concatenate(sources)
    order = np.lexsort((src[:, 0], label, row))  # by particle, label, then view order
    first = np.ones(order.size, dtype=bool)
    first[1:] = (row[order][1:] != row[order][:-1]) | (label[order][1:] != label[order][:-1])
    keep = order[first]
    means = np.empty((keep.size, 2))
    covs = np.empty((keep.size, 2, 2))
    counts = np.empty(keep.size, dtype=np.int16)
    for k, v in enumerate(views):
        sel = src[keep, 0] == k
        j, c = src[keep[sel], 1], src[keep[sel], 2]
        means[sel], covs[sel], counts[sel] = v.means[j, c], v.covs[j, c], v.counts[j, c]
    ps.insert(row[keep], means, covs, label[keep], counts)
    return int(keep.size)


def _missing(ps: ParticleSet, v: NeighbourView, min_count: int,
             gate: float | None, floor: float) -> tuple[np.ndarray, np.ndarray]:
    """(our particle, slot of its paired neighbour particle) of each landmark to add from
    one neighbour, in row-major order (the numpy reference of the kernel)."""
    theirs = v.labels[v.pair]  # (N, C')
    present = np.zeros(theirs.shape, dtype=bool)
    r, c = np.nonzero(v.align >= 0)
    present[r, v.align[r, c]] = True
    r, c = np.nonzero((theirs >= 0) & ~present & (v.counts[v.pair] >= min_count))
    if gate is not None and r.size:
        near = _near_existing(ps, r, v.means[v.pair[r], c],
                              v.covs[v.pair[r], c] + floor**2 * np.eye(2), gate)
        r, c = r[~near], c[~near]
    return r, c


def _near_existing(ps: ParticleSet, rows: np.ndarray, means: np.ndarray, covs: np.ndarray,
                   gate: float) -> np.ndarray:
    """Whether each candidate landmark lies within ``gate`` of a landmark its particle
    already holds.   rows : shape (K,);  means : shape (K, 2);  covs : shape (K, 2, 2)
    ->  bool, shape (K,)
    """
    width = ps.width
    d = ps.means[rows, :width] - means[:, None]
    S_inv, _ = inv2(ps.covs[rows, :width] + covs[:, None])
    d2 = np.where(ps.labels[rows, :width] >= 0, mahalanobis2(d, S_inv), np.inf)
    return (d2 < gate).any(axis=1)


def _paired_d2(ps: ParticleSet, view: NeighbourView, floor: float = 0.0
               ) -> tuple[np.ndarray, np.ndarray] | None:
    """Squared Mahalanobis distance of each of our landmarks to the paired neighbour
    particle's estimate of it, under both covariances (plus ``floor``^2 I), and which
    slots both hold; None when no slot is held by both.

    ->  (d2 shape (N, W), held shape (N, W)), W = ps.width; d2 is meaningless where
    not held
    """
    width = ps.width
    if width == 0:
        return None
    has = (view.align[:, :width] >= 0) & (ps.labels[:, :width] >= 0)
    if not has.any():
        return None
    d = ps.means[:, :width] - _gather(view.means, view, width)
    S = ps.covs[:, :width] + _gather(view.covs, view, width)
    if floor > 0:
        S = S + floor**2 * np.eye(2)
    S_inv, _ = inv2(S)
    with np.errstate(invalid="ignore", divide="ignore"):  # unaligned slots: masked
        return mahalanobis2(d, S_inv), has


def consistent(ps: ParticleSet, view: NeighbourView, gate: float, floor: float
               ) -> tuple[NeighbourView, int]:
    """The view with the landmarks that disagree with ours left out of its alignment, so
    that fusion leaves them as they are: those whose estimates are farther apart than
    ``gate`` (chi-square, 2 dof) under the sum of both covariances plus ``floor``^2 I.
    A neighbour's map must not drag a landmark that ours places elsewhere (a wrong
    association, or a frame that is off) to the middle. Also returns how many of the
    best particle's landmarks were so left out.  ->  (NeighbourView, int)
    """
    paired = _paired_d2(ps, view, floor)
    if paired is None:
        return view, 0
    d2, has = paired
    off = has & ~(d2 < gate)
    if not off.any():
        return view, 0
    align = view.align.copy()
    align[:, :ps.width][off] = -1
    return replace(view, align=align), int(off[ps.best()].sum())


def cross_log_likelihood(ps: ParticleSet, view: NeighbourView) -> np.ndarray:
    """Agreement of each of our particles with its paired neighbour particle over their
    shared landmarks ((29), in Cartesian form): sum_f -1/2 d^T (Sigma_k + Sigma_k')^-1 d,
    d = m_k - m_k'. The normalising determinant is left out so that identical maps
    score zero for every particle (identical sets are a fixed point).

    ->  shape (N,)
    """
    paired = _paired_d2(ps, view)
    if paired is None:
        return np.zeros(ps.n)
    d2, has = paired
    return np.where(has, -0.5 * d2, 0.0).sum(axis=1)


def weight_consensus_weights(ps: ParticleSet, views: list[NeighbourView],
                             self_weight: float) -> np.ndarray:
    """Weight consensus (28)-(33): per neighbour, our weights times the cross-likelihood,
    normalised, w^G; the new weight is the normalised Metropolis average of our weight
    and every w^G.   ->  log weights, shape (N,)
    """
    w = ps.weights()
    total = self_weight * w
    for v in views:
        log_g = ps.log_w + cross_log_likelihood(ps, v)
        total = total + v.weight * np.exp(log_g - logsumexp(log_g))
    return np.log(np.maximum(total / total.sum(), 1e-300))


def posterior_consensus_weights(ps: ParticleSet, views: list[NeighbourView],
                                self_weight: float) -> np.ndarray:
    """Posterior consensus (35): the Metropolis average of the paired particles' weights.

    ->  log weights, shape (N,)
    """
    total = self_weight * ps.weights()
    for v in views:
        theirs = np.exp(v.log_w - logsumexp(v.log_w))
        total = total + v.weight * theirs[v.pair]
    return np.log(np.maximum(total / total.sum(), 1e-300))


def pose_covariance(poses: np.ndarray, weights: np.ndarray, floor: float = 1e-6) -> np.ndarray:
    """Weighted sample covariance of poses (heading deviations wrapped), with a small
    floor on the diagonal so that a collapsed particle cloud stays invertible.

    poses : shape (N, 3);  weights : shape (N,), summing to 1  ->  shape (3, 3)
    """
    mean = mean_pose(poses, weights)
    d = poses - mean
    d[:, 2] = wrap_angle(d[:, 2])
    cov = (weights[:, None] * d).T @ d
    return 0.5 * (cov + cov.T) + floor * np.eye(3)


def posterior_consensus_poses(ps: ParticleSet, views: list[NeighbourView],
                              self_weight: float) -> np.ndarray:
    """Posterior consensus (35) on poses: our pose averaged with the neighbours'
    estimates of it from their detections of us, in information form like the
    landmarks, so that a precise own estimate is not dragged by a noisy detection
    (the paper's P). A neighbour without a detection leaves its weight on our pose.

    Y = w_kk P_k^-1 + sum_j w_kj P_j^-1 (P_k for neighbours without a detection);
    x <- x + Y^-1 sum_j w_kj P_j^-1 (rho_j - x), headings through wrapped differences.

    ->  shape (N, 3)
    """
    if all(v.pose_of_me is None or v.pose_of_me_cov is None for v in views):
        # Nothing pulls (no neighbour detected us, the usual case): x + Y^-1 0, exactly
        # as below (+ 0.0 as the zero pull adds it, turning -0.0 into 0.0).
        out = ps.poses + 0.0
        out[:, 2] = wrap_angle(out[:, 2])
        return out
    own_Y = np.linalg.inv(pose_covariance(ps.poses, ps.weights()))
    Y = self_weight * own_Y
    pull = np.zeros_like(ps.poses)
    for v in views:
        if v.pose_of_me is None or v.pose_of_me_cov is None:
            Y = Y + v.weight * own_Y
            continue
        Yj = v.weight * np.linalg.inv(v.pose_of_me_cov)
        delta = v.pose_of_me - ps.poses
        delta[:, 2] = wrap_angle(delta[:, 2])
        Y = Y + Yj
        pull = pull + delta @ Yj.T
    out = ps.poses + pull @ np.linalg.inv(Y).T
    out[:, 2] = wrap_angle(out[:, 2])
    return out


def state_change(before: ParticleSet, after: ParticleSet, compiled: bool = False) -> float:
    """Largest change between two states of the same particles: weights relative to
    uniform (|dw| N), positions and landmark means in metres, headings in radians.
    Landmarks that appeared count as an infinite change. ``compiled``: through
    ``agents.fusion_kernels``."""
    if compiled:
        return float(kernels.fusion().change_between(
            before.log_w, before.poses, before.labels, before.means,
            after.log_w, after.poses, after.labels, after.means))
    width = max(before.width, after.width)
    lb, la = before.labels[:, :width], after.labels[:, :width]
    if la.shape != lb.shape or (la != lb).any():
        return float("inf")
    n = before.n
    dw = np.abs(after.weights() - before.weights()).max() * n
    dp = np.abs(after.poses[:, :2] - before.poses[:, :2]).max()
    dth = np.abs(wrap_angle(after.poses[:, 2] - before.poses[:, 2])).max()
    used = la >= 0
    dm = np.abs(after.means[:, :width] - before.means[:, :width])[used].max(initial=0.0)
    return float(max(dw, dp, dth, dm))
