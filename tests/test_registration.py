"""Robust registration of two landmark maps (agents.registration)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.registration import (
    register,
    transform_compatible,
)
from agents.se2 import inverse, transform_points, wrap_angle

SIGMA = 0.3


def maps(seed: int, T: np.ndarray | None = None, n_p: int = 100, extent: float = 60.0
         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """My map (n_p landmarks) and a neighbour's sharing 40% of them, 30% of its own
    being outliers placed at random, both with SIGMA noise; T the neighbour's frame in mine.
    ->  p, p_covs, q, q_covs, T, truth (the p index of each q landmark, -1 for outliers)"""
    rng = np.random.default_rng(seed)
    world = rng.uniform(0, extent, (n_p, 2))
    shared = rng.choice(n_p, int(0.4 * n_p), replace=False)
    n_out = round(0.3 * shared.size / 0.7)
    if T is None:
        T = np.array([rng.uniform(0, extent), rng.uniform(0, extent), rng.uniform(-np.pi, np.pi)])
    pts = np.vstack([world[shared], rng.uniform(0, extent, (n_out, 2))])
    truth = np.concatenate([shared, np.full(n_out, -1)])
    perm = rng.permutation(truth.size)
    q = transform_points(inverse(T), pts[perm]) + rng.normal(0, SIGMA, (truth.size, 2))
    p = world + rng.normal(0, SIGMA, world.shape)
    return (p, np.tile(np.eye(2) * SIGMA**2, (n_p, 1, 1)), q,
            np.tile(np.eye(2) * SIGMA**2, (truth.size, 1, 1)), T, truth[perm])


def errors(T_est: np.ndarray, T: np.ndarray) -> tuple[float, float]:
    """Position (m) and heading (deg) error."""
    return (float(np.hypot(*(T_est[:2] - T[:2]))),
            float(np.rad2deg(abs(wrap_angle(T_est[2] - T[2])))))


def off_prior(T: np.ndarray, sigma_xy: float = 3.0, sigma_th: float = np.deg2rad(10.0)
              ) -> tuple[np.ndarray, np.ndarray]:
    """A prior 3 m and 10 degrees off T, with the uncertainty that allows."""
    return (T + np.array([3.0 / np.sqrt(2), 3.0 / np.sqrt(2), np.deg2rad(10.0)]),
            np.diag([sigma_xy**2, sigma_xy**2, sigma_th**2]))


def check(R, T: np.ndarray, truth: np.ndarray) -> None:
    assert R is not None
    dxy, dth = errors(R.T, T)
    assert dxy < 0.3 and dth < 1.0, (dxy, dth)
    # The covariance is honest: the error lies well within it.
    d = R.T - T
    d[2] = wrap_angle(d[2])
    assert d @ np.linalg.solve(R.cov, d) < 16.0
    # One-to-one, and almost every inlier is a true pair.
    assert np.unique(R.ia).size == R.ia.size and np.unique(R.ib).size == R.ib.size
    right = (truth[R.ib] == R.ia).sum()
    assert right >= 0.85 * R.count and right >= 0.8 * (truth >= 0).sum()


@pytest.mark.parametrize("seed", range(6))
def test_recovers_transform_from_an_off_prior(seed: int) -> None:
    p, pc, q, qc, T, truth = maps(seed)
    prior = off_prior(T)
    # The prior alone is far off the bounds checked.
    assert errors(prior[0], T)[0] > 2.9 and errors(prior[0], T)[1] > 9.9
    R = register(p, pc, q, qc, prior, np.random.default_rng(seed))
    check(R, T, truth)
    assert R.prior_used


@pytest.mark.parametrize("seed", range(6, 12))
def test_recovers_transform_without_prior(seed: int) -> None:
    p, pc, q, qc, T, truth = maps(seed)
    R = register(p, pc, q, qc, None, np.random.default_rng(seed))
    check(R, T, truth)
    assert not R.prior_used and R.rival < 0.7 * R.count


def test_wrong_confident_prior_is_left_out() -> None:
    p, pc, q, qc, T, truth = maps(3)
    T0, _ = off_prior(T)
    R = register(p, pc, q, qc, (T0, np.diag([0.1, 0.1, 1e-3])), np.random.default_rng(0))
    check(R, T, truth)
    assert not R.prior_used


def test_deterministic_given_rng() -> None:
    p, pc, q, qc, _, _ = maps(4)
    a = register(p, pc, q, qc, None, np.random.default_rng(7))
    b = register(p, pc, q, qc, None, np.random.default_rng(7))
    assert a is not None and b is not None
    assert np.array_equal(a.T, b.T) and np.array_equal(a.ib, b.ib)


@pytest.mark.parametrize("seed", range(8))
def test_unrelated_maps_do_not_register(seed: int) -> None:
    rng = np.random.default_rng(seed)
    p, q = rng.uniform(0, 60, (100, 2)), rng.uniform(0, 60, (57, 2))
    c = np.eye(2) * SIGMA**2
    R = register(p, np.tile(c, (100, 1, 1)), q, np.tile(c, (57, 1, 1)), None, rng)
    assert R is None


def grid_maps(part: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A square 8x8 grid (5 m) as my map, and the whole of it or its 5x5 inner part as the
    neighbour's: many placements fit as well as the true one."""
    rng = np.random.default_rng(1)
    g = np.stack(np.meshgrid(np.arange(8) * 5.0, np.arange(8) * 5.0), -1).reshape(-1, 2)
    inner = [i for i in range(64) if 1 <= i % 8 <= 5 and 1 <= i // 8 <= 5] if part else slice(None)
    T = np.array([3.0, -7.0, 0.4])
    q = transform_points(inverse(T), g[inner])
    q = q + rng.normal(0, SIGMA, q.shape)
    p = g + rng.normal(0, SIGMA, g.shape)
    c = np.eye(2) * SIGMA**2
    return p, np.tile(c, (len(p), 1, 1)), q, np.tile(c, (len(q), 1, 1)), T


@pytest.mark.parametrize("part", [False, True])
def test_repeated_grid_is_ambiguous(part: bool) -> None:
    p, pc, q, qc, T = grid_maps(part)
    for seed in range(3):
        assert register(p, pc, q, qc, None, np.random.default_rng(seed)) is None
    # A loose prior (a whole cell) between placements: no answer, or the right one.
    R = register(p, pc, q, qc, (T + np.array([2.5, 2.5, 0.0]), np.diag([25.0, 25.0, 0.3])),
                 np.random.default_rng(0))
    assert R is None or max(errors(R.T, T)[0] / 0.3, errors(R.T, T)[1]) < 1.0


def test_repeated_grid_with_a_good_prior_registers() -> None:
    p, pc, q, qc, T = grid_maps(False)
    R = register(p, pc, q, qc, (T + np.array([1.0, -1.0, 0.05]), np.diag([1.0, 1.0, 0.01])),
                 np.random.default_rng(0))
    assert R is not None and R.prior_used
    dxy, dth = errors(R.T, T)
    assert dxy < 0.3 and dth < 1.0


def test_too_few_landmarks() -> None:
    p, pc, q, qc, T, _ = maps(0)
    assert register(p[:0], pc[:0], q, qc, None, np.random.default_rng(0)) is None
    assert register(p, pc, q[:2], qc[:2], off_prior(T), np.random.default_rng(0)) is None


@settings(max_examples=12, deadline=None)
@given(st.floats(-80, 80), st.floats(-80, 80), st.floats(-np.pi, np.pi),
       st.integers(0, 2**31 - 1))
def test_random_transforms(x: float, y: float, th: float, seed: int) -> None:
    T = np.array([x, y, th])
    p, pc, q, qc, T, truth = maps(seed, T, n_p=80, extent=50.0)
    R = register(p, pc, q, qc, None, np.random.default_rng(seed))
    assert R is not None
    # The neighbour's origin may lie far off the maps: check the error at its landmarks.
    moved = transform_points(R.T, q[truth >= 0]) - transform_points(T, q[truth >= 0])
    assert np.abs(moved).max() < 0.6
    assert abs(wrap_angle(R.T[2] - T[2])) < np.deg2rad(1.0)


def test_time_100_by_100() -> None:
    p, pc, _, _, T, _ = maps(0)
    rng = np.random.default_rng(0)
    q = np.vstack([transform_points(inverse(T), p[:40]), rng.uniform(0, 60, (60, 2))])
    register(p, pc, q, pc, None, rng)
    times = []
    for _ in range(7):
        t = time.process_time()
        register(p, pc, q, pc, None, rng)
        times.append(time.process_time() - t)
    # ~10-20 ms here; loose, for a loaded machine.
    assert np.median(times) < 0.08


def test_transforms_compatible_across_the_heading_wrap() -> None:
    P = np.diag([0.1, 0.1, 0.01])
    a = np.array([1.0, 2.0, np.pi - 0.01])
    b = np.array([1.2, 2.1, -np.pi + 0.01])  # close across the heading wrap
    assert transform_compatible(a, P, b, P)
    assert not transform_compatible(a, P, b + np.array([3.0, 0.0, 0.0]), P)
