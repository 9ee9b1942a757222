"""Joint compatibility branch and bound (Neira and Tardós 2001) for pairing a neighbour's
landmarks with mine when the transform between our frames is itself uncertain.

With q_b taken into my frame by T (covariance P_T), the innovations of a hypothesis
{(a_i, b_i)}, nu_i = p_a - T ⊕ q_b, share T's error: their covariance is
C = blockdiag(D_i) + J P_T J^T, D_i = Σp_a + R Σq_b R^T, J the stacked Jacobians of
T ⊕ q_b wrt T. By the Woodbury identity

    nu^T C^-1 nu = s - g^T (I + P_T M)^-1 P_T g,
    s = Σ nu_i^T D_i^-1 nu_i,  g = Σ J_i^T D_i^-1 nu_i,  M = Σ J_i^T D_i^-1 J_i,

sums over the pairs: adding a pair to a hypothesis costs a 3x3 solve, however large the
hypothesis. A common shift that each pair's gate accepts is rejected jointly when P_T
is small, and explained by T when P_T is large.
"""

from __future__ import annotations

import numpy as np

# scipy.special's chi-square quantile: scipy.stats is slow to import, at every agent's start.
from scipy.special import chdtri

from agents.linalg import inv2
from agents.registration import gated_pairs, transform_jacobian, transformed


def joint_d2(s: float, g: np.ndarray, M: np.ndarray, P_T: np.ndarray) -> float:
    """The joint Mahalanobis distance from the sums s, g (3,), M (3, 3) (module doc)."""
    x = np.linalg.solve(np.eye(3) + P_T @ M, P_T @ g)
    return float(s - g @ x)


def jcbb(p_means: np.ndarray, p_covs: np.ndarray, q_means: np.ndarray, q_covs: np.ndarray,
         T: np.ndarray, P_T: np.ndarray, gate_prob: float = 0.99, max_nodes: int = 5000
         ) -> tuple[np.ndarray, np.ndarray]:
    """The largest jointly compatible one-to-one pairing of the neighbour's landmarks with
    mine (ties: the lower joint d2).

    p_means, p_covs : (A, 2), (A, 2, 2) mine, in my frame; q_means, q_covs : (B, 2),
    (B, 2, 2) the neighbour's, in its own frame; T : (3,) its frame in mine, P_T (3, 3)
    that transform's covariance; gate_prob : the chi-square probability of the individual
    (2 dof) and joint (2k dof) tests.

    The search runs over the neighbour's landmarks that have an individually compatible
    partner, most confident first, each trying its partners nearest first and then no
    partner, pruned when it cannot beat the best found. It visits at most ``max_nodes``
    nodes (~12 µs each): past that (many ambiguous candidates, e.g. more than ~40 landmarks
    with loose gates) it returns the best pairing found so far, which is at least the
    greedy one (the first branch taken).  ->  ia, ib int arrays (K,), ib ascending
    """
    empty = np.zeros(0, np.int64)
    if p_means.shape[0] == 0 or q_means.shape[0] == 0:
        return empty, empty
    pts, covs = transformed(T, None, q_means, q_covs)
    J = transform_jacobian(T, q_means)  # (B, 2, 3)
    # Individual compatibility, T's uncertainty included.
    JPJ = J @ P_T @ np.swapaxes(J, 1, 2)
    a, b, d2 = gated_pairs(p_means, p_covs, pts, covs + JPJ, float(chdtri(2, 1.0 - gate_prob)))
    if a.size == 0:
        return empty, empty
    # Each candidate's share of the sums s, g, M, under its covariance without T's part.
    W, _ = inv2(p_covs[a] + covs[b])
    nu = p_means[a] - pts[b]
    Wnu = (W @ nu[:, :, None])[:, :, 0]
    e = (nu * Wnu).sum(axis=1)
    g = np.einsum("kji,kj->ki", J[b], Wnu)
    M = np.swapaxes(J[b], 1, 2) @ W @ J[b]
    # Observations (neighbour's landmarks), most confident first; partners nearest first.
    obs = np.unique(b)
    best_d2 = np.full(obs.size, np.inf)
    np.minimum.at(best_d2, np.searchsorted(obs, b), d2)
    obs = obs[np.argsort(best_d2, kind="stable")]
    cands = []
    for ob in obs.tolist():
        k = np.nonzero(b == ob)[0]
        cands.append(k[np.argsort(d2[k], kind="stable")].tolist())
    n = len(obs)
    limit = chdtri(2 * np.arange(n + 1), 1.0 - gate_prob).tolist()
    P_T = np.asarray(P_T, dtype=float)
    ka, ke = a.tolist(), e.tolist()

    best: dict = {"pairs": [], "d2": np.inf}
    nodes = 0
    used: set[int] = set()
    chosen: list[int] = []

    def visit(i: int, s: float, gs: np.ndarray, Ms: np.ndarray, dj: float) -> None:
        nonlocal nodes
        nodes += 1
        k = len(chosen)
        if i == n:
            if k > len(best["pairs"]) or (k == len(best["pairs"]) and dj < best["d2"]):
                best["pairs"], best["d2"] = list(chosen), dj
            return
        for c in cands[i]:
            if nodes >= max_nodes:
                return
            if ka[c] in used:
                continue
            s1, g1, M1 = s + ke[c], gs + g[c], Ms + M[c]
            d1 = joint_d2(s1, g1, M1, P_T)
            if d1 < limit[k + 1]:
                used.add(ka[c])
                chosen.append(c)
                visit(i + 1, s1, g1, M1, d1)
                chosen.pop()
                used.discard(ka[c])
        # Without a partner for this one: only if the rest could still beat the best
        # (joint d2 never falls as pairs are added, so a tie needs a lower d2 now).
        reach = k + n - i - 1
        if nodes < max_nodes and (reach > len(best["pairs"])
                                  or (reach == len(best["pairs"]) and dj < best["d2"])):
            visit(i + 1, s, gs, Ms, dj)

    visit(0, 0.0, np.zeros(3), np.zeros((3, 3)), 0.0)
    pick = np.array(best["pairs"], dtype=np.int64)
    if pick.size == 0:
        return empty, empty
    order = np.argsort(b[pick])
    return a[pick][order], b[pick][order]
