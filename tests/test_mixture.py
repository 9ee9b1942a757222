"""Tests of agents.mixture: the particle mixture's covariances about an estimate, against
loops over particles and by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.consensus import pose_covariance
from agents.mixture import landmark_mixture_covs, pose_mixture_cov
from agents.se2 import wrap_angle
from tests.factories import random_particles


def test_pose_moment_about_the_mean_is_the_covariance_and_grows_off_it() -> None:
    rng = np.random.default_rng(5)
    poses = rng.normal(0, [1.0, 2.0, 0.3], (40, 3))
    w = rng.uniform(0.1, 1.0, 40)
    w /= w.sum()
    mean = np.array([w @ poses[:, 0], w @ poses[:, 1],
                     math.atan2(w @ np.sin(poses[:, 2]), w @ np.cos(poses[:, 2]))])
    # consensus.pose_covariance is the same about the mean, plus its floor
    np.testing.assert_allclose(pose_mixture_cov(poses, w, mean),
                               pose_covariance(poses, w) - 1e-6 * np.eye(3), atol=1e-9)
    off = mean + np.array([0.5, -1.0, 0.2])
    want = sum(wi * np.outer(d, d) for wi, d in zip(
        w, np.column_stack([poses[:, :2] - off[:2], wrap_angle(poses[:, 2] - off[2])]),
        strict=True))
    np.testing.assert_allclose(pose_mixture_cov(poses, w, off), want, atol=1e-12)


def test_pose_headings_are_wrapped_about_the_estimate() -> None:
    poses = np.array([[0.0, 0.0, math.pi - 0.1], [0.0, 0.0, -math.pi + 0.1]])
    cov = pose_mixture_cov(poses, np.array([0.5, 0.5]), np.array([0.0, 0.0, math.pi]))
    assert cov[2, 2] == pytest.approx(0.01)  # 0.1 rad either side, not 2 pi - 0.1


def _reference(ps: object, query: np.ndarray, about: np.ndarray) -> np.ndarray:
    """A loop over labels and particles."""
    w = ps.weights()  # type: ignore[attr-defined]
    out = np.full((len(query), 3), np.nan)
    for k, lab in enumerate(query):
        total, acc = 0.0, np.zeros((2, 2))
        for i in range(ps.n):  # type: ignore[attr-defined]
            slots = np.flatnonzero(ps.labels[i] == lab)  # type: ignore[attr-defined]
            if slots.size:
                d = ps.means[i, slots[0]] - about[k]  # type: ignore[attr-defined]
                acc += w[i] * (ps.covs[i, slots[0]] + np.outer(d, d))  # type: ignore[attr-defined]
                total += w[i]
        if total:
            acc /= total
            out[k] = acc[0, 0], acc[0, 1], acc[1, 1]
    return out


def test_landmark_mixture_matches_labels_across_particles() -> None:
    n, m = 30, 6
    rng = np.random.default_rng(11)
    # Labels in a different slot order per particle, some missing in some particles.
    labels = np.array([rng.permutation(np.arange(100, 100 + m)) for _ in range(n)])
    labels[rng.uniform(size=labels.shape) < 0.3] = -1
    labels[0] = np.arange(100, 100 + m)  # the "best" particle holds every label
    ps = random_particles(n, m, seed=3, labels=labels)
    query = np.array([104, 100, 102, 103, 101, 105, 999])  # 999: held by none
    about = rng.normal(0, 5, (len(query), 2))
    got = landmark_mixture_covs(ps.means, ps.covs, ps.labels, ps.weights(), query, about)
    want = _reference(ps, query, about)
    np.testing.assert_allclose(got, want, atol=1e-9)
    assert np.isnan(got[-1]).all() and np.isfinite(got[:-1]).all()


def test_landmark_mixture_by_hand() -> None:
    # Two particles hold label 7 at (0, 0) and (2, 0), unit covariances, weights 1/4 and
    # 3/4 (a third, weight 0, lacks it); about (1.5, 0): 1 + (1/4 * 2.25 + 3/4 * 0.25).
    means = np.array([[[0.0, 0.0]], [[2.0, 0.0]], [[9.0, 9.0]]])
    covs = np.tile(np.eye(2), (3, 1, 1, 1))
    labels = np.array([[7], [7], [-1]])
    got = landmark_mixture_covs(means, covs, labels, np.array([0.25, 0.75, 0.0]),
                                np.array([7]), np.array([[1.5, 0.0]]))
    np.testing.assert_allclose(got, [[1.75, 0.0, 1.0]])


def test_landmark_mixture_of_no_landmarks() -> None:
    ps = random_particles(4, 3)
    got = landmark_mixture_covs(ps.means, ps.covs, ps.labels, ps.weights(),
                                np.empty(0, np.int64), np.empty((0, 2)))
    assert got.shape == (0, 3)


def test_a_label_queried_twice_gets_each_rows_own_moment() -> None:
    """A map may hold two estimates of one label (duplicates not yet merged): each gets
    the label's mixture about its own mean; a particle holding it twice counts both."""
    rng = np.random.default_rng(2)
    labels = np.array([[5, 5, 8], [5, -1, 8], [8, 5, -1]])
    ps = random_particles(3, 3, seed=9, labels=labels)
    query = np.array([5, 8, 5])
    about = ps.means[0, [0, 2, 1]] + rng.normal(0, 0.1, (3, 2))
    got = landmark_mixture_covs(ps.means, ps.covs, ps.labels, ps.weights(), query, about)
    w = ps.weights()
    for k, lab in enumerate(query):
        rows, cols = np.nonzero(labels == lab)
        acc = sum(w[i] * (ps.covs[i, j] + np.outer(ps.means[i, j] - about[k],
                                                   ps.means[i, j] - about[k]))
                  for i, j in zip(rows, cols, strict=True)) / w[rows].sum()
        np.testing.assert_allclose(got[k], [acc[0, 0], acc[0, 1], acc[1, 1]], atol=1e-9)


def test_reports_carry_the_mixture_covariances_of_the_particles() -> None:
    """A short two-robot run in one process: each report's pose_cov and map_mix_covs are
    the functions of its agent's particles, and go through the codec."""
    from cslam.driver import LocalNetwork
    from tests.factories import scenario_text
    from world.scenario import parse_scenario
    from world.simulation import World

    world = World(parse_scenario(scenario_text(robots=2, steps=12), "s.toml"), "t")
    net = LocalNetwork([world.agent_config(k) for k in world.robot_ids])
    while (ws := world.step()) is not None:
        reports = net.step(ws.sensor)  # decoded from their bytes
    for rep in reports:
        ps = net.agents[rep.sender].ps
        b, w = ps.best(), ps.weights()
        used = ps.labels[b] >= 0
        np.testing.assert_allclose(rep.pose_cov, pose_mixture_cov(ps.poses, w, ps.poses[b]))
        np.testing.assert_allclose(rep.map_mix_covs, landmark_mixture_covs(
            ps.means, ps.covs, ps.labels, w, ps.labels[b, used], ps.means[b, used]))
        assert rep.map_mix_covs.shape == rep.map_covs.shape and len(rep.map_covs) > 5
        assert np.linalg.eigvalsh(rep.pose_cov).min() > 0


def test_a_report_without_them_is_valid_and_wrong_shapes_are_refused() -> None:
    from protocol import ProtocolError, decode, encode
    from tests.factories import report_msg

    rep = report_msg()  # built without the two fields
    assert rep.pose_cov.shape == (0, 3) and rep.map_mix_covs.shape == (0, 3)
    back = decode(encode(rep))
    assert back.pose_cov.shape == (0, 3) and back.map_mix_covs.shape == (0, 3)
    full = report_msg(pose_cov=np.eye(3), map_mix_covs=np.ones((2, 3)))
    np.testing.assert_array_equal(decode(encode(full)).pose_cov, np.eye(3))
    with pytest.raises(ProtocolError, match="pose_cov"):
        report_msg(pose_cov=np.eye(2, 3))
    with pytest.raises(ProtocolError, match="map_mix_covs"):
        report_msg(map_mix_covs=np.ones((1, 3)))
