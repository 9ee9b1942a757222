"""Ground truth: motion, sensing, links and drops, seeds, messages, the paper scenario."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import GroundTruth, SensorData, WorldInfo, decode, encode
from world.motion import (
    Controller,
    Drive,
    Pose,
    Route,
    bicycle_step,
    control_step,
    drive,
    steer_towards,
    wrap,
    wrap_angle,
)
from world.radio import comm_types, cut_mask, link_strengths
from world.scenario import Scenario, ScenarioError, load_scenario, parse_scenario
from world.sensors import add_noise, in_view, landmarks_in_view, polar, robot_detections
from world.simulation import World, WorldStep

PI = math.pi
HALF_PI = 1.5707963267948966
QUIET = ("[sensor]\nsigma_range = 0\nsigma_bearing_deg = 0\n"
         "[detect]\nsigma_range = 0\nsigma_bearing_deg = 0\nsigma_heading_deg = 0\n"
         "[motion]\nsigma_v = 0\nsigma_steer_deg = 0\n")


def robot(rid: int, x: float, y: float, th: float, waypoints: str = "[]",
          loops: int = 0) -> str:
    return (f"\n[[robots]]\nid = {rid}\nstart = [{x}, {y}, {th}]\nwaypoints = {waypoints}\n"
            f"loops = {loops}\n")


def scenario(text: str) -> Scenario:
    return parse_scenario(text, "t.toml")


def run(world: World) -> list[WorldStep]:
    steps = []
    while (step := world.step()) is not None:
        steps.append(step)
    return steps


# --- motion --------------------------------------------------------------------------


def test_bicycle_step_matches_equation_37() -> None:
    # x + v dt cos(G + th), with v dt = 0.075, G + th = 0.5: cos 0.5 = 0.8775825619
    p = bicycle_step(Pose(1.0, 2.0, 0.3), 3.0, 0.2, 0.025, 4.0)
    assert p.x == pytest.approx(1.0 + 0.075 * 0.8775825619, abs=1e-10)
    assert p.y == pytest.approx(2.0 + 0.075 * 0.4794255386, abs=1e-10)  # sin 0.5
    assert p.th == pytest.approx(0.3 + 0.075 * 0.1986693308 / 4.0, abs=1e-10)  # sin 0.2


def test_bicycle_heading_is_wrapped() -> None:
    # th = pi - 0.01 plus 10 sin(0.5) = 4.7943 turns past pi: 7.9259 - 2 pi = 1.6427
    p = bicycle_step(Pose(0.0, 0.0, PI - 0.01), 10.0, 0.5, 1.0, 1.0)
    assert p.th == pytest.approx(PI - 0.01 + 10 * 0.4794255386 - 2 * PI, abs=1e-9)
    assert -PI <= p.th < PI


def test_a_robot_at_rest_stays() -> None:
    assert bicycle_step(Pose(5.0, 6.0, 1.0), 0.0, 0.3, 0.025, 4.0) == Pose(5.0, 6.0, 1.0)


def test_wrap_angle_at_plus_and_minus_pi() -> None:
    below = np.nextafter(-PI, -np.inf)  # mod rounds this one up to 2 pi exactly
    a = np.array([PI, -PI, 3 * PI, -3 * PI, 0.0, 2 * PI, PI - 1e-12, below, 7.0])
    w = wrap_angle(a)
    assert w[:4] == pytest.approx([-PI] * 4)
    assert w[4:6] == pytest.approx([0.0, 0.0])
    assert w[6] == pytest.approx(PI - 1e-12)
    assert w[8] == pytest.approx(7.0 - 2 * PI)
    assert ((w >= -PI) & (w < PI)).all()
    assert wrap(PI) == -PI and wrap(-PI) == -PI and wrap(3 * PI) == pytest.approx(-PI)
    assert -PI <= wrap(below) < PI


def test_scalar_and_array_wrap_agree() -> None:
    a = np.random.default_rng(5).uniform(-50, 50, 1000)
    assert np.allclose([wrap(v) for v in a], wrap_angle(a), atol=1e-12)
    assert wrap_angle(a.reshape(10, 100)).shape == (10, 100)


def test_steering_change_and_angle_are_limited() -> None:
    left = (0.0, 10.0)  # straight to the left of a robot heading along x
    assert steer_towards(Pose(0, 0, 0), left, 0.0, 0.5, 0.1) == pytest.approx(0.1)
    assert steer_towards(Pose(0, 0, 0), left, 0.45, 0.5, 0.1) == pytest.approx(0.5)
    assert steer_towards(Pose(0, 0, 0), (0.0, -10.0), -0.45, 0.5, 0.1) == pytest.approx(-0.5)
    # small corrections are taken whole: the target is 0.05 rad to the left
    ahead = (10 * math.cos(0.05), 10 * math.sin(0.05))
    assert steer_towards(Pose(0, 0, 0), ahead, 0.0, 0.5, 0.1) == pytest.approx(0.05)
    # the wanted change is relative to the current steering angle: wrap(0.05 - 0 - 0.3)
    assert steer_towards(Pose(0, 0, 0), ahead, 0.3, 0.5, 0.1) == pytest.approx(0.2)


def test_driver_visits_waypoints_then_returns_and_stops() -> None:
    start = Pose(10.0, 10.0, 0.0)
    waypoints = ((40.0, 10.0), (40.0, 40.0))
    route = Route.closed(start, waypoints, 2)
    ctl = Controller(3.0, 0.025, 4.0, math.radians(30), math.radians(20) * 0.025)
    state, closest = Drive(start), {p: np.inf for p in route.points}
    steers = [0.0]
    for _ in range(20000):
        state, v, steer = control_step(state, route, ctl)
        steers.append(steer)
        for p in closest:
            closest[p] = min(closest[p], math.dist(p, state.pose[:2]))
        if state.finished(route):
            assert v == 0.0  # it stops on the step it comes home
            break
    assert state.loops_done == 2
    assert all(d < 1.0 + 0.075 for d in closest.values())  # reached, within one step
    assert math.dist(state.pose[:2], start[:2]) < 1.0
    steers_a = np.array(steers)
    assert (np.abs(steers_a) <= ctl.max_steer + 1e-12).all()
    assert (np.abs(np.diff(steers_a)) <= ctl.max_delta + 1e-12).all()
    assert np.abs(steers_a).max() == pytest.approx(ctl.max_steer)  # corners need full lock
    # finished: stopped for good, still reporting its controls
    after, controls = drive(state, route, ctl, 5)
    assert after.pose == state.pose
    assert controls.shape == (5, 2) and (controls[:, 0] == 0).all()


def test_zero_loops_never_move() -> None:
    start = Pose(3.0, 4.0, 1.0)
    state, controls = drive(Drive(start), Route.closed(start, ((50.0, 50.0),), 0),
                            Controller(3.0, 0.025, 4.0, 0.5, 0.01), 8)
    assert state.pose == start and (controls[:, 0] == 0).all()


# --- sensing -------------------------------------------------------------------------


def test_polar_matches_equation_38() -> None:
    z = polar([[10.0, 20.0, HALF_PI]], [[13.0, 24.0], [10.0, 10.0], [10.0, 25.0], [5.0, 20.0]])
    assert z.shape == (1, 4, 2)
    # (3, 4) away: r = 5, phi = atan2(4, 3) - pi/2 = 0.9272952 - 1.5707963
    assert z[0, 0] == pytest.approx([5.0, -0.6435011088])
    assert z[0, 1] == pytest.approx([10.0, -PI])  # straight behind: -pi, not +pi
    assert z[0, 2] == pytest.approx([5.0, 0.0])
    assert z[0, 3] == pytest.approx([5.0, HALF_PI])


def test_in_view_limits() -> None:
    z = np.array([[29.99, 0.0], [30.0, 0.0], [10.0, 0.785], [10.0, -0.785], [10.0, 0.786]])
    assert in_view(z, 30.0, HALF_PI).tolist() == [True, False, True, True, False]
    assert in_view(np.array([[1.0, -PI]]), 30.0, 2 * PI).tolist() == [True]


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 6), st.integers(0, 40), st.floats(1.0, 60.0), st.floats(0.1, 2 * PI),
       st.integers(0, 2**32 - 1))
def test_landmarks_in_view_are_what_polar_and_in_view_give_of_every_pair(
        poses: int, points: int, max_range: float, fov: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0.0, 100.0, (poses, 2))
    p = np.column_stack([xy, rng.uniform(-PI, PI, poses)])
    lm = rng.uniform(-10.0, 110.0, (points, 2))
    z = polar(p, lm)
    seen = in_view(z, max_range, fov)
    got = landmarks_in_view(p, lm, max_range, fov)
    assert len(got) == poses
    for k, (ids, zk) in enumerate(got):
        assert ids.dtype == np.int32 and zk.shape == (ids.size, 2)
        assert ids.tolist() == np.flatnonzero(seen[k]).tolist()
        assert np.array_equal(zk, z[k, ids])  # the same values, to the bit


def test_noise_keeps_ranges_valid() -> None:
    z = np.array([[0.1, 0.5]] * 2000)
    noisy = add_noise(z, [1.0, 0.0], np.random.default_rng(1))
    assert (noisy[:, 0] >= 0).all() and ((noisy[:, 1] >= -PI) & (noisy[:, 1] < PI)).all()
    # a range pushed below zero is the same point seen the other way
    flipped = noisy[:, 1] != 0.5
    assert flipped.any()
    assert noisy[flipped, 1] == pytest.approx(wrap_angle(0.5 + PI))


LANDMARKS = ("[world]\nlandmarks = [[13.0, 24.0], [10.0, 10.0], [10.0, 49.99], [10.0, 50.0],"
             " [40.01, 20.0], [20.0, 29.9], [20.0, 30.1], [60.0, 60.0]]\n")


def test_observations_are_equation_38_without_noise() -> None:
    w = World(scenario('association = "known"\n' + QUIET + LANDMARKS
                       + robot(1, 10.0, 20.0, HALF_PI)), "r")
    data = w.step().sensor[1]
    # seen: up to 29.99 m; not seen: [10, 50] at exactly 30 m, [40.01, 20] at 30.01 m
    assert data.obs_ids.tolist() == [0, 1, 2, 5, 6]
    assert data.obs[0] == pytest.approx([5.0, -0.6435011088])
    assert data.obs[1] == pytest.approx([10.0, -PI])
    assert data.obs[2] == pytest.approx([29.99, 0.0])
    assert data.obs[3] == pytest.approx([math.hypot(10, 9.9), math.atan2(9.9, 10) - HALF_PI])


def test_observation_field_of_view() -> None:
    # fov 90 deg: bearings within 45 deg either side of the heading (+x)
    lm = []
    for deg in (0.0, 44.0, -44.0, 46.0, -46.0, 180.0, 120.0):
        lm.append(f"[{50 + 10 * math.cos(math.radians(deg))}, "
                  f"{50 + 10 * math.sin(math.radians(deg))}]")
    quiet = QUIET.replace("[sensor]\n", "[sensor]\nfov_deg = 90.0\n")
    text = (f'association = "known"\n{quiet}[world]\nlandmarks = [{", ".join(lm)}]\n'
            + robot(1, 50.0, 50.0, 0.0))
    data = World(scenario(text), "r").step().sensor[1]
    assert data.obs_ids.tolist() == [0, 1, 2]
    assert data.obs[:, 1] == pytest.approx(np.radians([0.0, 44.0, -44.0]))


def test_a_sensor_that_misses_measures_that_share_of_what_it_sees() -> None:
    """``detect_prob`` 0.5: about half the landmarks in view are measured at each
    timestep, each by its own draw, never one out of view."""
    text = ('association = "known"\nsteps = 200\n' + QUIET + LANDMARKS
            + robot(1, 10.0, 20.0, HALF_PI, "[[10.0, 40.0], [30.0, 40.0]]", loops=5))
    full_data = [step.sensor[1] for step in run(World(scenario(text), "r"))]
    half_data = [step.sensor[1] for step in run(World(scenario(
        text.replace("[sensor]\n", "[sensor]\ndetect_prob = 0.5\n")), "r"))]
    full = [d.obs_ids.tolist() for d in full_data]
    half = [d.obs_ids.tolist() for d in half_data]
    assert all(set(h) <= set(f) for h, f in zip(half, full, strict=True))
    for h, f in zip(half_data, full_data, strict=True):  # each measures its own landmark
        measured = dict(zip(f.obs_ids.tolist(), f.obs.tolist(), strict=True))
        assert [measured[i] for i in h.obs_ids.tolist()] == h.obs.tolist()
    share = sum(map(len, half)) / sum(map(len, full))
    assert 0.4 < share < 0.6, share
    assert len({tuple(h) for h in half}) > 3  # not the same subset every time


DETECT_SCENE = (robot(1, 50.0, 50.0, 0.0) + robot(2, 60.0, 50.0, 3.0)
                + robot(3, 40.0, 50.0, PI) + robot(4, 50.0, 80.5, 0.0))


def test_detections_need_range_and_field_of_view() -> None:
    step = World(scenario(QUIET + DETECT_SCENE), "r").step()
    # 1 and 2 face each other (2 heads 0.14 rad off the line); 3 is behind 1 and faces
    # away; 2 sees 3 ahead of it; 4 is 30.5 m from 1: out of detection and radio range
    assert step.truth.detects.tolist() == [[False, True, False, False],
                                           [True, False, True, False],
                                           [False, False, False, False],
                                           [False, False, False, False]]
    d1, d2 = step.sensor[1], step.sensor[2]
    assert d1.det_ids.tolist() == [2] and d2.det_ids.tolist() == [1, 3]
    assert d1.det[0] == pytest.approx([10.0, 0.0, 3.0])  # relative heading 3 - 0
    off = PI - 3.0  # 1 and 3 are due west of 2, which heads 3 rad
    assert d2.det == pytest.approx(np.array([[10.0, off, -3.0], [20.0, off, off]]))
    assert d1.det_has_heading.tolist() == [True] and d2.det_has_heading.dtype == bool
    assert step.sensor[3].det_ids.size == 0 and step.sensor[4].det.shape == (0, 3)
    types = comm_types(step.truth.links, step.truth.detects)
    assert types.tolist() == [[0, 1, 3, 0], [1, 0, 2, 0], [3, 2, 0, 0], [0, 0, 0, 0]]


def test_detection_range_limit_and_narrow_field_of_view() -> None:
    text = ("[detect]\nmax_range = 15.0\nfov_deg = 20.0\n" + robot(1, 50.0, 50.0, 0.0)
            + robot(2, 64.0, 51.0, PI) + robot(3, 50.0, 66.0, 0.0) + robot(4, 36.0, 53.0, 0.0))
    detects = World(scenario(text), "r").step().truth.detects
    # 2 is 14 m ahead of 1 (4 deg off axis) and 1 ahead of 2; 3 is 16 m off and to the
    # side; 4 sees 1 12 deg off its axis: outside a 20 deg field
    assert np.flatnonzero(detects[0]).tolist() == [1]
    assert np.flatnonzero(detects[1]).tolist() == [0]
    assert not detects[2].any() and not detects[3].any()


def test_detection_helper_never_sees_itself() -> None:
    detects, meas = robot_detections(np.zeros((3, 3)), 30.0, 2 * PI)  # all in one spot
    assert meas.shape == (3, 3, 3)
    assert detects.tolist() == [[False, True, True], [True, False, True], [True, True, False]]


# --- radio ---------------------------------------------------------------------------


def test_link_strength_falls_with_distance() -> None:
    s = link_strengths(np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 1.0], [0.0, 30.0, 0.0],
                                 [0.0, -29.0, 0.0]]), 30.0)
    assert s[0, 1] == pytest.approx(1 - 10 / 30) and s[1, 0] == s[0, 1]
    assert s[0, 2] == 0.0 and s[2, 3] == 0.0
    assert s[0, 3] == pytest.approx(1 / 30)
    assert s[1, 2] == pytest.approx(max(0.0, 1 - math.hypot(10, 30) / 30))
    assert np.diag(s).tolist() == [0.0] * 4


def test_cut_mask_pairs_and_isolation() -> None:
    cut = cut_mask([1, 2, 5], [(5, 1)])
    assert cut.tolist() == [[False, False, True], [False, False, False], [True, False, False]]
    assert cut_mask([1, 2, 5], [(2,)]).tolist() == [[False, True, False], [True, True, True],
                                                     [False, True, False]]


def test_comm_types() -> None:
    links = np.array([[0, 0.5, 0.2, 0.0], [0.5, 0, 0.1, 0.0], [0.2, 0.1, 0, 0.0],
                      [0.0, 0.0, 0.0, 0]])
    detects = np.array([[0, 1, 0, 1], [1, 0, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0]], dtype=bool)
    t = comm_types(links, detects)
    assert t.dtype == np.int8
    # 0-1 mutual, 0-2 one-way (2 sees 0), 1-2 radio only, 3 has no link though it sees 0
    assert t.tolist() == [[0, 1, 2, 0], [1, 0, 3, 0], [2, 3, 0, 0], [0, 0, 0, 0]]


PARALLEL = (robot(1, 10.0, 50.0, 0.0, "[[95.0, 50.0]]", 1)
            + robot(2, 10.0, 60.0, 0.0, "[[95.0, 60.0]]", 1)
            + robot(3, 10.0, 40.0, 0.0, "[[95.0, 40.0]]", 1))


def _strengths(steps: list[WorldStep], a: int, b: int) -> list[float]:
    return [float(s.truth.links[a, b]) for s in steps]


def test_scheduled_drops() -> None:
    s = scenario("steps = 15\n" + PARALLEL + "[[drops]]\nlink = [1, 2]\nstart = 1.0\nend = 2.0\n"
                 "[[drops]]\nlink = [3]\nstart = 0.4\nend = 0.6\n")
    steps = run(World(s, "r"))
    assert len(steps) == 15
    d12 = _strengths(steps, 0, 1)
    # timesteps are 0.2 s apart: cut at 1.0, 1.2, ..., 1.8 s, back at 2.0 s
    assert [t for t, v in enumerate(d12) if v == 0] == [5, 6, 7, 8, 9]
    assert all(v == pytest.approx(1 - 10 / 30, abs=0.02) for v in d12 if v)
    for a in (0, 1):  # robot 3 isolated at 0.4 s only
        assert [t for t, v in enumerate(_strengths(steps, a, 2)) if v == 0] == [2]
    at = steps[6].sensor
    assert at[1].nbr_ids.tolist() == [3] and at[2].nbr_ids.tolist() == [3]
    assert at[3].nbr_ids.tolist() == [1, 2]
    assert at[3].nbr_strength == pytest.approx(steps[6].truth.links[2, :2])
    assert steps[2].sensor[3].nbr_ids.size == 0


def test_live_drops() -> None:
    w = World(scenario(PARALLEL), "r")
    assert w.step().truth.links[0, 1] > 0
    w.set_drop(1, 2, True)
    step = w.step()
    assert step.truth.links[0, 1] == 0 and step.truth.links[0, 2] > 0
    assert 2 not in step.sensor[1].nbr_ids
    w.set_drop(2, 1, False)  # either order names the link
    assert w.step().truth.links[0, 1] > 0
    w.set_drop(3, None, True)
    step = w.step()
    assert not step.truth.links[2].any() and not step.truth.links[:, 2].any()
    assert step.truth.links[0, 1] > 0 and step.sensor[3].nbr_ids.size == 0
    w.set_drop(3, None, False)
    assert w.step().truth.links[2, :2].all()


def test_live_drops_name_known_robots() -> None:
    w = World(scenario(PARALLEL), "r")
    with pytest.raises(ValueError, match=r"^no robot 9 in scenario 't' \(robots: 1, 2, 3\)$"):
        w.set_drop(1, 9, True)
    with pytest.raises(ValueError, match="no robot 0"):
        w.set_drop(0, None, True)
    with pytest.raises(ValueError, match="two robots"):
        w.set_drop(2, 2, True)


# --- timesteps -----------------------------------------------------------------------


def test_timestep_structure() -> None:
    w = World(scenario("steps = 4\n" + PARALLEL), "run-7")
    steps = run(w)
    assert [s.t for s in steps] == [0, 1, 2, 3]
    assert [s.time for s in steps] == pytest.approx([0.0, 0.2, 0.4, 0.6])
    assert [s.final for s in steps] == [False, False, False, True]
    assert w.step() is None and w.step() is None
    first = steps[0].sensor[1]
    assert first.controls.shape == (0, 2) and first.dts.shape == (0,)
    later = steps[2].sensor[2]
    assert later.controls.shape == (8, 2) and later.dts == pytest.approx([0.025] * 8)
    assert later.t == 2 and later.time == pytest.approx(0.4) and later.run == "run-7"
    assert steps[-1].sensor[3].final and steps[-1].truth.final
    # 3 m/s for 0.6 s along x
    assert steps[-1].truth.poses[:, 0] == pytest.approx([11.8] * 3)


def test_run_ends_when_every_robot_has_finished() -> None:
    text = robot(1, 10.0, 10.0, 0.0, "[[40.0, 10.0]]", 1) + robot(2, 50.0, 50.0, 0.0)
    steps = run(World(scenario(text), "r"))
    last = steps[-1]
    assert last.final and not any(s.final for s in steps[:-1])
    assert 100 < len(steps) < 250  # 30 m out, a U-turn, 30 m back at 0.6 m per timestep
    assert math.dist(last.truth.poses[0, :2], (10.0, 10.0)) < 1.0
    # after the turn-around the robot came home; robot 2 never moved
    assert last.truth.poses[1].tolist() == [50.0, 50.0, 0.0]


def test_finished_robots_stop_but_keep_sensing() -> None:
    text = "steps = 60\n" + robot(1, 10.0, 10.0, 0.0) + robot(2, 20.0, 10.0, 0.0,
                                                              "[[90.0, 10.0]]", 1)
    steps = run(World(scenario(text), "r"))
    assert len(steps) == 60
    assert all(s.truth.poses[0].tolist() == [10.0, 10.0, 0.0] for s in steps)
    assert all(s.sensor[1].obs.shape[0] > 0 for s in steps)
    assert all(s.sensor[1].controls.shape == (8 if s.t else 0, 2) for s in steps)


# --- seeds and noise -----------------------------------------------------------------


def _sensor_arrays(steps: list[WorldStep]) -> list[np.ndarray]:
    return [getattr(d, f.name) for s in steps for d in s.sensor.values()
            for f in dataclasses.fields(d) if isinstance(getattr(d, f.name), np.ndarray)]


def test_same_seed_same_output_different_seed_different_noise() -> None:
    paper = load_scenario("paper").with_overrides(steps=30)
    a = run(World(paper, "r"))
    b = run(World(paper, "r"))
    c = run(World(paper.with_overrides(seed=2), "r"))
    assert all(np.array_equal(x, y) for x, y in zip(_sensor_arrays(a), _sensor_arrays(b),
                                                    strict=True))
    assert all(np.array_equal(x.truth.poses, z.truth.poses) for x, z in zip(a, c, strict=True))
    for k in (1, 2, 3, 4):
        assert not np.array_equal(a[5].sensor[k].controls, c[5].sensor[k].controls)
        assert not np.array_equal(a[5].sensor[k].obs, c[5].sensor[k].obs)


def test_control_noise_has_the_given_spread() -> None:
    # driving straight at a waypoint dead ahead: true controls are exactly (3, 0)
    text = "steps = 101\n" + robot(1, 5.0, 50.0, 0.0, "[[95.0, 50.0]]", 1)
    steps = run(World(scenario(text), "r"))
    controls = np.concatenate([s.sensor[1].controls for s in steps])
    assert controls.shape == (800, 2)
    assert controls[:, 0].mean() == pytest.approx(3.0, abs=0.2)
    assert controls[:, 0].std() == pytest.approx(1.0, abs=0.15)
    assert controls[:, 1].mean() == pytest.approx(0.0, abs=0.035)
    assert controls[:, 1].std() == pytest.approx(math.radians(10.0), rel=0.15)
    assert steps[-1].truth.poses[0, 1] == 50.0  # the truth took no noise


def test_observation_noise_has_the_given_spread() -> None:
    text = ('association = "known"\n[world]\nlandmark_count = 4000\n'
            + robot(1, 50.0, 50.0, 0.3))
    w = World(scenario(text), "r")
    data = w.step().sensor[1]
    truth = polar([[50.0, 50.0, 0.3]], w.info().landmarks[data.obs_ids])[0]
    far = truth[:, 0] > 5.0  # where a reflected negative range is all but impossible
    err = data.obs[far] - truth[far]
    err[:, 1] = wrap_angle(err[:, 1])
    assert far.sum() > 800
    assert err[:, 0].std() == pytest.approx(1.0, rel=0.1)
    assert err[:, 1].std() == pytest.approx(math.radians(10.0), rel=0.1)
    assert np.abs(err.mean(axis=0)).max() < 0.1


def test_detection_noise_has_the_given_spread() -> None:
    xy = np.random.default_rng(3).uniform(40, 60, (40, 2))
    text = "[detect]\nfov_deg = 360\n" + "".join(
        robot(k + 1, float(x), float(y), float(k % 6)) for k, (x, y) in enumerate(xy))
    step = World(scenario(text), "r").step()
    _, meas = robot_detections(step.truth.poses, 30.0, 2 * PI)
    true = np.concatenate([meas[k, step.sensor[k + 1].det_ids - 1] for k in range(40)])
    err = np.concatenate([step.sensor[k + 1].det for k in range(40)]) - true
    err[:, 1:] = wrap_angle(err[:, 1:])
    assert len(err) == 40 * 39
    err = err[true[:, 0] > 3.0]  # where a reflected negative range is all but impossible
    assert err.std(axis=0) == pytest.approx([0.5, math.radians(2), math.radians(5)], rel=0.1)


def test_unknown_association_hides_identity_and_order() -> None:
    base = load_scenario("paper").with_overrides(steps=20)
    known = run(World(base.with_overrides(association="known"), "r"))
    unknown = run(World(base, "r"))
    in_index_order, count = 0, 0
    for k_step, u_step in zip(known, unknown, strict=True):
        for robot_id in (1, 2, 3, 4):
            k, u = k_step.sensor[robot_id], u_step.sensor[robot_id]
            assert (u.obs_ids == -1).all() and len(u.obs_ids) == len(k.obs_ids)
            assert (np.diff(k.obs_ids) > 0).all()
            # the same observations (one noise stream), shuffled
            assert np.array_equal(np.sort(u.obs, axis=0), np.sort(k.obs, axis=0))
            in_index_order += np.array_equal(u.obs, k.obs)
            count += 1
    assert in_index_order <= 0.05 * count


# --- messages ------------------------------------------------------------------------


def test_messages_are_valid_and_survive_the_wire() -> None:
    w = World(load_scenario("paper").with_overrides(steps=3), "wire")
    messages: list[object] = [w.info(), *(w.agent_config(k) for k in w.robot_ids)]
    for step in run(w):
        messages += [step.truth, *step.sensor.values()]
    for msg in messages:
        back = decode(encode(msg))  # type: ignore[arg-type]
        assert type(back) is type(msg)
        for f in dataclasses.fields(msg):  # type: ignore[arg-type]
            x, y = getattr(msg, f.name), getattr(back, f.name)
            assert np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y, f.name
    truth = next(m for m in messages if isinstance(m, GroundTruth))
    assert truth.robot_ids.dtype == np.int32 and truth.detects.dtype == bool


def test_sensor_data_carries_no_ground_truth() -> None:
    steps = run(World(load_scenario("paper").with_overrides(steps=40), "r"))
    fields = {f.name for f in dataclasses.fields(SensorData)}
    assert not fields & {"pose", "poses", "start", "landmarks", "links", "detects"}
    for step in steps[1:]:
        for k, data in step.sensor.items():
            assert data.robot == k and (data.obs_ids == -1).all()
            assert not np.isin(step.truth.poses, data.controls).any()
            assert not np.isin(step.truth.poses, data.obs).any()
            assert not (data.controls[:, 0] == 3.0).any()  # the commanded speed is noisy


def test_world_info() -> None:
    s = load_scenario("paper")
    info = World(s, "r").info()
    assert isinstance(info, WorldInfo)
    assert (info.scenario, info.method, info.iterations, info.seed, info.steps) == (
        "paper", "posterior", 20, 1, 600)
    assert info.robot_ids.tolist() == [1, 2, 3, 4] and info.robot_ids.dtype == np.int32
    assert info.starts == pytest.approx(np.array([r.start for r in s.robots]))
    assert info.landmarks == pytest.approx(np.array(s.world.landmarks))
    assert parse_scenario(info.scenario_toml, "back.toml") == s
    assert info.match_gate == 5.0


def test_robots_are_ordered_by_id() -> None:
    w = World(scenario(robot(7, 10.0, 10.0, 0.0) + robot(2, 20.0, 10.0, 0.0)), "r")
    assert w.robot_ids == [2, 7]
    step = w.step()
    assert step.truth.robot_ids.tolist() == [2, 7]
    assert step.truth.poses[:, 0].tolist() == [20.0, 10.0]
    assert step.sensor[7].nbr_ids.tolist() == [2]


def test_agent_config() -> None:
    text = ('seed = 11\nassociation = "known"\n[filter]\nparticles = 40\nresample_ess = 0.3\n'
            'resampler = "stratified"\ngate_known = 4\ngate_new = 16\n'
            '[consensus]\nmethod = "weight"\niterations = 7\ntolerance = 0.01\nmap_gate = 6\n'
            "[sensor]\nfov_deg = 180\n" + robot(3, 10.0, 10.0, 0.0))
    c = World(scenario(text), "cfg").agent_config(3)
    assert (c.run, c.sender, c.robot, c.seed) == ("cfg", 0, 3, 11)
    assert (c.method, c.iterations, c.tolerance) == ("weight", 7, 0.01)
    assert (c.particles, c.resample_ess, c.resampler) == (40, 0.3, "stratified")
    assert (c.gate_known, c.gate_new, c.map_gate) == (4.0, 16.0, 6.0)
    assert (c.association, c.motion_model, c.wheelbase, c.sigma_v) == (
        "known", "bicycle", 4.0, 1.0)
    assert c.sigma_turn == pytest.approx(math.radians(10))
    assert (c.sensor_range, c.sensor_fov) == (30.0, pytest.approx(PI))
    assert (c.sigma_range, c.sigma_bearing) == (1.0, pytest.approx(math.radians(10)))
    assert c.detect_sigma_range == 0.5
    assert c.detect_sigma_bearing == pytest.approx(math.radians(2))
    assert c.detect_sigma_heading == pytest.approx(math.radians(5))
    with pytest.raises(ValueError, match="no robot 4"):
        World(scenario(text), "cfg").agent_config(4)


def test_agent_config_needs_observation_noise() -> None:
    w = World(scenario(QUIET + robot(1, 10.0, 10.0, 0.0)), "r")
    with pytest.raises(ScenarioError, match=r"^t: \[sensor\] sigma_range: the agents' filter "
                                            r"needs a noise > 0, got 0$"):
        w.agent_config(1)


def test_the_simulator_drives_bicycles_only() -> None:
    with pytest.raises(ScenarioError, match=r"^t: \[motion\] model: the simulator drives"):
        World(scenario('[motion]\nmodel = "unicycle"\n' + robot(1, 10.0, 10.0, 0.0)), "r")


def test_world_imports_no_network_ui_or_agents() -> None:
    code = ("import sys, world, world.simulation; print(sorted({m.split('.')[0] for m in "
            "sys.modules} & {'zenoh', 'rich', 'matplotlib', 'agents', 'cslam'}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "[]"


# --- the paper scenario --------------------------------------------------------------


@pytest.fixture(scope="module")
def paper_run() -> tuple[Scenario, list[WorldStep]]:
    # the ground truth is noise-free whatever the noise settings; known association
    # makes the observed landmark ids visible
    s = load_scenario("paper")
    return s, run(World(s.with_overrides(association="known"), "paper"))


def test_paper_robots_meet_with_all_three_types(
        paper_run: tuple[Scenario, list[WorldStep]]) -> None:
    _, steps = paper_run
    types = np.array([comm_types(s.truth.links, s.truth.detects) for s in steps])
    iu = np.triu_indices(4, 1)
    pairs = types[:, iu[0], iu[1]]  # (T, 6)
    for kind in (1, 2, 3):
        assert (pairs == kind).any(axis=1).sum() >= 100, kind
    linked = pairs > 0
    assert 0 < np.argmax(linked.any(axis=1)) <= 100  # apart at first, then an early meeting
    # every robot is seen by, or sees, another (a frame can be merged) within 100 steps
    detected = (pairs == 1) | (pairs == 2)
    for k in range(4):
        mine = detected[:, (iu[0] == k) | (iu[1] == k)].any(axis=1)
        assert np.argmax(mine) <= 100, k
    # every pair meets, most of them more than once: count the separate meetings
    starts = linked & ~np.vstack([np.zeros((1, 6), bool), linked[:-1]])
    assert (starts.sum(axis=0) >= 2).all()
    assert starts.sum() >= 12


def test_paper_no_robot_sees_every_landmark_but_all_do_together(
        paper_run: tuple[Scenario, list[WorldStep]]) -> None:
    _, steps = paper_run
    seen = {k: set() for k in (1, 2, 3, 4)}
    for step in steps:
        for k, data in step.sensor.items():
            seen[k].update(data.obs_ids.tolist())
    assert all(len(ids) < 100 for ids in seen.values())
    assert max(len(ids) for ids in seen.values()) <= 80
    assert set().union(*seen.values()) == set(range(100))


def test_paper_robots_finish_their_loops_in_time(
        paper_run: tuple[Scenario, list[WorldStep]]) -> None:
    s, steps = paper_run
    last = steps[-1]
    assert last.final and 400 <= last.t < s.steps - 1  # ended because all were home
    starts = np.array([r.start for r in sorted(s.robots, key=lambda r: r.id)])
    assert np.hypot(*(last.truth.poses[:, :2] - starts[:, :2]).T).max() < 1.0
