"""Consensus: Metropolis averaging, pairing, label alignment, fusion without double
counting, fixed points of both methods, and global data association."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents import kernels
from agents.consensus import (
    NeighbourView,
    add_missing_landmarks,
    align_labels,
    consistent,
    cross_log_likelihood,
    fuse_landmarks,
    metropolis_weights,
    pose_covariance,
    posterior_consensus_poses,
    posterior_consensus_weights,
    rank_pairing,
    state_change,
    weight_consensus_weights,
)
from agents.global_association import (
    assignment,
    duplicate_slots,
    match_indices,
    relabel,
    unambiguous_pairs,
    unify,
    unshared,
)
from agents.particles import ParticleSet, width_of
from agents.se2 import wrap_angle
from tests.factories import random_particles


def view_of(mine: ParticleSet, theirs: ParticleSet, weight: float, robot: int = 2,
            pose_of_me: np.ndarray | None = None) -> NeighbourView:
    pair = rank_pairing(mine.log_w, theirs.log_w)
    return NeighbourView(robot, weight, theirs.log_w, theirs.poses, theirs.means, theirs.covs,
                         theirs.labels, theirs.counts, pair,
                         align_labels(mine.labels, theirs.labels[pair]), pose_of_me)


def random_connected_graph(rng: np.random.Generator, n: int, p: float) -> np.ndarray:
    while True:
        A = np.triu(rng.random((n, n)) < p, 1)
        A = A | A.T
        reach = np.eye(n, dtype=bool)[0]
        for _ in range(n):
            reach = reach | (A[reach].any(0))
        if reach.all():
            return A


@settings(max_examples=40, deadline=None)
@given(st.integers(2, 12), st.floats(0.1, 0.9), st.integers(0, 10_000))
def test_metropolis_averaging_converges_to_the_true_average(n: int, p: float,
                                                            seed: int) -> None:
    rng = np.random.default_rng(seed)
    A = random_connected_graph(rng, n, p)
    deg = A.sum(1)
    W = np.zeros((n, n))
    for k in range(n):
        nb = np.nonzero(A[k])[0]
        W[k, k], W[k, nb] = metropolis_weights(int(deg[k]), deg[nb])
    np.testing.assert_allclose(W, W.T)  # symmetric, so doubly stochastic
    np.testing.assert_allclose(W.sum(1), 1.0)
    x = rng.normal(0, 10, n)
    target = x.mean()
    for _ in range(3000):
        x = W @ x
    np.testing.assert_allclose(x, target, atol=1e-6)


def test_rank_pairing_pairs_by_weight_order() -> None:
    mine = np.log(np.array([0.1, 0.5, 0.4]))
    theirs = np.log(np.array([0.7, 0.1, 0.2]))
    np.testing.assert_array_equal(rank_pairing(mine, theirs), [1, 0, 2])
    # Different counts: rank quantiles.
    assert rank_pairing(np.zeros(4), np.log(np.array([0.2, 0.8]))).tolist() == [1, 1, 0, 0]


@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize("similar", [False, True])
def test_align_labels_matches_a_naive_search(compiled: bool, similar: bool) -> None:
    """Random rows, and rows that mostly hold the same labels in the same slots (two
    states of one robot), a few moved or replaced."""
    if compiled:
        pytest.importorskip("numba")
    rng = np.random.default_rng(7)
    a = rng.choice(np.r_[-1, np.arange(30)], (6, 12))
    b = rng.choice(np.r_[-1, np.arange(30)], (6, 9))
    if similar:
        b = a[:, :9].copy()
        b[:, [1, 4]] = b[:, [4, 1]]
        b[::2, 6] = rng.integers(30, 40, 3)
    a, b = [np.where(duplicate_slots(x), -1, x) for x in (a, b)]
    got = align_labels(a, b, compiled)
    assert (got >= 0).sum() > (20 if similar else 5)
    for i in range(6):
        for c in range(12):
            hits = np.nonzero((b[i] == a[i, c]) & (a[i, c] >= 0))[0]
            assert got[i, c] == (hits[0] if hits.size else -1)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 6), st.integers(0, 9), st.floats(0.0, 1.0), st.integers(0, 10_000))
def test_the_width_kernel_finds_the_last_occupied_column(n: int, c: int, fill: float,
                                                         seed: int) -> None:
    rng = np.random.default_rng(seed)
    labels = np.where(rng.random((n, c)) < fill, rng.integers(0, 50, (n, c)), -1)
    used = [s for s in range(c) if (labels[:, s] >= 0).any()]
    want = used[-1] + 1 if used else 0
    assert width_of(labels) == want
    if kernels.AVAILABLE:
        assert kernels.fusion().width(labels) == want


@pytest.mark.parametrize(("rows", "want"), [([[5, -1, -1], [-1, -1, -1]], 1),
                                           ([[-1, -1, 7], [3, -1, -1]], 3),
                                           ([[-1, -1]], 0), ([[]], 0)])
def test_the_width_at_the_edges(rows: list[list[int]], want: int) -> None:
    labels = np.array(rows, dtype=np.int64).reshape(len(rows), -1)
    assert width_of(labels) == want
    if kernels.AVAILABLE:
        assert kernels.fusion().width(labels) == want


@pytest.mark.parametrize("compiled", [False, True])
@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(-3, 40), unique=True, max_size=25),
       st.lists(st.integers(-3, 40), unique=True, max_size=25))
def test_unshared_labels_are_those_the_other_map_lacks(compiled: bool, a: list[int],
                                                       b: list[int]) -> None:
    if compiled and not kernels.AVAILABLE:
        pytest.skip("numba is not installed")
    ia, ib = unshared(np.array(a, dtype=np.int64), np.array(b, dtype=np.int64), compiled)
    assert ia.tolist() == [i for i, x in enumerate(a) if x not in b]
    assert ib.tolist() == [i for i, x in enumerate(b) if x not in a]


def test_identical_sets_are_a_fixed_point_of_both_methods() -> None:
    ps = random_particles(8, 5, seed=3)
    twin = ps.copy()
    self_w, ws = metropolis_weights(2, np.array([2, 2]))
    views = [view_of(ps, twin, ws[0], 2), view_of(ps, twin, ws[1], 3)]
    np.testing.assert_allclose(cross_log_likelihood(ps, views[0]), 0.0)
    np.testing.assert_allclose(weight_consensus_weights(ps, views, self_w), ps.log_w)
    np.testing.assert_allclose(posterior_consensus_weights(ps, views, self_w), ps.log_w)
    np.testing.assert_allclose(posterior_consensus_poses(ps, views, self_w), ps.poses)
    before = ps.copy()
    fuse_landmarks(ps, views, self_w)
    assert add_missing_landmarks(ps, views) == 0
    assert state_change(before, ps) < 1e-9


def test_repeated_fusion_never_beats_fusing_once() -> None:
    """Two robots holding the same landmark: information-form averaging reaches its
    value at once and then stays; naive repeated Kalman fusion would keep shrinking."""
    a, b = random_particles(4, 3, seed=1), random_particles(4, 3, seed=2)
    b.log_w = a.log_w.copy()

    def iterate(times: int) -> ParticleSet:
        x, y = a.copy(), b.copy()
        for _ in range(times):
            self_w, ws = metropolis_weights(1, np.array([1]))
            vx, vy = view_of(x, y, ws[0]), view_of(y, x, ws[0])
            x2, y2 = x.copy(), y.copy()
            fuse_landmarks(x2, [vx], self_w)
            fuse_landmarks(y2, [vy], self_w)
            x, y = x2, y2
        return x

    once, many = iterate(1), iterate(20)
    independent = np.linalg.inv(np.linalg.inv(a.covs) + np.linalg.inv(b.covs))
    for i in range(4):
        for m in range(3):
            # 20 iterations: not more certain than one, nor than independent fusion.
            assert np.linalg.eigvalsh(many.covs[i, m] - once.covs[i, m]).min() > -1e-9
            assert np.linalg.eigvalsh(many.covs[i, m] - independent[i, m]).min() > -1e-9
            assert (np.linalg.eigvalsh(many.covs[i, m]) > 0).all()


def test_a_landmark_the_neighbour_places_elsewhere_is_left_unfused() -> None:
    """One neighbour's estimate far from ours (beyond the gate under both covariances
    and the floor) does not drag ours to the middle; the others are fused."""
    a = random_particles(3, 3, seed=7)
    a.covs = np.tile(0.04 * np.eye(2), (3, 3, 1, 1))
    b = a.copy()
    b.means[:, 0] += 0.2  # agrees (0.28 m off)
    b.means[:, 1] += 4.0  # a wrong association: 4 m off, with 0.2 m claimed
    self_w, ws = metropolis_weights(1, np.array([1]))
    view, off = consistent(a, view_of(a, b, ws[0]), 9.21, 0.5)
    assert off == 1  # landmark 1 of the best particle
    fused = a.copy()
    fuse_landmarks(fused, [view], self_w)
    np.testing.assert_allclose(fused.means[:, 1], a.means[:, 1])  # left as it was
    np.testing.assert_allclose(fused.means[:, 0], a.means[:, 0] + 0.1)
    np.testing.assert_allclose(fused.means[:, 2], a.means[:, 2])
    # With a floor as large as the offset, it agrees again and is fused.
    view, off = consistent(a, view_of(a, b, ws[0]), 9.21, 4.0)
    assert off == 0 and (view.align >= 0).sum() == 9


def test_fusion_averages_information_and_keeps_unshared_landmarks() -> None:
    a = random_particles(2, 2, seed=4)
    b = random_particles(2, 2, seed=5, labels=np.array([[0, 7], [0, 7]]))
    b.log_w = a.log_w.copy()
    self_w, ws = metropolis_weights(1, np.array([1]))
    v = view_of(a, b, ws[0])
    before = a.copy()
    fuse_landmarks(a, [v], self_w)
    for i in range(2):
        j = v.pair[i]
        Y = 0.5 * (np.linalg.inv(before.covs[i, 0]) + np.linalg.inv(b.covs[j, 0]))
        y = 0.5 * (np.linalg.solve(before.covs[i, 0], before.means[i, 0])
                   + np.linalg.solve(b.covs[j, 0], b.means[j, 0]))
        np.testing.assert_allclose(a.covs[i, 0], np.linalg.inv(Y))
        np.testing.assert_allclose(a.means[i, 0], np.linalg.solve(Y, y))
        # Label 1 is ours alone: untouched.
        np.testing.assert_allclose(a.means[i, 1], before.means[i, 1])
    assert add_missing_landmarks(a, [v]) == 2
    assert (np.sort(a.labels[:, :3], axis=1) == [0, 1, 7]).all()


def test_weight_consensus_favours_particles_that_agree_with_the_neighbour() -> None:
    a = random_particles(2, 1, seed=6)
    a.log_w = np.log(np.array([0.5, 0.5]))
    a.means[:, 0] = [[0.0, 0.0], [5.0, 0.0]]
    a.covs[:] = np.eye(2)
    b = a.copy()
    b.means[:, 0] = [[0.0, 0.0], [0.0, 0.0]]
    self_w, ws = metropolis_weights(1, np.array([1]))
    w = np.exp(weight_consensus_weights(a, [view_of(a, b, ws[0])], self_w))
    assert w[0] > 0.7 and w.sum() == pytest.approx(1.0)


def test_posterior_pose_consensus_weighs_the_neighbours_estimate_by_its_uncertainty() -> None:
    a = random_particles(3, 1, seed=8)
    own = pose_covariance(a.poses, a.weights())
    offset = np.array([1.0, -2.0, 0.2])
    self_w, ws = metropolis_weights(1, np.array([1]))
    # As certain as we are: the plain average.
    v = view_of(a, a, ws[0], pose_of_me=a.poses + offset)
    v.pose_of_me_cov = own
    np.testing.assert_allclose(posterior_consensus_poses(a, [v], self_w), a.poses + offset / 2)
    # Far less certain: hardly moves us.
    v.pose_of_me_cov = own * 1e4
    moved = posterior_consensus_poses(a, [v], self_w) - a.poses
    assert np.abs(moved).max() < 1e-3 * np.abs(offset).max()
    # No detection: no move.
    v.pose_of_me = None
    np.testing.assert_allclose(posterior_consensus_poses(a, [v], self_w), a.poses)


def test_without_detections_the_pose_consensus_leaves_every_pose_as_it_was() -> None:
    """No neighbour detected us: each pose exactly as it was (the heading wrapped), in
    a new array; one neighbour that did detect us moves us."""
    a = random_particles(4, 2, seed=3)
    a.poses[0, 2] = np.pi + 0.5  # comes out wrapped
    b, c = random_particles(4, 2, seed=4), random_particles(4, 2, seed=5)
    self_w, ws = metropolis_weights(2, np.array([1, 2]))
    views = [view_of(a, b, ws[0]), view_of(a, c, ws[1])]
    out = posterior_consensus_poses(a, views, self_w)
    want = a.poses.copy()
    want[:, 2] = wrap_angle(want[:, 2])
    np.testing.assert_array_equal(out, want)
    out[:] = 0.0
    assert np.abs(a.poses).sum() > 0  # not a view of our poses
    views[1].pose_of_me = a.poses + np.array([1.0, 0.0, 0.0])
    views[1].pose_of_me_cov = pose_covariance(a.poses, a.weights())
    moved = posterior_consensus_poses(a, views, self_w) - a.poses
    assert (moved[:, 0] > 0.1).all()


@pytest.mark.skipif(not kernels.AVAILABLE, reason="numba is not installed")
@settings(max_examples=300, deadline=None)
@given(st.integers(1, 9), st.integers(1, 9), st.sampled_from(["real", "ties", "gated"]),
       st.integers(0, 10_000))
def test_the_compiled_assignment_gives_scipys_pairs(rows: int, cols: int, kind: str,
                                                    seed: int) -> None:
    from scipy.optimize import linear_sum_assignment
    rng = np.random.default_rng(seed)
    if kind == "real":
        cost = rng.random((rows, cols))
    elif kind == "ties":  # many equal costs: the same pairs as scipy's, too
        cost = rng.integers(0, 3, (rows, cols)).astype(float)
    else:  # as match_indices: pairs beyond the gate cost 1e12
        cost = rng.random((rows, cols)) * 9.0
        cost = np.where(cost < 4.0, cost, 1e12)
    want, got = linear_sum_assignment(cost), assignment(cost, compiled=True)
    assert [x.tolist() for x in got] == [x.tolist() for x in want]


@pytest.mark.skipif(not kernels.AVAILABLE, reason="numba is not installed")
@pytest.mark.parametrize("bad", [np.inf, np.nan, -np.inf])
def test_the_compiled_assignment_refuses_costs_that_are_not_finite(bad: float) -> None:
    # (a row of only +inf or NaN would never end; here the search would end, wrongly)
    with pytest.raises(ValueError, match="finite"):
        assignment(np.array([[bad, 0.0], [1.0, 2.0]]), compiled=True)


@pytest.mark.parametrize("compiled", [False, True])
def test_a_distance_that_is_not_finite_never_matches(compiled: bool,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    if compiled and not kernels.AVAILABLE:
        pytest.skip("numba is not installed")
    d2 = np.array([[-np.inf, 1.0], [np.nan, np.inf]])
    monkeypatch.setattr("agents.global_association.pairwise_d2", lambda *a: d2)
    means, covs = np.zeros((2, 2)), np.tile(np.eye(2), (2, 1, 1))
    ia, ib = match_indices(means, covs, np.array([1, 2]), means, covs, np.array([3, 4]),
                           9.21, compiled)
    assert (ia.tolist(), ib.tolist()) == ([0], [1])


@pytest.mark.parametrize("compiled", [False, True])
def test_matching_pairs_nearby_landmarks_one_to_one(compiled: bool) -> None:
    if compiled and not kernels.AVAILABLE:
        pytest.skip("numba is not installed")
    means_a = np.array([[0.0, 0.0], [10.0, 0.0], [50.0, 50.0]])
    means_b = np.array([[0.3, 0.1], [10.2, -0.1], [10.4, 0.2], [-30.0, 0.0]])
    covs_a, covs_b = np.tile(np.eye(2) * 0.1, (3, 1, 1)), np.tile(np.eye(2) * 0.1, (4, 1, 1))
    labels_a = np.array([1, 2, 3])

    def pairs(labels_b: np.ndarray) -> list[list[int]]:
        ia, ib = match_indices(means_a, covs_a, labels_a, means_b, covs_b, labels_b, 9.21,
                               compiled)
        return np.stack([labels_a[ia], labels_b[ib]], axis=1).tolist()

    assert sorted(map(tuple, pairs(np.array([11, 12, 13, 14])))) == [(1, 11), (2, 12)]
    # Labels already shared are not matched again.
    assert pairs(np.array([1, 12, 13, 14])) == [[2, 12]]


def test_unify_takes_the_smaller_label_and_drops_duplicates() -> None:
    ps = random_particles(2, 3, labels=np.array([[5, 9, 4], [9, 5, -1]]))
    dropped = unify(ps, np.array([[9, 4]]))  # our 9 is their 4
    assert dropped == 1  # particle 0 now held label 4 twice
    assert sorted(ps.labels[0, :2].tolist()) == [4, 5] and ps.labels[0, 2] == -1
    assert sorted(ps.labels[1, :2].tolist()) == [4, 5]
    np.testing.assert_array_equal(relabel(np.array([1, 2, 3]), np.array([3]), np.array([0])),
                                  [1, 2, 0])


def test_a_neighbour_without_landmarks_changes_nothing_but_weights() -> None:
    mine = random_particles(4, 3, seed=2)
    empty = ParticleSet.empty(4, capacity=0)
    self_w, ws = metropolis_weights(1, np.array([1]))
    v = view_of(mine, empty, ws[0])
    before = mine.copy()
    np.testing.assert_allclose(cross_log_likelihood(mine, v), 0.0)
    fuse_landmarks(mine, [v], self_w)
    assert add_missing_landmarks(mine, [v]) == 0
    np.testing.assert_allclose(mine.means, before.means)
    np.testing.assert_allclose(mine.covs, before.covs)


def holey(rng: np.random.Generator, seed: int, labels: int) -> ParticleSet:
    """6 particles of 8 slots, about a third empty, labelled from 0..labels-1."""
    ps = random_particles(6, 8, seed=seed)
    ps.labels = np.where(rng.random(ps.labels.shape) < 0.3, -1,
                         rng.permutation(labels)[:8][None, :].repeat(6, 0))
    return ps


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 3))
def test_compiled_fusion_and_state_change_give_the_numpy_reference_results(
        seed: int, neighbours: int) -> None:
    pytest.importorskip("numba")
    rng = np.random.default_rng(seed)
    mine = holey(rng, seed, 12)
    views = [view_of(mine, holey(rng, seed + 1 + k, 12), 0.2, robot=k + 2)
             for k in range(neighbours)]
    reference, compiled = mine.copy(), mine.copy()
    fuse_landmarks(reference, views, 1.0 - 0.2 * neighbours)
    fuse_landmarks(compiled, views, 1.0 - 0.2 * neighbours, compiled=True)
    assert (np.abs(reference.means - mine.means) > 1e-9).any() or not any(
        ((v.align >= 0) & (mine.labels >= 0)).any() for v in views)
    np.testing.assert_allclose(compiled.means, reference.means, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(compiled.covs, reference.covs, rtol=1e-12, atol=1e-12)
    assert state_change(mine, compiled, compiled=True) == pytest.approx(
        state_change(mine, reference), rel=1e-9)
    reweighed = reference.copy()
    reweighed.log_w = rng.normal(0.0, 1.0, reweighed.n)
    reweighed.poses[:, 2] += rng.normal(0.0, 3.0, reweighed.n)
    assert state_change(reference, reweighed, compiled=True) == pytest.approx(
        state_change(reference, reweighed), rel=1e-9)
    moved = reference.copy()
    moved.labels[0, 0] = 99
    assert state_change(reference, moved, compiled=True) == np.inf == state_change(
        reference, moved)
    # Slots beyond the other set's capacity: empty ones change nothing, a landmark there
    # is a change without end; so is another particle count.
    wider = reference.copy()
    wider.reserve(2 * wider.capacity)
    for a, b in ((reference, wider), (wider, reference)):
        assert state_change(a, b, compiled=True) == state_change(a, b) == 0.0
    wider.insert(np.array([0]), np.zeros((1, 2)), np.eye(2)[None], np.array([98]))
    wider.insert(np.array([0] * 8), np.zeros((8, 2)), np.tile(np.eye(2), (8, 1, 1)),
                 np.arange(100, 108))
    assert wider.width > reference.capacity
    for a, b in ((reference, wider), (wider, reference)):
        assert state_change(a, b, compiled=True) == np.inf == state_change(a, b)
    fewer = reference.copy()
    fewer.select(np.arange(fewer.n - 1))
    assert state_change(reference, fewer, compiled=True) == np.inf == state_change(
        reference, fewer)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 3), st.sampled_from([0, 2]),
       st.sampled_from([None, 2.0, 9.21]), st.sampled_from([0.0, 1.5]))
def test_compiled_missing_landmark_search_gives_the_numpy_reference_result(
        seed: int, neighbours: int, min_count: int, gate: float | None, floor: float) -> None:
    pytest.importorskip("numba")
    rng = np.random.default_rng(seed)

    def crowded(s: int) -> ParticleSet:
        ps = holey(rng, s, 16)
        ps.means = rng.uniform(-6, 6, ps.means.shape)  # close enough for the gate to bite
        ps.counts = rng.integers(0, 4, ps.counts.shape).astype(np.int16)
        return ps

    mine = crowded(seed)
    views = [view_of(mine, crowded(seed + 1 + k), 0.2, robot=k + 2) for k in range(neighbours)]
    reference, compiled = mine.copy(), mine.copy()
    added = add_missing_landmarks(reference, views, min_count, gate, floor=floor)
    assert add_missing_landmarks(compiled, views, min_count, gate, compiled=True,
                                 floor=floor) == added
    for name in ("labels", "means", "covs", "counts"):
        np.testing.assert_array_equal(getattr(compiled, name), getattr(reference, name))
    # What the reference added is what was asked for: offered, confirmed, not held.
    offered = {(i, int(lab)) for v in views for i in range(mine.n)
               for lab, n in zip(v.labels[v.pair[i]], v.counts[v.pair[i]], strict=True)
               if lab >= 0 and n >= min_count and lab not in mine.labels[i]}
    new = {(i, int(lab)) for i in range(mine.n) for lab in reference.labels[i]
           if lab >= 0 and lab not in mine.labels[i]}
    assert new <= offered and (gate is not None or new == offered)


def test_a_pair_is_unambiguous_only_when_it_beats_every_rival_by_the_margin() -> None:
    """Unit covariances (S = 2 I): a's landmark 0 has b's 0 at d2 0 and b's 1 at d2
    0.5 * 1.5^2 = 1.125, so it is paired below a margin of 1.125 and not above; a's
    landmark 1 stands alone with b's 2. A pair beyond the gate is never kept."""
    a = np.array([[0.0, 0.0], [20.0, 0.0]])
    b = np.array([[0.0, 0.0], [1.5, 0.0], [20.5, 0.0]])
    ca, cb = np.tile(np.eye(2), (2, 1, 1)), np.tile(np.eye(2), (3, 1, 1))
    for margin, pairs in ((1.0, [(0, 0), (1, 2)]), (1.2, [(1, 2)])):
        ia, ib = unambiguous_pairs(a, ca, b, cb, 9.21, margin)
        assert list(zip(ia.tolist(), ib.tolist(), strict=True)) == pairs, margin
        ib, ia = unambiguous_pairs(b, cb, a, ca, 9.21, margin)  # the rival on the other side
        assert sorted(zip(ia.tolist(), ib.tolist(), strict=True)) == pairs, margin
    ia, ib = unambiguous_pairs(a, ca, b, cb, 0.1, 1.0)  # b's 2 is at d2 0.125
    assert list(zip(ia.tolist(), ib.tolist(), strict=True)) == [(0, 0)]
    assert unambiguous_pairs(a, ca, b[:0], cb[:0], 9.21, 1.0)[0].size == 0
