"""Duplicate landmarks in one map: found, merged in every particle, and two landmarks
seen in one scan never merged however close."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.duplicates import CoSeen, find_duplicates, merge_labels, scan_matches
from agents.fastslam import assign_one_to_one, observation_model
from agents.global_association import best_map
from agents.linalg import inv2, mahalanobis2
from agents.particles import ParticleSet
from agents.se2 import wrap_angle

R = np.diag([0.1**2, np.deg2rad(1.0) ** 2])


def _observe(pose: np.ndarray, pts: np.ndarray) -> np.ndarray:
    d = pts - pose[:2]
    return np.column_stack([np.hypot(d[:, 0], d[:, 1]),
                            np.arctan2(d[:, 1], d[:, 0]) - pose[2]])


def _set(means: np.ndarray, labels: list[int], counts: list[int], n: int = 3,
         sd: float = 0.1) -> ParticleSet:
    ps = ParticleSet.empty(n, capacity=len(labels) + 2)
    k = len(labels)
    ps.means[:, :k] = means
    ps.covs[:, :k] = sd**2 * np.eye(2)
    ps.labels[:, :k] = labels
    ps.counts[:, :k] = counts
    return ps


def test_scan_matches_finds_each_observed_landmark_once() -> None:
    means = np.array([[5.0, 0.0], [5.0, 1.5], [0.0, 8.0]])
    covs = np.tile(0.01 * np.eye(2), (3, 1, 1))
    obs = _observe(np.zeros(3), means[:2])
    seen = scan_matches(np.zeros(3), means, covs, obs, R, 9.21, 30.0)
    assert scan_matches(np.zeros(3), means, covs, obs, R, 9.21, 5.1).tolist() == [0]  # out of reach
    assert sorted(seen.tolist()) == [0, 1]


def test_a_map_with_duplicated_landmarks_comes_out_merged() -> None:
    rng = np.random.default_rng(3)
    true = rng.uniform(0, 40, size=(12, 2))
    dup = true[:5] + rng.normal(0, 0.3, size=(5, 2))  # mapped twice
    means = np.vstack([true, dup])
    labels = list(range(100, 117))
    counts = [5] * 12 + [9, 1, 1, 1, 1]  # the first copy of 100 was seen more often
    ps = _set(means, labels, counts)
    coseen = CoSeen(5.0)
    m, c, lab = best_map(ps)
    pairs = find_duplicates(m, c, lab, coseen, 9.21, 0.5)
    assert sorted(map(tuple, pairs.tolist())) == [(100 + i, 112 + i) for i in range(5)]
    removed = merge_labels(ps, pairs)
    assert removed == 5 * ps.n
    for row in range(ps.n):
        held = ps.labels[row][ps.labels[row] >= 0]
        assert sorted(held.tolist()) == list(range(100, 112))
    # Label 100 keeps the estimate seen more often (its copy's), under the smaller label.
    slot = int(np.nonzero(ps.labels[0] == 100)[0][0])
    np.testing.assert_allclose(ps.means[0, slot], dup[0])
    slot = int(np.nonzero(ps.labels[0] == 101)[0][0])
    np.testing.assert_allclose(ps.means[0, slot], true[1])


def test_two_landmarks_seen_in_one_scan_stay_two() -> None:
    means = np.array([[10.0, 0.0], [10.0, 1.5]])  # 1.5 m apart, well within the floor's reach
    ps = _set(means, [7, 8], [3, 3], sd=0.5)
    coseen = CoSeen(5.0)
    m, c, lab = best_map(ps)
    assert find_duplicates(m, c, lab, coseen, 9.21, 0.5).shape == (1, 2)  # unseen: merged
    seen = scan_matches(np.zeros(3), m, c, _observe(np.zeros(3), means), R, 9.21, 30.0)
    coseen.add_scan(lab[seen], m[seen])
    assert find_duplicates(m, c, lab, coseen, 9.21, 0.5).shape == (0, 2)
    assert merge_labels(ps, np.zeros((0, 2), np.int64)) == 0
    assert (ps.labels[:, :2] >= 0).all()


def test_pairs_seen_together_follow_a_relabelling() -> None:
    coseen = CoSeen(5.0)
    coseen.add_scan(np.array([3, 9]), np.array([[0.0, 0.0], [1.0, 0.0]]))
    coseen.relabel(np.array([9]), np.array([1]))
    assert coseen.contains(np.array([1, 3]), np.array([3, 9])).tolist() == [True, False]
    far = CoSeen(0.5)
    far.add_scan(np.array([3, 9]), np.array([[0.0, 0.0], [1.0, 0.0]]))
    assert len(far) == 0  # farther apart than its radius: never a merge candidate anyway


@given(st.integers(0, 10_000))
@settings(max_examples=40, deadline=None)
def test_scan_matches_takes_the_pairs_of_the_filters_assignment(seed: int) -> None:
    """The same landmarks as ``fastslam.assign_one_to_one`` gives one particle."""
    rng = np.random.default_rng(seed)
    means = rng.uniform(-15, 15, (12, 2))
    covs = np.tile(rng.uniform(0.05, 2.0) * np.eye(2), (12, 1, 1))
    pose = np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)])
    obs = _observe(pose, means[rng.permutation(12)[:7]] + rng.normal(0, 0.8, (7, 2)))
    R2 = np.diag([1.0, np.deg2rad(10.0) ** 2])
    zhat, _, S = observation_model(pose[None, :], means, covs, R2)
    S_inv, det = inv2(S)
    nu = obs[:, None, :] - zhat[None]
    nu[..., 1] = wrap_angle(nu[..., 1])
    d2 = mahalanobis2(nu, S_inv[None])
    score = np.where(d2 < 9.21, d2 + np.log(det)[None, :], np.inf)[None]
    want = assign_one_to_one(score, np.arange(12))[0]
    got = scan_matches(pose, means, covs, obs, R2, 9.21, 100.0)
    assert sorted(got.tolist()) == sorted(want[want >= 0].tolist())
