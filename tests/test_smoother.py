"""The batch smoother (cslam/smoother.py): its Jacobian, its terms, and that it finds
the most probable trajectories and map of a run, for one robot and for a group."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from agents.fastslam import FilterParams
from agents.se2 import compose, inverse
from cslam.metrics import map_metrics, points_to_world
from cslam.smoother import (
    MIN_RANGE_SIGMAS,
    _dead_reckoning,
    group_start,
    initial_guess,
    joint_problem,
    problem,
    residuals,
    smooth,
    solve,
)
from protocol.messages import SensorData
from tests.factories import scenario_text
from world.scenario import parse_scenario
from world.sensors import robot_detections
from world.simulation import World


def _run(steps: int, seed: int = 1, extra: str = ""
         ) -> tuple[World, list[SensorData], np.ndarray]:
    """One robot's data of a small known-association run, and its true poses (T, 3)."""
    sc = parse_scenario(scenario_text(robots=1, steps=steps, seed=seed, method="single",
                                      association="known", extra=extra), "s.toml")
    world = World(sc, "t")
    data, truth = [], []
    while (ws := world.step()) is not None:
        data.append(ws.sensor[1])
        truth.append(ws.truth.poses[0].copy())
    return world, data, np.array(truth)


def _in_own_frame(world: World, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The true poses and landmarks in the robot's frame, and its true start."""
    start = world.info().starts[0]
    local = inverse(start)
    return (np.array([compose(local, x) for x in truth]),
            points_to_world(local, world.info().landmarks), start)


def _two_robots(steps: int, heading_2: float | None = None
                ) -> tuple[World, dict[int, list[SensorData]], dict[int, np.ndarray]]:
    """Both robots' data of a small known-association run (they meet head-on at once,
    detecting each other; robot 2 turned to ``heading_2`` at the start if given), and
    their true poses (T, 3)."""
    text = scenario_text(robots=2, steps=steps, method="single", association="known")
    if heading_2 is not None:
        assert "start = [40.0, 16.0, 3.1416]" in text
        text = text.replace("start = [40.0, 16.0, 3.1416]", f"start = [40.0, 16.0, {heading_2}]")
    sc = parse_scenario(text, "two.toml")
    world = World(sc, "t")
    data: dict[int, list[SensorData]] = {1: [], 2: []}
    truth: dict[int, list[np.ndarray]] = {1: [], 2: []}
    while (ws := world.step()) is not None:
        for i, k in enumerate((1, 2)):
            data[k].append(ws.sensor[k])
            truth[k].append(ws.truth.poses[i].copy())
    return world, data, {k: np.array(v) for k, v in truth.items()}


def _det_sigma(world: World) -> np.ndarray:
    cfg = world.agent_config(1)
    return np.array([cfg.detect_sigma_range, cfg.detect_sigma_bearing,
                     cfg.detect_sigma_heading])


@pytest.mark.parametrize("robots", [1, 2])
def test_jacobian_matches_finite_differences(robots: int) -> None:
    world, data, _ = _two_robots(12)
    params = FilterParams.from_config(world.agent_config(1))
    if robots == 1:
        prob, _ = problem(data[1], params)
    else:
        prob, _ = joint_problem(data, params, _det_sigma(world))
        assert prob.det.shape[0] > 0  # detections take part
    rng = np.random.default_rng(0)
    X = np.cumsum(rng.normal(0.0, 0.5, (prob.poses, 3)), axis=0)
    M = rng.uniform(-20.0, 40.0, (prob.ids.size, 2))
    _, J = residuals(prob, X, M)
    assert J is not None
    v, h = np.concatenate([X.ravel(), M.ravel()]), 1e-6
    cut = X.size
    numeric = np.empty(J.shape)
    for i in range(v.size):
        e = np.zeros(v.size)
        e[i] = h
        hi, _ = residuals(prob, (v + e)[:cut].reshape(-1, 3), (v + e)[cut:].reshape(-1, 2),
                          jacobian=False)
        lo, _ = residuals(prob, (v - e)[:cut].reshape(-1, 3), (v - e)[cut:].reshape(-1, 2),
                          jacobian=False)
        numeric[:, i] = (hi - lo) / (2 * h)
    np.testing.assert_allclose(J.toarray(), numeric, rtol=1e-5, atol=1e-5)


def test_terms_of_a_run() -> None:
    world, data, truth = _run(20)
    prob, pose_of = problem(data, FilterParams.from_config(world.agent_config(1)))
    # The first timestep has no controls: it is the origin, and its observations are
    # made from there; each later timestep has a pose of its own.
    assert data[0].dts.size == 0
    assert pose_of.tolist() == list(range(-1, 19))
    assert prob.prev.tolist() == list(range(-1, 18))
    assert (prob.obs_v[:len(data[0].obs)] == -1).all()
    # Nothing is left out here but observations within MIN_RANGE_SIGMAS of zero.
    seen = np.concatenate([s.obs[:, 0] for s in data])
    assert prob.obs.shape[0] == int((seen >= MIN_RANGE_SIGMAS * 1.0).sum()) > 0
    # The true poses and landmarks fit the terms about as the noise says.
    poses, landmarks, _ = _in_own_frame(world, truth)
    X, M = initial_guess(prob, {1: pose_of}, {1: poses}, landmarks)
    res, _ = residuals(prob, X, M, jacobian=False)
    assert res.size == prob.residual_count(prob.poses)
    assert 0.6 < float(res @ res) / res.size < 1.4


def test_a_landmark_driven_over_is_left_out() -> None:
    world, data, _ = _run(3)
    near = data[1]
    obs = near.obs.copy()
    obs[0, 0] = 0.5 * MIN_RANGE_SIGMAS  # the sensor's range sigma is 1 m
    prob, _ = problem([data[0], replace(near, obs=obs), data[2]],
                      FilterParams.from_config(world.agent_config(1)))
    kept = prob.obs[prob.obs_v == 0]
    assert kept.shape[0] == near.obs.shape[0] - 1
    assert (kept[:, 0] >= MIN_RANGE_SIGMAS).all()


def test_unknown_association_is_refused() -> None:
    sc = parse_scenario(scenario_text(robots=1, steps=3, method="single"), "u.toml")
    world = World(sc, "t")
    data = [ws.sensor[1] for ws in iter(world.step, None)]
    with pytest.raises(ValueError, match="known association"):
        problem(data, FilterParams.from_config(world.agent_config(1)))


def test_recovers_the_truth_with_a_precise_sensor() -> None:
    """Sensor noise 2 cm / 0.1 deg: the smoothed map and trajectory, from dead
    reckoning alone, lie within centimetres of the truth."""
    world, data, truth = _run(120, extra="[sensor]\nsigma_range = 0.02\n"
                                         "sigma_bearing_deg = 0.1")
    prob, pose_of = problem(data, FilterParams.from_config(world.agent_config(1)))
    out = smooth(prob)
    poses, landmarks, _ = _in_own_frame(world, truth)
    assert np.abs(out.landmarks - landmarks[out.ids]).max() < 0.05
    assert np.hypot(*(out.at(pose_of)[:, :2] - poses[:, :2]).T).max() < 0.05
    assert 0.85 < out.cost_per_dof < 1.15


def test_dead_reckoning_and_the_truth_lead_to_the_same_answer() -> None:
    """At the paper's noise, the answer built up from dead reckoning is the one a start
    at the truth finds; it fits the data as the noise says, and its map is within a
    metre of the truth."""
    world, data, truth = _run(150, seed=2)
    prob, pose_of = problem(data, FilterParams.from_config(world.agent_config(1)))
    poses, landmarks, start = _in_own_frame(world, truth)
    built = smooth(prob)
    found = smooth(prob, initial_guess(prob, {1: pose_of}, {1: poses}, landmarks))
    assert built.cost_per_dof == pytest.approx(found.cost_per_dof, rel=1e-6)
    assert np.abs(built.poses - found.poses).max() < 0.01
    assert 0.85 < built.cost_per_dof < 1.15
    err = map_metrics(points_to_world(start, built.landmarks), world.info().landmarks,
                      5.0).mean_error
    assert err < 1.0


def test_solve_leaves_unseen_landmarks_alone() -> None:
    world, data, truth = _run(40)
    prob, pose_of = problem(data, FilterParams.from_config(world.agent_config(1)))
    poses, landmarks, _ = _in_own_frame(world, truth)
    X, M = initial_guess(prob, {1: pose_of}, {1: poses}, landmarks)
    few = 5
    unseen = ~np.isin(np.arange(prob.ids.size), prob.obs_l[prob.obs_v < few])
    assert unseen.any()
    _, M2, _ = solve(prob, X[:few], M)
    np.testing.assert_array_equal(M2[unseen], M[unseen])
    assert not np.array_equal(M2[~unseen], M[~unseen])


def test_the_group_in_the_first_robots_frame() -> None:
    """Two robots that detect each other: one problem in robot 1's frame, robot 2's
    start a free pose; smoothed from the truth it costs less than the truth, the map and
    both trajectories stay close to it, and robot 2's start is found."""
    world, data, truth = _two_robots(80)
    prob, pose_of = joint_problem(data, FilterParams.from_config(world.agent_config(1)),
                                  _det_sigma(world))
    # robot 1 starts at the origin; robot 2 at a free start pose, which its first
    # timestep (without controls) shares, and which has no term of its own
    assert pose_of[1][0] == -1
    start_2 = pose_of[2][0]
    assert prob.prev[start_2 + 1] == start_2 and not prob.odometry_w[start_2].any()
    info = world.info()
    local = inverse(info.starts[0])
    poses = {k: np.array([compose(local, x) for x in truth[k]]) for k in (1, 2)}
    start = initial_guess(prob, pose_of, poses, points_to_world(local, info.landmarks))
    res, _ = residuals(prob, *start, jacobian=False)
    assert prob.residual_count(prob.poses) == res.size - 3  # not robot 2's start's rows
    out = smooth(prob, start)
    assert 0.85 < out.cost_per_dof < 1.15
    err = map_metrics(points_to_world(info.starts[0], out.landmarks), info.landmarks,
                      5.0).mean_error
    assert err < 1.0
    for k in (1, 2):
        assert np.hypot(*(out.at(pose_of[k])[:, :2] - poses[k][:, :2]).T).max() < 1.0
    assert np.hypot(*(out.poses[start_2, :2] - poses[2][0, :2])) < 0.5
    with pytest.raises(ValueError, match="free start pose"):
        smooth(prob)


def test_detections_as_the_world_makes_them() -> None:
    """At the true poses, noise-free detections (range, bearing, relative heading, as
    world.sensors makes them) leave no residual, whatever the robots' headings."""
    world, data, truth = _two_robots(30)
    prob, pose_of = joint_problem(data, FilterParams.from_config(world.agent_config(1)),
                                  _det_sigma(world))
    local = inverse(world.info().starts[0])
    poses = {k: np.array([compose(local, x) for x in truth[k]]) for k in (1, 2)}
    rng = np.random.default_rng(1)
    for k in (1, 2):  # turn the robots, so that no heading relation holds by chance
        poses[k][:, 2] = rng.uniform(-np.pi, np.pi, len(poses[k]))
    X, M = initial_guess(prob, pose_of, poses, points_to_world(local, world.info().landmarks))
    where = {int(v): (k, t) for k in (1, 2) for t, v in enumerate(pose_of[k])}
    exact = np.array([robot_detections(np.array([X[a], X[b]]), 1e9, 2 * np.pi)[1][0, 1]
                      for a, b in zip(prob.det_a, prob.det_b, strict=True)])
    assert prob.det.shape[0] > 5 and all(int(a) in where for a in prob.det_a)
    res, _ = residuals(replace(prob, det=exact), X, M, jacobian=False)
    np.testing.assert_allclose(res[-3 * len(exact):], 0.0, atol=1e-9)
    # and each residual is the measurement's error over its sigma
    moved = exact.copy()
    moved[:, 0] += 0.5
    moved[:, 2] += 0.1
    res, _ = residuals(replace(prob, det=moved), X, M, jacobian=False)
    d = res[-3 * len(exact):].reshape(-1, 3)
    sigma = _det_sigma(world)
    np.testing.assert_allclose(d[:, 0], 0.5 / sigma[0])
    np.testing.assert_allclose(d[:, 1], 0.0, atol=1e-9)
    np.testing.assert_allclose(d[:, 2], 0.1 / sigma[2])


def test_near_detections_are_left_out() -> None:
    world, data, _ = _two_robots(3)
    sigma = _det_sigma(world)
    k, t = next((k, t) for k in (1, 2) for t in range(3) if data[k][t].det.shape[0])
    det = data[k][t].det.copy()
    det[0, 0] = 0.5 * MIN_RANGE_SIGMAS * sigma[0]
    spoiled = {**data, k: [*data[k][:t], replace(data[k][t], det=det), *data[k][t + 1:]]}
    params = FilterParams.from_config(world.agent_config(1))
    full, _ = joint_problem(data, params, sigma)
    kept, _ = joint_problem(spoiled, params, sigma)
    assert kept.det.shape[0] == full.det.shape[0] - 1
    assert (kept.det[:, 0] >= MIN_RANGE_SIGMAS * sigma[0]).all()
    assert problem(data[1], params)[0].det.shape[0] == 0  # a robot alone: none


def test_a_start_pose_no_timestep_has() -> None:
    """Without the first timestep (the one without controls), robot 2's start pose is
    in no timestep: the initial guess puts it where its odometry leads back to, near
    the true start."""
    world, data, truth = _two_robots(20)
    later = {k: v[1:] for k, v in data.items()}
    prob, pose_of = joint_problem(later, FilterParams.from_config(world.agent_config(1)),
                                  _det_sigma(world))
    start_2 = prob.prev[pose_of[2][0]]
    assert start_2 >= 0 and start_2 not in pose_of[2]
    local = inverse(world.info().starts[0])
    poses = {k: np.array([compose(local, x) for x in truth[k][1:]]) for k in (1, 2)}
    X, _ = initial_guess(prob, pose_of, poses,
                         points_to_world(local, world.info().landmarks))
    true_start = compose(local, world.info().starts[1])
    assert np.hypot(*(X[start_2, :2] - true_start[:2])) < 0.3
    assert abs(X[start_2, 2] - true_start[2]) < np.deg2rad(5)


def test_a_run_without_poses() -> None:
    world, data, _ = _run(1)
    prob, pose_of = problem(data, FilterParams.from_config(world.agent_config(1)))
    assert prob.poses == 0 and pose_of.tolist() == [-1]
    out = smooth(prob)
    assert out.landmarks.shape == (prob.ids.size, 2) and np.isfinite(out.landmarks).all()


def test_dead_reckoning_follows_the_odometry() -> None:
    """With nearly noise-free odometry, the poses dead reckoning gives (the start of
    every window) are the true ones."""
    world, data, truth = _run(60, extra="[motion]\nsigma_v = 0.001\nsigma_steer_deg = 0.01")
    prob, pose_of = problem(data, FilterParams.from_config(world.agent_config(1)))
    X = _dead_reckoning(prob, np.zeros((0, 3)), range(prob.poses))
    X = _dead_reckoning(prob, X[:30], range(30, prob.poses))  # resumed half-way
    poses, _, _ = _in_own_frame(world, truth)
    np.testing.assert_allclose(np.vstack([np.zeros((1, 3)), X])[pose_of + 1], poses,
                               atol=0.02)


def test_the_group_starts_without_the_truth() -> None:
    """Each robot smoothed alone, placed in robot 1's frame by its detections: the
    group's answer from there is the one a start at the truth finds; a robot that no
    detection links to the others cannot be placed. (Robot 2 starts turned by 115
    degrees against robot 1, not 180: a transform turned by 180 degrees is its own
    inverse, which would hide one taken the wrong way round.)"""
    world, data, truth = _two_robots(80, heading_2=2.0)
    params = FilterParams.from_config(world.agent_config(1))
    prob, pose_of = joint_problem(data, params, _det_sigma(world))
    alone = {}
    for k in (1, 2):
        single, of = problem(data[k], params)
        alone[k] = (smooth(single), of)
    start = group_start(data, prob, pose_of, alone)
    info = world.info()
    local = inverse(info.starts[0])
    poses = {k: np.array([compose(local, x) for x in truth[k]]) for k in (1, 2)}
    # robot 2's start is placed near its true place in robot 1's frame
    placed = start[0][pose_of[2][0]]
    assert np.hypot(*(placed[:2] - poses[2][0, :2])) < 1.0
    assert abs(placed[2] - poses[2][0, 2]) < np.deg2rad(5)
    built = smooth(prob, start)
    found = smooth(prob, initial_guess(prob, pose_of, poses,
                                       points_to_world(local, info.landmarks)))
    assert built.cost_per_dof == pytest.approx(found.cost_per_dof, rel=1e-6)
    assert np.abs(built.poses - found.poses).max() < 0.01
    unseen = {k: [replace(s, det_ids=s.det_ids[:0], det=s.det[:0],
                          det_has_heading=s.det_has_heading[:0]) for s in v]
              for k, v in data.items()}
    with pytest.raises(ValueError, match="no detection links robot 2"):
        group_start(unseen, prob, pose_of, alone)


def test_the_floor_benchmark_runs(tmp_path: Path) -> None:
    """benchmarks/floor.py on a small two-robot scenario: the table's four rows, and a
    bad option as one line."""
    scenario = tmp_path / "two.toml"
    scenario.write_text(scenario_text(robots=2, steps=60))
    script = Path(__file__).parents[1] / "benchmarks" / "floor.py"
    done = subprocess.run([sys.executable, str(script), "--seeds", "1", "--scenario",
                           str(scenario)], capture_output=True, text=True, timeout=300,
                          check=True)
    rows = [line for line in done.stdout.splitlines()
            if line.startswith(("each robot alone", "the group"))]
    assert len(rows) == 4 and all(len(row.split()) >= 8 for row in rows)
    assert "cost per degree of freedom" in done.stdout
    bad = subprocess.run([sys.executable, str(script), "--seeds", "3-1"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and bad.stderr.strip().splitlines()[-1].endswith(
        "seed range '3-1' runs backwards")
