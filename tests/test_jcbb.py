"""Joint compatibility branch and bound (agents.jcbb)."""

from __future__ import annotations

import time

import numpy as np

from agents.global_association import pairwise_d2
from agents.jcbb import jcbb, joint_d2
from agents.registration import transform_jacobian, transformed
from agents.se2 import inverse, transform_points

T = np.array([4.0, -2.0, 0.6])
TIGHT = np.diag([1e-6, 1e-6, 1e-8])
LOOSE = np.diag([1.0, 1.0, 0.01])


def constellation(n: int = 8, seed: int = 0, spacing: float = 5.0) -> np.ndarray:
    """n landmarks at least ``spacing`` apart, in my frame.  ->  (n, 2)"""
    rng = np.random.default_rng(seed)
    pts: list[np.ndarray] = []
    while len(pts) < n:
        x = rng.uniform(0, 40, 2)
        if all(np.hypot(*(x - y)) >= spacing for y in pts):
            pts.append(x)
    return np.array(pts)


def covs(n: int, var: float) -> np.ndarray:
    return np.tile(np.eye(2) * var, (n, 1, 1))


def individual_d2(p, pc, q, qc, P_T) -> np.ndarray:
    """d2 of every pair under T with T's uncertainty: the individual gate."""
    pts, c = transformed(T, P_T, q, qc)
    return pairwise_d2(p, pc, pts, c)


def test_joint_d2_matches_the_full_covariance() -> None:
    rng = np.random.default_rng(3)
    p = constellation(5, 3)
    q = transform_points(inverse(T), p) + rng.normal(0, 0.3, p.shape)
    pc, qc = covs(5, 0.04), covs(5, 0.02)
    pts, c = transformed(T, None, q, qc)
    nu = (p - pts).ravel()
    J = transform_jacobian(T, q).reshape(10, 3)
    C = np.kron(np.eye(5), np.zeros((2, 2)))
    for i in range(5):
        C[2 * i:2 * i + 2, 2 * i:2 * i + 2] = pc[i] + c[i]
    C += J @ LOOSE @ J.T
    W = np.linalg.inv(C - J @ LOOSE @ J.T)
    s, g, M = nu @ W @ nu, J.T @ W @ nu, J.T @ W @ J
    assert np.isclose(joint_d2(s, g, M, LOOSE), nu @ np.linalg.solve(C, nu))


def test_recovers_constellation_pairing() -> None:
    rng = np.random.default_rng(1)
    p = constellation(8, 1)
    perm = rng.permutation(8)
    q = transform_points(inverse(T), p[perm]) + rng.normal(0, 0.2, p.shape)
    # Extra landmarks on either side with no counterpart.
    p_all = np.vstack([p, rng.uniform(50, 60, (3, 2))])
    q_all = np.vstack([q, transform_points(inverse(T), rng.uniform(-20, -10, (2, 2)))])
    ia, ib = jcbb(p_all, covs(11, 0.04), q_all, covs(10, 0.04), T, np.diag([0.05, 0.05, 1e-4]))
    assert ib.tolist() == list(range(8))
    assert np.array_equal(ia, perm)


def shifted(offset_d2: float = 6.0):
    """A constellation seen by the neighbour with every landmark moved by one offset whose
    individual d2 (under tight T) is ``offset_d2``."""
    p = constellation(8, 2)
    pc, qc = covs(8, 0.05), covs(8, 0.05)
    shift = np.array([np.sqrt(offset_d2 * 0.1), 0.0])  # S = 0.1 I per pair
    q = transform_points(inverse(T), p + shift)
    return p, pc, q, qc


def test_joint_test_rejects_a_common_shift_under_a_certain_transform() -> None:
    p, pc, q, qc = shifted()
    d2 = individual_d2(p, pc, q, qc, TIGHT)
    # Each pair alone passes the 99% gate (d2 about 6 < 9.21) and is the only one near.
    assert np.allclose(np.diag(d2), 6.0, atol=0.01) and (np.diag(d2) < 9.21).all()
    assert ((d2 < 9.21).sum(axis=0) == 1).all()
    ia, ib = jcbb(p, pc, q, qc, T, TIGHT)
    # 6k < chi2(0.99, 2k) only for k <= 2.
    assert ia.size <= 2
    assert (ia == ib).all()


def test_common_shift_accepted_when_the_transform_is_uncertain() -> None:
    p, pc, q, qc = shifted()
    ia, ib = jcbb(p, pc, q, qc, T, LOOSE)
    assert ia.tolist() == list(range(8)) and ib.tolist() == list(range(8))


def test_near_pair_chosen_by_joint_consistency() -> None:
    """Two of my landmarks 1.5 m apart; the neighbour's one landmark there is the first,
    but T's error (a common 0.9 m shift, within P_T) puts it nearer the second."""
    base = constellation(6, 4, spacing=8.0)
    A = base[0]
    p = np.vstack([base, A + np.array([1.5, 0.0])])  # index 6: the decoy
    shift = np.array([0.9, 0.0])
    q = transform_points(inverse(T), base + shift)
    pc, qc = covs(7, 0.01), covs(6, 0.01)
    pts, _ = transformed(T, None, q, qc)
    assert np.hypot(*(pts[0] - p[6])) < np.hypot(*(pts[0] - p[0]))  # nearest is wrong
    d2 = individual_d2(p, pc, q, qc, LOOSE)
    assert d2[0, 0] < 9.21 and d2[6, 0] < 9.21  # both individually compatible
    ia, ib = jcbb(p, pc, q, qc, T, LOOSE)
    assert ia.tolist() == list(range(6)) and ib.tolist() == list(range(6))


def test_one_to_one() -> None:
    p = constellation(6, 5)
    q_in_mine = np.vstack([p, p[:2] + np.array([[0.2, 0.0], [0.0, -0.2]])])
    q = transform_points(inverse(T), q_in_mine)
    ia, ib = jcbb(p, covs(6, 0.05), q, covs(8, 0.05), T, np.diag([0.01, 0.01, 1e-4]))
    assert np.unique(ia).size == ia.size and np.unique(ib).size == ib.size
    assert ia.size == 6


def test_no_candidates() -> None:
    p = constellation(4, 6)
    q = transform_points(inverse(T), p + 30.0)
    ia, ib = jcbb(p, covs(4, 0.05), q, covs(4, 0.05), T, TIGHT)
    assert ia.size == 0 and ib.size == 0
    ia, ib = jcbb(p[:0], covs(0, 0.05), q, covs(4, 0.05), T, TIGHT)
    assert ia.size == 0


def test_runtime_bounded() -> None:
    """30 of the neighbour's landmarks on a 2 m grid under loose gates: many candidates
    each; the node cap bounds the search, and it still pairs them all."""
    g = np.stack(np.meshgrid(np.arange(6) * 2.0, np.arange(5) * 2.0), -1).reshape(-1, 2)
    rng = np.random.default_rng(7)
    q = transform_points(inverse(T), g + rng.normal(0, 0.1, g.shape))
    pc, qc = covs(30, 0.25), covs(30, 0.25)
    P = np.diag([0.5, 0.5, 0.005])
    assert (individual_d2(g, pc, q, qc, P) < 9.21).sum() > 60
    t = time.process_time()
    ia, ib = jcbb(g, pc, q, qc, T, P, max_nodes=3000)
    assert time.process_time() - t < 1.0
    assert ia.size == 30 and (ia == ib).sum() >= 25
