"""Tests of cslam.metrics: frames, gated landmark matching, map and pose errors."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from cslam.metrics import (
    MapMetrics,
    aligned_map_error,
    ate_rmse,
    covs_to_world,
    map_metrics,
    match_landmarks,
    points_to_world,
    position_error,
    rigid_fit_error,
    se2_to_world,
    wrap_angle,
)


def _se2_matrix(p: np.ndarray) -> np.ndarray:
    c, s = math.cos(p[2]), math.sin(p[2])
    return np.array([[c, -s, p[0]], [s, c, p[1]], [0.0, 0.0, 1.0]])


# ---------------------------------------------------------------- angles and frames


def test_wrap_angle_range_is_half_open() -> None:
    a = np.array([0.0, np.pi, -np.pi, 3 * np.pi, 2 * np.pi, -0.5, 7.0])
    np.testing.assert_allclose(wrap_angle(a), [0.0, -np.pi, -np.pi, -np.pi, 0.0, -0.5,
                                               7.0 - 2 * np.pi], atol=1e-12)
    # np.mod rounds a tiny negative remainder up to 2 pi; the result must still be < pi.
    w = wrap_angle(np.nextafter(-np.pi, -4.0))
    assert -np.pi <= w < np.pi


def test_se2_to_world_hand_computed() -> None:
    start = np.array([10.0, 20.0, np.pi / 2])
    local = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, np.pi], [3.0, 4.0, -np.pi / 4]])
    want = np.array([[10.0, 21.0, np.pi / 2],
                     [8.0, 20.0, -np.pi / 2],  # pi/2 + pi wraps to -pi/2
                     [6.0, 23.0, np.pi / 4]])
    np.testing.assert_allclose(se2_to_world(start, local), want, atol=1e-12)
    np.testing.assert_allclose(se2_to_world(start, local[0]), want[0], atol=1e-12)


def test_se2_to_world_matches_matrix_composition_and_broadcasts() -> None:
    rng = np.random.default_rng(4021)
    start = np.array([3.0, -7.0, 2.5])
    local = rng.uniform(-20, 20, size=(4, 5, 3))
    out = se2_to_world(start, local)
    assert out.shape == (4, 5, 3)
    for p, q in zip(local.reshape(-1, 3), out.reshape(-1, 3), strict=True):
        m = _se2_matrix(start) @ _se2_matrix(p)
        np.testing.assert_allclose(q[:2], m[:2, 2], atol=1e-9)
        assert q[2] == pytest.approx(math.atan2(m[1, 0], m[0, 0]), abs=1e-9)
        assert -np.pi <= q[2] < np.pi


def test_points_to_world_hand_computed() -> None:
    start = np.array([1.0, 2.0, np.pi / 2])
    np.testing.assert_allclose(points_to_world(start, np.array([[3.0, 4.0], [0.0, 0.0]])),
                               [[-3.0, 5.0], [1.0, 2.0]], atol=1e-12)
    pts = np.array([[5.0, -1.0]])
    np.testing.assert_allclose(points_to_world(np.zeros(3), pts), pts)
    assert points_to_world(start, np.empty((0, 2))).shape == (0, 2)


def test_points_to_world_agrees_with_se2_to_world() -> None:
    rng = np.random.default_rng(77)
    start = np.array([-4.0, 9.0, -2.0])
    poses = rng.uniform(-10, 10, size=(6, 3))
    np.testing.assert_allclose(points_to_world(start, poses[:, :2]),
                               se2_to_world(start, poses)[:, :2], atol=1e-12)


def test_covs_to_world_rotates() -> None:
    # A quarter turn swaps the axes and flips the sign of the cross term.
    start = np.array([5.0, 5.0, np.pi / 2])
    np.testing.assert_allclose(covs_to_world(start, np.array([[4.0, 0.0, 1.0],
                                                              [2.0, 0.5, 1.0]])),
                               [[1.0, 0.0, 4.0], [1.0, -0.5, 2.0]], atol=1e-12)
    rng = np.random.default_rng(9)
    a = rng.normal(size=(2, 2))
    s = a @ a.T + np.eye(2)
    theta = 0.7
    r = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    want = r @ s @ r.T
    got = covs_to_world(np.array([0.0, 0.0, theta]), np.array([s[0, 0], s[0, 1], s[1, 1]]))
    np.testing.assert_allclose(got, [want[0, 0], want[0, 1], want[1, 1]], atol=1e-12)


def test_bad_start_shape_is_refused() -> None:
    with pytest.raises(ValueError, match="shape"):
        points_to_world(np.zeros(2), np.zeros((1, 2)))


# ---------------------------------------------------------------- matching


def test_far_spurious_estimate_does_not_steal_a_match() -> None:
    truth = np.array([[0.0, 0.0], [12.0, 0.0]])
    est = np.array([[3.0, 0.0], [-30.0, 0.0]])  # est 0 is 3 m from truth 0; est 1 is far
    # Without the gate the assignment pairs est 1 with truth 0, leaving est 0 on truth 1
    # (9 m, outside the gate): gating afterwards would leave no match at all.
    r, c = linear_sum_assignment(np.linalg.norm(est[:, None] - truth[None], axis=2))
    assert dict(zip(r, c, strict=True)) == {0: 1, 1: 0}
    ei, ti = match_landmarks(est, truth, gate=5.0)
    assert ei.tolist() == [0]
    assert ti.tolist() == [0]


def test_matches_name_the_landmarks_of_the_whole_world() -> None:
    # A map covering a corner of a large world: the far landmarks are passed over, and
    # the matches still index the full landmark list.
    truth = np.array([[500.0, 500.0], [0.0, 0.0], [-400.0, 3.0], [10.0, 0.0], [7.0, 14.0]])
    est = np.array([[9.0, 0.5], [np.nan, 0.0], [0.5, 0.0], [7.0, 18.0]])
    ei, ti = match_landmarks(est, truth, gate=5.0)
    assert dict(zip(ei.tolist(), ti.tolist(), strict=True)) == {0: 3, 2: 1, 3: 4}
    assert match_landmarks(est[1:2], truth, 5.0)[0].size == 0  # only NaN: no match


def test_lone_far_estimate_is_not_matched() -> None:
    ei, ti = match_landmarks(np.array([[100.0, 100.0]]), np.array([[0.0, 0.0]]), 5.0)
    assert ei.size == 0 and ti.size == 0


def test_matching_is_one_to_one_and_prefers_the_nearer() -> None:
    truth = np.array([[0.0, 0.0]])
    est = np.array([[2.0, 0.0], [0.0, 1.0]])
    ei, ti = match_landmarks(est, truth, 5.0)
    assert ei.tolist() == [1] and ti.tolist() == [0]


def test_matching_maximises_pairs_within_the_gate() -> None:
    truth = np.array([[0.0, 0.0], [4.0, 0.0]])
    est = np.array([[2.0, 0.0], [-2.5, 0.0]])  # est 1 can only go to truth 0
    ei, ti = match_landmarks(est, truth, 5.0)
    assert dict(zip(ei.tolist(), ti.tolist(), strict=True)) == {0: 1, 1: 0}


def test_gate_is_inclusive_and_empty_inputs() -> None:
    ei, ti = match_landmarks(np.array([[3.0, 4.0]]), np.array([[0.0, 0.0]]), 5.0)
    assert ei.tolist() == [0] and ti.tolist() == [0]
    for est, truth in ((np.empty((0, 2)), np.zeros((3, 2))),
                       (np.zeros((3, 2)), np.empty((0, 2)))):
        ei, ti = match_landmarks(est, truth, 5.0)
        assert ei.size == 0 and ti.size == 0


def _brute_force(est: np.ndarray, truth: np.ndarray, gate: float) -> tuple[int, float]:
    """Most pairs within the gate, then least total distance, by enumeration."""
    d = np.linalg.norm(est[:, None] - truth[None], axis=2)
    best = (0, 0.0)
    for k in range(1, min(len(est), len(truth)) + 1):
        for rows in itertools.combinations(range(len(est)), k):
            for cols in itertools.permutations(range(len(truth)), k):
                dd = d[list(rows), list(cols)]
                if (dd <= gate).all() and (k > best[0] or dd.sum() < best[1]):
                    best = (k, float(dd.sum()))
    return best


def test_matching_is_optimal_against_brute_force() -> None:
    rng = np.random.default_rng(2024)
    for _ in range(200):
        est = rng.uniform(0, 12, size=(rng.integers(0, 5), 2))
        truth = rng.uniform(0, 12, size=(rng.integers(0, 5), 2))
        ei, ti = match_landmarks(est, truth, gate=4.0)
        assert len(set(ei.tolist())) == ei.size and len(set(ti.tolist())) == ti.size
        d = np.linalg.norm(est[ei] - truth[ti], axis=1)
        assert (d <= 4.0).all()
        count, cost = _brute_force(est, truth, 4.0)
        assert ei.size == count
        assert d.sum() == pytest.approx(cost, abs=1e-9)


def test_matching_a_whole_map_is_as_good_as_one_assignment_of_everything() -> None:
    """At a map's scale (pairs that are each other's only partner are paired directly,
    the rest by the assignment): as many pairs within the gate, and as short in all,
    as one assignment over every estimate and landmark finds."""
    rng = np.random.default_rng(7)
    for spread in (0.5, 2.0, 4.0):
        truth = rng.uniform(0, 100, size=(100, 2))
        est = np.vstack([truth[rng.permutation(100)[:90]] + rng.normal(0, spread, (90, 2)),
                         rng.uniform(0, 100, size=(15, 2))])  # and spurious ones
        ei, ti = match_landmarks(est, truth, gate=5.0)
        assert (np.diff(ei) > 0).all() and len(set(ti.tolist())) == ti.size
        d = np.linalg.norm(est[:, None] - truth[None], axis=2)
        ok = d <= 5.0
        r, c = linear_sum_assignment(np.where(ok, d, 1e9))
        keep = ok[r, c]
        assert ei.size == keep.sum()
        assert d[ei, ti].sum() == pytest.approx(d[r[keep], c[keep]].sum(), rel=1e-12)


# ---------------------------------------------------------------- errors


def test_map_metrics_exact_values() -> None:
    truth = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    est = np.array([[0.0, 3.0], [10.0, -4.0], [50.0, 50.0]])
    m = map_metrics(est, truth, 5.0)
    assert m == MapMetrics(mean_error=3.5, rmse=math.sqrt(12.5), coverage=2, spurious=1)


def test_map_metrics_with_no_match() -> None:
    m = map_metrics(np.array([[90.0, 90.0], [80.0, 80.0]]), np.zeros((1, 2)), 5.0)
    assert math.isnan(m.mean_error) and math.isnan(m.rmse)
    assert (m.coverage, m.spurious) == (0, 2)
    m = map_metrics(np.empty((0, 2)), np.zeros((1, 2)), 5.0)
    assert math.isnan(m.mean_error) and (m.coverage, m.spurious) == (0, 0)


def test_position_error_and_ate() -> None:
    est = np.array([[3.0, 4.0, 1.0], [1.0, 1.0, -2.0]])
    truth = np.array([[0.0, 0.0, -1.0], [1.0, 1.0, 2.0]])  # headings do not count
    np.testing.assert_allclose(position_error(est, truth), [5.0, 0.0])
    assert float(position_error(est[0], truth[0])) == 5.0
    assert ate_rmse(np.array([3.0, 4.0])) == pytest.approx(math.sqrt(12.5))
    assert math.isnan(ate_rmse(np.array([])))


def test_aligned_map_error_removes_only_the_rigid_registration_error() -> None:
    rng = np.random.default_rng(12)
    truth = rng.uniform(0, 50, (30, 2))
    turned = points_to_world(np.array([1.0, -0.5, np.deg2rad(2.0)]), truth)
    assert map_metrics(turned, truth, 5.0).mean_error > 0.5
    assert aligned_map_error(turned, truth, 5.0) == pytest.approx(0.0, abs=1e-9)
    # Shape errors stay: independent noise of 0.3 m per axis is not aligned away.
    noisy = truth + rng.normal(0, 0.3, truth.shape)
    assert aligned_map_error(noisy, truth, 5.0) == pytest.approx(
        map_metrics(noisy, truth, 5.0).mean_error, rel=0.15)
    assert math.isnan(aligned_map_error(truth[:2], truth, 5.0))


def test_rigid_fit_error_of_given_pairs() -> None:
    """Pairs given by row, not matched: a map turned by 20 degrees about a far point
    (beyond any matching gate) fits exactly; a swapped pair does not."""
    rng = np.random.default_rng(3)
    truth = rng.uniform(0, 50, (20, 2))
    turned = points_to_world(np.array([40.0, -30.0, np.deg2rad(20.0)]), truth)
    assert rigid_fit_error(turned, truth) == pytest.approx(0.0, abs=1e-9)
    swapped = turned.copy()
    swapped[[0, 1]] = swapped[[1, 0]]
    assert rigid_fit_error(swapped, truth) > 0.1
    assert math.isnan(rigid_fit_error(turned[:2], truth[:2]))
