"""Robust registration of two landmark maps under unknown data association: the
neighbour's frame in mine, T (p ≈ T ⊕ q), from the landmarks alone or from them and a
prior estimate (a detection).

Hypotheses come from the prior, if there is one, and from constellations: pairs of
landmarks in each map whose inter-landmark distances agree give a rigid transform in
closed form; those transforms are voted into a coarse (position, heading) grid and the
strongest, mutually distinct, cells become hypotheses. Each hypothesis, carrying its own
uncertainty into the landmark gate, is scored by its gated one-to-one inliers, refined by
weighted least squares and scored again. The winner is accepted only with enough inliers
and when no distinct rival comes close (repeated structure must not register at random).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agents.frames import solve_rigid
from agents.global_association import assignment
from agents.linalg import inv2, mahalanobis2
from agents.se2 import rotation, transform_covs, transform_points, wrap_angle

# chi-square 99% quantile, 3 degrees of freedom: two transform estimates agree.
CHI2_3_99 = 11.345
_FAR = 1e12


@dataclass(frozen=True)
class Registration:
    """A registration: T (3,) the neighbour's frame in mine, cov (3, 3) its covariance,
    ia, ib (P,) the inlier pairs (indices into p and q, one-to-one), d2 their mean squared
    Mahalanobis distance, rival the inlier count of the best distinct other hypothesis,
    chance the inliers that chance alone would give (``chance_inliers``), prior_used
    whether the prior entered the final fit."""

    T: np.ndarray
    cov: np.ndarray
    ia: np.ndarray
    ib: np.ndarray
    d2: float
    rival: int
    chance: float
    prior_used: bool

    @property
    def count(self) -> int:
        return int(self.ia.size)


def transform_jacobian(T: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Jacobian of T ⊕ q with respect to T.

    T : (3,) or (K, 3);  q : (B, 2) or (K, B, 2)  ->  (B, 2, 3) or (K, B, 2, 3)
    """
    c, s = np.cos(T[..., 2])[..., None], np.sin(T[..., 2])[..., None]
    J = np.zeros((*q.shape[:-1], 2, 3))
    J[..., 0, 0] = J[..., 1, 1] = 1.0
    J[..., 0, 2] = -s * q[..., 0] - c * q[..., 1]
    J[..., 1, 2] = c * q[..., 0] - s * q[..., 1]
    return J


def transformed(T: np.ndarray, P: np.ndarray | None, q: np.ndarray, q_covs: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """The neighbour's landmarks in my frame, T ⊕ q, with covariances R Σq R^T + J P J^T
    (the transform's uncertainty P, if given, propagated).

    T : (3,);  P : (3, 3) or None;  q : (B, 2);  q_covs : (B, 2, 2)  ->  (B, 2), (B, 2, 2)
    """
    covs = transform_covs(T, q_covs)
    if P is not None:
        J = transform_jacobian(T, q)
        covs = covs + J @ P @ np.swapaxes(J, 1, 2)
    return transform_points(T, q), covs


def gated_pairs(p: np.ndarray, p_covs: np.ndarray, pts: np.ndarray, covs: np.ndarray,
                gate: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every pair (a, b) with (p_a - pts_b)^T (Σ_a + C_b)^-1 (p_a - pts_b) < gate.

    p, pts : (A, 2) / (B, 2);  p_covs, covs : (A, 2, 2) / (B, 2, 2)
    ->  a, b int arrays (K,), d2 (K,), a ascending
    """
    # x^T S^-1 x >= |x|^2 / tr S: a cheap bound leaves few pairs for the exact test.
    e2 = (p * p).sum(axis=1)[:, None] + (pts * pts).sum(axis=1)[None] - 2.0 * p @ pts.T
    tr = np.trace(p_covs, axis1=1, axis2=2)[:, None] + np.trace(covs, axis1=1, axis2=2)[None]
    a, b = np.nonzero(e2 < gate * tr)
    S_inv, _ = inv2(p_covs[a] + covs[b])
    d2 = mahalanobis2(p[a] - pts[b], S_inv)
    ok = d2 < gate
    return a[ok], b[ok], d2[ok]


def one_to_one(a: np.ndarray, b: np.ndarray, d2: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The one-to-one assignment of least total d2 among gated pairs (``gated_pairs``).
    ->  a, b, d2 of the pairs kept"""
    if a.size == 0:
        return a, b, d2
    ra, ia = np.unique(a, return_inverse=True)
    rb, ib = np.unique(b, return_inverse=True)
    cost = np.full((ra.size, rb.size), _FAR)
    cost[ia, ib] = d2
    rows, cols = assignment(cost, False)
    ok = cost[rows, cols] < _FAR
    return ra[rows[ok]], rb[cols[ok]], cost[rows[ok], cols[ok]]


def _mutual(a: np.ndarray, b: np.ndarray, d2: np.ndarray, shape: tuple[int, int]
            ) -> np.ndarray:
    """Which gated pairs are each other's nearest: a cheap one-to-one subset for ranking
    hypotheses.  ->  bool (K,)"""
    D = np.full(shape, np.inf)
    D[a, b] = d2
    return (D.argmin(axis=1)[a] == b) & (D.argmin(axis=0)[b] == a)


def chance_inliers(p: np.ndarray, p_covs: np.ndarray, pts: np.ndarray, covs: np.ndarray,
                   gate: float, scale: float = 4.0) -> float:
    """How many gated pairs chance alone would give: for each point of ``pts``, my
    landmarks within ``scale`` times its gate's radius (equal-area circle) counted, as if
    spread evenly, in the share of that disc its gate covers (1 / scale^2).

    p, pts : (A, 2) / (B, 2);  p_covs, covs : (A, 2, 2) / (B, 2, 2)
    """
    S = np.median(p_covs, axis=0) + covs
    r2 = gate * np.sqrt(np.maximum(S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] ** 2, 0.0))
    d2 = ((pts[:, None, :] - p[None]) ** 2).sum(axis=2)
    return float((d2 < scale**2 * r2[:, None]).sum() / scale**2)


def transform_compatible(T_a: np.ndarray, P_a: np.ndarray, T_b: np.ndarray, P_b: np.ndarray,
                         gate: float = CHI2_3_99) -> bool:
    """Whether two independent estimates of one transform agree: d^T (P_a + P_b)^-1 d <
    gate, d = T_a - T_b with the heading wrapped.

    T_* : (3,);  P_* : (3, 3)
    """
    d = np.asarray(T_a, dtype=float) - T_b
    d[2] = wrap_angle(d[2])
    return bool(d @ np.linalg.solve(P_a + P_b, d) < gate)


def _pairs(means: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (i < j) where either is among the other's k nearest: a frame-invariant choice,
    so both maps pick the same pairs among the landmarks they share.  ->  i, j (M,)"""
    n = means.shape[0]
    if n < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    k = min(k, n - 1)
    d = ((means[:, None] - means[None]) ** 2).sum(axis=2)
    np.fill_diagonal(d, np.inf)
    nn = np.argpartition(d, k - 1, axis=1)[:, :k]
    i = np.repeat(np.arange(n), k)
    j = nn.ravel()
    key = np.unique(np.minimum(i, j) * n + np.maximum(i, j))
    return key // n, key % n


def _pair_stats(means: np.ndarray, covs: np.ndarray, i: np.ndarray, j: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """Length of each pair and the variance of that length.  ->  (M,), (M,)"""
    v = means[j] - means[i]
    L = np.sqrt((v * v).sum(axis=1))
    u = v / np.maximum(L, 1e-9)[:, None]
    C = covs[i] + covs[j]
    var = np.einsum("mi,mij,mj->m", u, C, u)
    return L, var


def _candidates(p: np.ndarray, p_covs: np.ndarray, q: np.ndarray, q_covs: np.ndarray,
                k: int, sigmas: float, min_length: float, cap: int, rng: np.random.Generator
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pairs of pairs whose lengths agree within ``sigmas`` standard deviations, at most
    ``cap`` of them (a random subset, as ``rng`` draws), each in both orientations.
    ->  pi, pj, qi, qj (N,): p_pi↔q_qi and p_pj↔q_qj"""
    pi, pj = _pairs(p, k)
    qi, qj = _pairs(q, k)
    Lp, vp = _pair_stats(p, p_covs, pi, pj)
    Lq, vq = _pair_stats(q, q_covs, qi, qj)
    # Short pairs fix the heading too loosely to vote usefully.
    kp, kq = Lp >= min_length, Lq >= min_length
    pi, pj, Lp, vp = pi[kp], pj[kp], Lp[kp], vp[kp]
    qi, qj, Lq, vq = qi[kq], qj[kq], Lq[kq], vq[kq]
    empty = np.zeros(0, np.int64)
    if pi.size == 0 or qi.size == 0:
        return empty, empty, empty, empty
    order = np.argsort(Lq)
    Lq, vq, qi, qj = Lq[order], vq[order], qi[order], qj[order]
    # A window wide enough for the loosest pair of q, then the exact test per candidate.
    tol = sigmas * np.sqrt(vp + vq.max())
    lo = np.searchsorted(Lq, Lp - tol)
    hi = np.searchsorted(Lq, Lp + tol)
    n = hi - lo
    rows = np.repeat(np.arange(Lp.size), n)
    cols = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n) + np.repeat(lo, n)
    ok = (Lp[rows] - Lq[cols]) ** 2 < sigmas**2 * (vp[rows] + vq[cols])
    rows, cols = rows[ok], cols[ok]
    if rows.size > cap // 2:
        # A Bernoulli subset: about as many, far cheaper than drawing exactly that many.
        pick = rng.random(rows.size) < (cap // 2) / rows.size
        rows, cols = rows[pick], cols[pick]
    a, b = pi[rows], pj[rows]
    return (np.concatenate([a, a]), np.concatenate([b, b]),
            np.concatenate([qi[cols], qj[cols]]), np.concatenate([qj[cols], qi[cols]]))


def _support_grid(p: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Cells of size radius/2 over my map, True within ``radius`` of some landmark, with a
    False border that every point outside the map is clipped onto.
    ->  grid bool (X, Y), origin (2,), cell size"""
    cell = radius / 2
    lo = p.min(axis=0) - radius - cell
    shape = np.ceil((p.max(axis=0) + radius + cell - lo) / cell).astype(np.int64) + 1
    grid = np.zeros(shape, dtype=bool)
    r = int(np.ceil(radius / cell))
    off = np.stack(np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1)), -1).reshape(-1, 2)
    idx = np.floor((p - lo) / cell).astype(np.int64)[:, None, :] + off[None]  # (A, O, 2)
    near = ((lo + (idx + 0.5) * cell - p[:, None, :]) ** 2).sum(axis=2) <= radius**2
    idx = idx[near]
    grid[idx[:, 0], idx[:, 1]] = True
    return grid, lo, cell


def _hypotheses(p: np.ndarray, p_covs: np.ndarray, q: np.ndarray, q_covs: np.ndarray,
                pi: np.ndarray, pj: np.ndarray, qi: np.ndarray, qj: np.ndarray,
                neighbours: int, radius: float, cell: float, ang_cell: float, count: int,
                prior: tuple[np.ndarray, np.ndarray] | None
                ) -> list[tuple[np.ndarray, np.ndarray]]:
    """The closed-form transforms of candidate pairs of pairs (p_pi↔q_qi, p_pj↔q_qj),
    ranked by local support: how many of q_qi's nearest ``neighbours`` land within
    ``radius`` of some landmark of mine (near the pair a heading error moves points
    little, so a loose radius suffices). The best of each (cell, ang_cell) transform cell,
    the ``count`` best cells, and as many among those compatible with ``prior`` if given,
    each as (T (3,), P (3, 3)), P from the two pairs alone."""
    dp, dq = p[pj] - p[pi], q[qj] - q[qi]
    th = wrap_angle(np.arctan2(dp[:, 1], dp[:, 0]) - np.arctan2(dq[:, 1], dq[:, 0]))
    c, s = np.cos(th), np.sin(th)
    mq = 0.5 * (q[qi] + q[qj])
    t = 0.5 * (p[pi] + p[pj]) - np.stack([c * mq[:, 0] - s * mq[:, 1],
                                          s * mq[:, 0] + c * mq[:, 1]], axis=1)
    d = ((q[:, None] - q[None]) ** 2).sum(axis=2)
    np.fill_diagonal(d, np.inf)
    m = min(neighbours, q.shape[0] - 1)
    nn = np.argpartition(d, m - 1, axis=1)[:, :m][qi]  # (N, m)
    # In grid units and single precision: this is the bulk of a call's work.
    grid, lo, g = _support_grid(p, radius)
    qs = (q / g).astype(np.float32)
    x, y = qs[nn, 0], qs[nn, 1]  # (N, m)
    cs, sn = c.astype(np.float32)[:, None], s.astype(np.float32)[:, None]
    tg = ((t - lo) / g).astype(np.float32)
    # Truncation sends points just off the grid onto its False border, clipping the rest.
    gx = (tg[:, :1] + cs * x - sn * y).astype(np.int32).clip(0, grid.shape[0] - 1)
    gy = (tg[:, 1:] + sn * x + cs * y).astype(np.int32).clip(0, grid.shape[1] - 1)
    hit = grid.ravel()[gx * grid.shape[1] + gy] & (nn != qj[:, None])
    support = hit.sum(axis=1)
    n_ang = max(1, round(2 * np.pi / ang_cell))
    cq = q.mean(axis=0)
    u = t + np.stack([c * cq[0] - s * cq[1], s * cq[0] + c * cq[1]], axis=1)
    iu = np.floor(u / cell).astype(np.int64)
    iu -= iu.min(axis=0)
    ia = np.floor((th + np.pi) / (2 * np.pi) * n_ang).astype(np.int64) % n_ang
    key = (iu[:, 0] * (int(iu[:, 1].max()) + 1) + iu[:, 1]) * n_ang + ia
    rank = support - 1e-3 * np.minimum((dp * dp).sum(axis=1), 1e3)  # ties: longer pairs
    pools = [np.arange(support.size)]
    if prior is not None:
        # Also the best among those the prior allows: with repeated structure, the rivals
        # that the prior cannot tell from the winner must be found and weighed.
        d = np.stack([t[:, 0] - prior[0][0], t[:, 1] - prior[0][1],
                      wrap_angle(th - prior[0][2])], axis=1)
        Y = np.linalg.inv(prior[1] + np.diag([cell**2, cell**2, ang_cell**2]))
        pools.append(np.nonzero(np.einsum("ni,ij,nj->n", d, Y, d) < CHI2_3_99)[0])
    best: list[int] = []
    for pool in pools:
        # One candidate per transform cell (the best supported), then the best cells;
        # only the best supported few compete.
        if pool.size == 0:
            continue
        r = rank[pool]
        pool = pool[r >= np.sort(r)[-min(r.size, 4 * count)]]
        pool = pool[np.argsort(-rank[pool], kind="stable")]
        _, first = np.unique(key[pool], return_index=True)
        best += [k for k in pool[np.sort(first)][:count].tolist() if k not in best]
    ib = np.array(best)
    T = np.stack([t[ib, 0], t[ib, 1], th[ib]], axis=1)
    return list(zip(T, _pair_covariance(T, p, p_covs, q, q_covs, np.stack(
        [pi[ib], pj[ib]], 1), np.stack([qi[ib], qj[ib]], 1)), strict=True))


def _pair_covariance(T: np.ndarray, p: np.ndarray, p_covs: np.ndarray, q: np.ndarray,
                     q_covs: np.ndarray, ia: np.ndarray, ib: np.ndarray) -> np.ndarray:
    """Covariance of transforms each fixed by a few pairs: the inverse Gauss-Newton
    information of ``solve_rigid``, for a batch.

    T : (K, 3);  ia, ib : (K, n) pairs p_ia ↔ q_ib  ->  (K, 3, 3)
    """
    R = rotation(T[:, 2])[:, None]  # (K, 1, 2, 2)
    W, _ = inv2(p_covs[ia] + R @ q_covs[ib] @ np.swapaxes(R, -1, -2))  # (K, n, 2, 2)
    J = transform_jacobian(T, q[ib])
    H = (np.swapaxes(J, -1, -2) @ W @ J).sum(axis=1)
    return np.linalg.inv(H)


def _inliers(T: np.ndarray, P: np.ndarray | None, p: np.ndarray, p_covs: np.ndarray,
             q: np.ndarray, q_covs: np.ndarray, gate: float, exact: bool
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The gated one-to-one inliers of (T, P): by assignment if ``exact``, else the
    mutually nearest pairs (cheaper, for ranking).  ->  a, b, d2 (K,)"""
    pts, covs = transformed(T, P, q, q_covs)
    a, b, d2 = gated_pairs(p, p_covs, pts, covs, gate)
    if exact:
        return one_to_one(a, b, d2)
    keep = _mutual(a, b, d2, (p.shape[0], q.shape[0]))
    return a[keep], b[keep], d2[keep]


def _fit(T: np.ndarray, P: np.ndarray | None, p: np.ndarray, p_covs: np.ndarray,
         q: np.ndarray, q_covs: np.ndarray, gate: float, exact: bool
         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float] | None:
    """The inliers of (T, P) and the transform refitted to them. ->  T, information
    (3, 3), (ia, ib) stacked (2, K), d2 sum of the inliers under (T, P); or None with
    fewer than 3 inliers or a degenerate fit."""
    a, b, d2 = _inliers(T, P, p, p_covs, q, q_covs, gate, exact)
    if a.size < 3:
        return None
    T_new, H = solve_rigid(T, p[a], q[b], p_covs[a], q_covs[b], rounds=3)
    if np.linalg.cond(H) > 1e12:
        return None
    return T_new, H, np.stack([a, b]), float(d2.sum())


def register(p_means: np.ndarray, p_covs: np.ndarray, q_means: np.ndarray,
             q_covs: np.ndarray, prior: tuple[np.ndarray, np.ndarray] | None,
             rng: np.random.Generator, gate: float = 9.21, min_inliers: int = 4,
             significance: float = 4.0, ambiguity: float = 0.7, k_pairs: int = 6,
             length_sigmas: float = 3.0, min_length: float = 2.0,
             max_candidates: int = 8000, neighbours: int = 8, support_scale: float = 1.0,
             hypotheses: int = 12, cell: float = 4.0, ang_cell: float = np.deg2rad(10.0),
             refine: int = 4, refits: int = 2) -> Registration | None:
    """The neighbour's frame in mine, T with p ≈ T ⊕ q, or None when not confident.

    p_means, p_covs : (A, 2), (A, 2, 2) my landmarks in my frame; q_means, q_covs :
    (B, 2), (B, 2, 2) the neighbour's in its frame; prior : (T0 (3,), P0 (3, 3)) or None;
    rng : draws the candidate subset when there are more than ``max_candidates``.
    gate : chi-square (2 dof) bound on a landmark pair's d2; min_inliers : fewest inlier
    pairs accepted, and at least ``significance`` standard deviations (Poisson) above
    the inliers chance alone would give (``chance_inliers``); ambiguity : the best
    distinct rival (sharing under half the winner's pairs, its transform incompatible with
    the winner's) may have at most this fraction of the winner's inliers. With a prior,
    among hypotheses about as good the one agreeing with the prior wins, and rivals that
    disagree with it do not count. k_pairs (nearest neighbours paired), length_sigmas,
    min_length (m), max_candidates : which pairs of landmark pairs are compared;
    neighbours, support_scale : their local support test; hypotheses : how many candidate
    transforms are scored, only the best supported in each cell of ``cell`` (m) and
    ``ang_cell`` (rad); refine : how many of the best scored are refitted and scored
    again; refits : final re-association and refit rounds.
    """
    shape = (p_means.shape[0], q_means.shape[0])
    if min(shape) < max(min_inliers, 3):
        return None
    hyps: list[tuple[np.ndarray, np.ndarray]] = []
    if prior is not None:
        hyps.append((np.asarray(prior[0], dtype=float), np.asarray(prior[1], dtype=float)))
    cands = _candidates(p_means, p_covs, q_means, q_covs, k_pairs, length_sigmas, min_length,
                        max_candidates, rng)
    if cands[0].size:
        # A typical pair's gate radius, widened for the candidate's heading error.
        var = 0.5 * (np.median(np.trace(p_covs, axis1=1, axis2=2))
                     + np.median(np.trace(q_covs, axis1=1, axis2=2)))
        radius = support_scale * np.sqrt(gate * var)
        hyps += _hypotheses(p_means, p_covs, q_means, q_covs, *cands, neighbours, radius,
                            cell, ang_cell, hypotheses, prior)
    # Rank by inliers under each hypothesis' own uncertainty; refit the best few and rank
    # them again by their inliers under the refit.
    first = [_inliers(T, P, p_means, p_covs, q_means, q_covs, gate, exact=False)
             for T, P in hyps]
    rank = sorted(range(len(hyps)), key=lambda i: (-first[i][0].size, first[i][2].sum()))
    chosen = rank[:refine]
    if prior is not None:
        # The prior itself, and the best of those it allows (see ``_hypotheses``).
        allowed = [i for i in rank if transform_compatible(hyps[i][0], hyps[i][1], *prior)]
        chosen += [i for i in [0, *allowed[:refine]] if i not in chosen]
    scored = []
    for i in chosen:
        a, b, _ = first[i]
        if a.size < 3:
            continue
        T1, H1 = solve_rigid(hyps[i][0], p_means[a], q_means[b], p_covs[a], q_covs[b],
                             rounds=2)
        if np.linalg.cond(H1) > 1e12:
            continue
        fit = _fit(T1, np.linalg.inv(H1), p_means, p_covs, q_means, q_covs, gate, exact=False)
        if fit is not None:
            scored.append(fit)
    if not scored:
        return None
    order = sorted(range(len(scored)), key=lambda i: (-scored[i][2].shape[1], scored[i][3]))
    if prior is not None:
        # Among hypotheses about as good (repeated structure), the prior decides.
        agree = [i for i in order if transform_compatible(
            scored[i][0], np.linalg.inv(scored[i][1]), *prior)]
        if agree and scored[agree[0]][2].shape[1] > ambiguity * scored[order[0]][2].shape[1]:
            order.remove(agree[0])
            order.insert(0, agree[0])
    win = scored[order[0]]
    T, H, pairs = win[0], win[1], win[2]
    prior_used = False
    for _ in range(refits):
        fit = _fit(T, np.linalg.inv(H), p_means, p_covs, q_means, q_covs, gate, exact=True)
        if fit is None:
            return None
        T, H, pairs = fit[0], fit[1], fit[2]
    a, b = pairs
    if prior is not None:
        T0, P0 = prior
        if transform_compatible(T, np.linalg.inv(H), T0, P0):
            T, H = solve_rigid(T, p_means[a], q_means[b], p_covs[a], q_covs[b],
                               (np.asarray(T0, dtype=float), np.linalg.inv(P0)), rounds=3)
            prior_used = True
    P = np.linalg.inv(H)
    pts, covs = transformed(T, None, q_means[b], q_covs[b])
    S_inv, _ = inv2(p_covs[a] + covs)
    d2 = mahalanobis2(p_means[a] - pts, S_inv)
    keep = d2 < gate
    a, b, d2 = a[keep], b[keep], d2[keep]
    chance = chance_inliers(p_means, p_covs, *transformed(T, P, q_means, q_covs), gate)
    if a.size < max(min_inliers, chance + significance * np.sqrt(max(chance, 1.0))):
        return None
    mine = set(zip(a.tolist(), b.tolist(), strict=True))
    rival = 0
    for i in order[1:]:
        Ti, Hi, pi = scored[i][0], scored[i][1], scored[i][2]
        shared = sum((x, y) in mine for x, y in zip(pi[0].tolist(), pi[1].tolist(), strict=True))
        Pi = np.linalg.inv(Hi)
        if 2 * shared >= pi.shape[1] or transform_compatible(Ti, Pi, T, P):
            continue
        if prior_used and not transform_compatible(Ti, Pi, *prior):
            continue
        rival = max(rival, pi.shape[1])
    if rival > ambiguity * a.size:
        return None
    order_a = np.argsort(a)
    return Registration(T=T, cov=0.5 * (P + P.T), ia=a[order_a], ib=b[order_a],
                        d2=float(d2.mean()), rival=rival, chance=chance,
                        prior_used=prior_used)
