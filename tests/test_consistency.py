"""Tests of cslam.consistency: NEES, the chi-square band and its summary."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cslam.consistency import band95, nees, pose_nees, summarise, unique_to_matrix


def test_nees_by_hand_and_where_it_is_undefined() -> None:
    err = np.array([[1.0, 2.0], [1.0, 0.0], [np.nan, 0.0], [1.0, 1.0], [1.0, 1.0],
                    [1.0, 1.0]])
    cov = np.array([np.diag([1.0, 4.0]), [[2.0, 1.0], [1.0, 1.0]], np.eye(2),
                    np.diag([1.0, 0.0]),  # singular
                    [[1.0, 1.0], [1.0, 1.0 + 1e-15]],  # singular but for rounding
                    np.diag([1.0, -1.0])])  # not positive definite
    got = nees(err, cov)
    # [1, 0] against [[2, 1], [1, 1]]: its inverse is [[1, -1], [-1, 2]], so 1.
    assert got[:2] == pytest.approx([2.0, 1.0])
    assert np.isnan(got[2:]).all()


def test_gaussian_errors_have_nees_near_the_dimension() -> None:
    rng = np.random.default_rng(8)
    a = rng.normal(0, 1, (3, 3))
    cov = a @ a.T + np.eye(3)
    err = rng.multivariate_normal(np.zeros(3), cov, 20000)
    mean, inside = summarise(nees(err, np.broadcast_to(cov, (20000, 3, 3))), 3)
    assert mean == pytest.approx(3.0, abs=0.1) and inside == pytest.approx(0.95, abs=0.01)


def test_band_and_summary() -> None:
    assert band95(3) == pytest.approx((0.2158, 9.3484), abs=1e-4)
    assert band95(2) == pytest.approx((0.0506, 7.3778), abs=1e-4)
    assert summarise(np.array([0.1, 0.9, np.nan, 20.0]), 3) == pytest.approx((7.0, 1 / 3))
    assert all(math.isnan(v) for v in summarise(np.array([np.nan]), 2))


def test_pose_nees_turns_the_covariance_into_the_world() -> None:
    # Local cov diag(4, 1, 0.25) under a start heading of pi/2 is diag(1, 4, 0.25):
    # an error of 2 m along world y is 1, and a heading error wraps the short way.
    start = np.array([3.0, 4.0, math.pi / 2])
    cov = np.diag([4.0, 1.0, 0.25])
    assert pose_nees(np.array([0.0, 2.0, 0.0]), np.zeros(3), start, cov) == pytest.approx(1.0)
    est, truth = np.array([0.0, 0.0, math.pi - 0.25]), np.array([0.0, 0.0, -math.pi + 0.25])
    assert pose_nees(est, truth, start, cov) == pytest.approx(1.0)


def test_unique_to_matrix() -> None:
    np.testing.assert_array_equal(unique_to_matrix(np.array([[1.0, 2.0, 3.0]])),
                                  [[[1.0, 2.0], [2.0, 3.0]]])
