"""SE(2) algebra and frame transforms."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from agents.frames import (
    ADOPT_SIGMA_HEADING,
    FrameTable,
    PointEvidence,
    TransformEvidence,
    detection_transform,
    fuse_transform,
    transform_from_detections,
)
from agents.se2 import (
    compose,
    inverse,
    mean_pose,
    pose_from_detection,
    relative,
    transform_covs,
    transform_points,
    wrap_angle,
)

coords = st.floats(-100, 100, allow_nan=False)
angles = st.floats(-10, 10, allow_nan=False)
poses = st.tuples(coords, coords, angles).map(np.array)


def close_pose(a: np.ndarray, b: np.ndarray, tol: float = 1e-9) -> bool:
    return bool(np.allclose(a[..., :2], b[..., :2], atol=tol)
                and np.allclose(wrap_angle(a[..., 2] - b[..., 2]), 0, atol=tol))


def test_wrap_angle_range_and_boundaries() -> None:
    assert wrap_angle(np.pi) == pytest.approx(-np.pi)
    assert wrap_angle(-np.pi) == pytest.approx(-np.pi)
    assert wrap_angle(3 * np.pi / 2) == pytest.approx(-np.pi / 2)
    assert wrap_angle(-3 * np.pi / 2) == pytest.approx(np.pi / 2)
    assert wrap_angle(np.pi - 1e-12) == pytest.approx(np.pi - 1e-12)
    a = np.linspace(-20, 20, 1001)
    w = wrap_angle(a)
    assert ((w >= -np.pi) & (w < np.pi)).all()
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)


def test_compose_by_hand() -> None:
    a = np.array([1.0, 2.0, np.pi / 2])
    b = np.array([3.0, 0.0, np.pi / 2])
    np.testing.assert_allclose(compose(a, b), [1.0, 5.0, -np.pi], atol=1e-12)


@given(poses, poses)
def test_relative_undoes_compose(a: np.ndarray, b: np.ndarray) -> None:
    assert close_pose(relative(a, compose(a, b)), b, 1e-6)


@given(poses)
def test_inverse_composes_to_identity(a: np.ndarray) -> None:
    assert close_pose(compose(a, inverse(a)), np.zeros(3), 1e-6)
    assert close_pose(compose(inverse(a), a), np.zeros(3), 1e-6)


@given(poses, poses, poses)
def test_compose_is_associative(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> None:
    assert close_pose(compose(compose(a, b), c), compose(a, compose(b, c)), 1e-6)


@given(poses, arrays(float, (4, 2), elements=coords))
def test_transform_points_agrees_with_compose(T: np.ndarray, pts: np.ndarray) -> None:
    as_poses = np.column_stack([pts, np.zeros(4)])
    np.testing.assert_allclose(transform_points(T, pts), compose(T, as_poses)[:, :2],
                               atol=1e-6)


def test_transform_covs_rotates() -> None:
    c = np.diag([4.0, 1.0])
    out = transform_covs(np.array([0.0, 0.0, np.pi / 2]), c)
    np.testing.assert_allclose(out, np.diag([1.0, 4.0]), atol=1e-12)


def test_batch_shapes_broadcast() -> None:
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    batch = compose(a, b)
    for i in range(5):
        np.testing.assert_allclose(batch[i], compose(a[i], b[i]))
    assert compose(a[0], b).shape == (5, 3)


def test_mean_pose_wraps_heading() -> None:
    p = np.array([[0.0, 0.0, np.pi - 0.1], [2.0, 0.0, -np.pi + 0.1]])
    m = mean_pose(p, np.array([0.5, 0.5]))
    assert m[0] == pytest.approx(1.0)
    assert abs(wrap_angle(m[2] - np.pi)) < 1e-9


def _detect(a: np.ndarray, b: np.ndarray, rng: np.random.Generator | None,
            sigma: tuple[float, float, float] = (0.5, np.deg2rad(2), np.deg2rad(5))
            ) -> np.ndarray:
    """What a detector at true pose a measures of a robot at b (range, bearing, heading)."""
    d = b[:2] - a[:2]
    z = np.array([np.hypot(*d), wrap_angle(np.arctan2(d[1], d[0]) - a[2]),
                  wrap_angle(b[2] - a[2])])
    if rng is not None:
        z = z + rng.normal(0, 1, 3) * np.array(sigma)
    return z


def test_transform_from_a_noise_free_detection_is_exact() -> None:
    start_a, start_b = np.array([10.0, 5.0, 0.3]), np.array([40.0, 30.0, -2.0])
    true_a, true_b = np.array([20.0, 20.0, 1.0]), np.array([30.0, 25.0, -0.5])
    # Each robot's estimate of itself, in its own start frame.
    est_a, est_b = relative(start_a, true_a), relative(start_b, true_b)
    truth = relative(start_a, start_b)  # b's frame expressed in a's
    for mine, theirs in [(True, False), (False, True), (True, True)]:
        T = transform_from_detections(
            est_a, est_b, _detect(true_a, true_b, None) if mine else None,
            _detect(true_b, true_a, None) if theirs else None)
        assert T is not None and close_pose(T, truth, 1e-9)
    assert transform_from_detections(est_a, est_b, None, None) is None


def test_transform_from_a_simulated_mutual_detection_is_within_noise() -> None:
    rng = np.random.default_rng(11)
    start_a, start_b = np.array([0.0, 0.0, 0.0]), np.array([50.0, 10.0, 2.5])
    true_a, true_b = np.array([20.0, 20.0, 0.4]), np.array([35.0, 28.0, -2.9])
    est_a, est_b = relative(start_a, true_a), relative(start_b, true_b)
    truth = relative(start_a, start_b)
    errs = []
    for _ in range(200):
        T = transform_from_detections(est_a, est_b, _detect(true_a, true_b, rng),
                                      _detect(true_b, true_a, rng))
        assert T is not None
        errs.append(np.r_[T[:2] - truth[:2], wrap_angle(T[2] - truth[2])])
    errs = np.array(errs)
    # Unbiased, and the heading error is the average of two 5-degree measurements.
    assert np.abs(errs.mean(0)[:2]).max() < 0.5
    assert errs[:, 2].std() == pytest.approx(np.deg2rad(5) / np.sqrt(2), rel=0.2)


def test_pose_from_detection() -> None:
    np.testing.assert_allclose(pose_from_detection(np.array([2.0, np.pi / 2, 0.5])),
                               [0.0, 2.0, 0.5], atol=1e-12)


def test_frame_table_chains_and_inverts() -> None:
    t = FrameTable()
    T32, T21 = np.array([5.0, 0.0, 0.5]), np.array([-3.0, 2.0, -1.0])
    t.add(3, 2, T32)
    t.add(2, 1, T21)
    assert close_pose(t.find(3, 1), compose(T21, T32))
    assert close_pose(t.find(1, 3), inverse(compose(T21, T32)))
    assert t.find(3, 4) is None
    other = FrameTable()
    frm, to, Ts = t.arrays()
    other.merge(frm, to, Ts)
    assert close_pose(other.find(3, 1), compose(T21, T32))


def test_detection_transform_covariance_matches_monte_carlo() -> None:
    rng = np.random.default_rng(21)
    start_a, start_b = np.array([0.0, 0.0, 0.0]), np.array([40.0, -5.0, 1.0])
    true_a, true_b = np.array([10.0, 10.0, 0.3]), np.array([25.0, 12.0, -2.8])
    est_a, est_b = relative(start_a, true_a), relative(start_b, true_b)
    sigma = (0.5, np.deg2rad(2), np.deg2rad(5))
    det_cov = np.diag(sigma) ** 2
    pose_cov = np.diag([0.04, 0.04, 1e-4])
    _, P_pose, P_det = detection_transform(est_a, pose_cov, est_b, pose_cov,
                                           _detect(true_a, true_b, None), None, det_cov)
    P = P_pose + P_det
    samples = []
    for _ in range(4000):
        a = est_a + rng.multivariate_normal(np.zeros(3), pose_cov)
        b = est_b + rng.multivariate_normal(np.zeros(3), pose_cov)
        T = transform_from_detections(a, b, _detect(true_a, true_b, rng, sigma), None)
        samples.append(T)
    S = np.array(samples)
    S[:, 2] = wrap_angle(S[:, 2] - S[0, 2])
    np.testing.assert_allclose(np.cov(S.T), P, rtol=0.15, atol=1e-3)


def test_fuse_transform_follows_shared_landmarks_against_a_loose_prior() -> None:
    rng = np.random.default_rng(9)
    T_true = np.array([4.0, -3.0, 0.3])
    theirs = rng.uniform(-20, 20, (12, 2))
    mine = transform_points(T_true, theirs)
    covs = np.tile(np.eye(2) * 0.01, (12, 1, 1))
    labels = np.arange(12)
    T0 = T_true + np.array([1.0, -1.0, np.deg2rad(4)])
    loose = np.diag([4.0, 4.0, np.deg2rad(10) ** 2])
    for known in (True, False):
        T = fuse_transform(T0, loose, (mine, covs, labels), (theirs, covs, labels), known, 9.21)
        assert close_pose(T, T_true, 1e-3)
    # A very tight prior wins; with nothing shared the prior is returned.
    tight = np.diag([1e-8, 1e-8, 1e-10])
    assert close_pose(fuse_transform(T0, tight, (mine, covs, labels), (theirs, covs, labels),
                                     True, 9.21), T0, 1e-3)
    assert fuse_transform(T0, loose, (mine, covs, labels), (theirs, covs, labels + 100),
                          True, 9.21) is T0


def test_fuse_transform_with_a_margin_uses_only_landmarks_nothing_else_matches() -> None:
    """Unknown association: of landmarks standing in twins 0.2 m apart, a neighbour's
    estimates (here swapped and 0.3 m off) cannot say which is which. The one-to-one
    assignment pairs them anyway and they pull the transform off; with a margin only
    the lone landmarks fix it, and a map of twins alone leaves the prior."""
    T_true = np.array([4.0, -3.0, 0.3])
    lone = np.array([[-15.0, -15.0], [-15.0, 15.0], [15.0, -15.0], [15.0, 15.0], [0.0, 18.0]])
    centres = np.array([[-6.0, 0.0], [6.0, 0.0], [0.0, -8.0], [0.0, 6.0]])
    twins = (centres[:, None, :] + [[0.0, 0.0], [0.2, 0.0]]).reshape(-1, 2)
    seen_twins = twins.reshape(-1, 2, 2)[:, ::-1].reshape(-1, 2) + np.array([0.3, 0.0])
    theirs = np.concatenate([lone, seen_twins])
    mine = transform_points(T_true, np.concatenate([lone, twins]))
    covs = np.tile(np.eye(2) * 0.01, (len(mine), 1, 1))
    labels = np.arange(len(mine))
    T0 = T_true + np.array([0.5, -0.5, np.deg2rad(2)])
    loose = np.diag([4.0, 4.0, np.deg2rad(10) ** 2])
    both = ((mine, covs, labels), (theirs, covs, labels))
    assert not close_pose(fuse_transform(T0, loose, *both, False, 9.21), T_true, 0.05)
    assert close_pose(fuse_transform(T0, loose, *both, False, 9.21, margin=1.0), T_true, 1e-3)
    k = len(lone)
    only_twins = ((mine[k:], covs[k:], labels[k:]), (theirs[k:], covs[k:], labels[k:]))
    assert fuse_transform(T0, loose, *only_twins, False, 9.21, margin=1.0) is T0


def test_transform_evidence_accumulates_until_ready() -> None:
    P = np.diag([1.0, 1.0, (3 * ADOPT_SIGMA_HEADING) ** 2])
    exact = 1e-12 * np.eye(3)  # the detection noise alone
    ev = TransformEvidence(np.array([1.0, 2.0, 3.1]), exact, P)
    assert not ev.ready()
    for k in range(9):
        ev.add(np.array([1.0, 2.0, -3.1 if k % 2 else 3.1]), exact, P)
    T, P9 = ev.estimate()
    np.testing.assert_allclose(P9, P / 10, atol=1e-9)
    assert abs(wrap_angle(T[2] - np.pi)) < 0.1  # the mean across the +-pi seam
    assert ev.ready()


def test_transform_evidence_keeps_the_robots_pose_uncertainty() -> None:
    # The robots' pose errors persist from one detection to the next: detections
    # average the detection noise away, not the pose part of the covariance; the
    # frame is ready once the detection noise is below the pose part.
    P_pose = np.diag([0.5, 0.5, np.deg2rad(2) ** 2])
    P_det = np.diag([0.2, 0.2, np.deg2rad(5) ** 2])
    ev = TransformEvidence(np.zeros(3), P_pose, P_det)
    for count in range(2, 8):
        assert not ev.ready()
        ev.add(np.zeros(3), P_pose, P_det)
        assert ev.count == count
    assert ev.ready()  # 7 detections: (5 deg)^2 / 7 < (2 deg)^2 < (5 deg)^2 / 6
    _, P = ev.estimate()
    np.testing.assert_allclose(P, P_pose + P_det / 7)


def test_point_evidence_recovers_a_transform_from_headingless_detections() -> None:
    rng = np.random.default_rng(31)
    T = np.array([12.0, -4.0, 0.8])
    ev = PointEvidence()
    cov = np.eye(2) * 0.05**2
    # The same robot position seen in both frames, at a few places along a drive.
    a = np.linspace(0, np.pi, 8)
    q = 10 * np.column_stack([np.cos(a), np.sin(a)])  # round a bend
    for i, qi in enumerate(q):
        ev.add(transform_points(T, qi) + rng.normal(0, 0.05, 2), qi, cov, cov)
        if i < 2:
            assert ev.estimate() is None  # fewer than three pairs
    est = ev.estimate()
    assert est is not None
    assert close_pose(est[0], T, 0.1)
    assert np.sqrt(est[1][2, 2]) < np.deg2rad(1.0) and ev.ready()


def test_point_evidence_refuses_degenerate_geometry() -> None:
    ev = PointEvidence()
    for _ in range(10):  # the detected robot stood still: no rotation is defined
        ev.add(np.array([3.0, 4.0]), np.array([1.0, 1.0]), np.eye(2), np.eye(2))
    assert ev.estimate() is None and not ev.ready()
    # Points on one line do define the rotation (a line has a direction).
    T = np.array([1.0, 2.0, 0.5])
    line = PointEvidence()
    for x in range(10):
        q = np.array([float(x), 0.0])
        line.add(transform_points(T, q), q, np.eye(2) * 1e-4, np.eye(2) * 1e-4)
    est = line.estimate()
    assert est is not None and close_pose(est[0], T, 1e-6)
