"""FastSLAM 1.0 building blocks against hand-computed values and naive loops."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.fastslam import (
    FilterParams,
    associate_unknown,
    ekf_update,
    init_landmarks,
    observation_model,
    observe,
    predict,
    predict_moments,
    resample_if_needed,
    slam_step,
    update_map,
)
from agents.linalg import inv2
from agents.particles import ParticleSet, find_slots, mint_labels
from agents.resampling import effective_sample_size, resample, uniforms
from cslam.metrics import map_metrics, points_to_world
from protocol.messages import SensorData
from tests.factories import agent_config, random_particles, scenario_text
from world.scenario import parse_scenario
from world.simulation import World


def params(**overrides: object) -> FilterParams:
    return FilterParams.from_config(agent_config(**overrides))


def test_bicycle_prediction_by_hand() -> None:
    p = params(sigma_v=0.0, sigma_turn=0.0)
    pose = np.array([[1.0, 2.0, 0.5]])
    v, g, dt = 3.0, 0.2, 0.025
    out = predict(pose, np.array([dt, dt]), np.array([[v, g], [v, g]]), p,
                  np.random.default_rng(0))
    x, y, th = 1.0, 2.0, 0.5
    for _ in range(2):  # (37)
        x, y, th = (x + v * dt * np.cos(g + th), y + v * dt * np.sin(g + th),
                    th + v * dt * np.sin(g) / 4.0)
    np.testing.assert_allclose(out[0], [x, y, th], atol=1e-12)


def test_unicycle_prediction_by_hand() -> None:
    p = params(sigma_v=0.0, sigma_turn=0.0, motion_model="unicycle")
    out = predict(np.zeros((1, 3)), np.array([0.5, 0.5]), np.array([[2.0, 1.0], [2.0, 1.0]]),
                  p, np.random.default_rng(0))
    np.testing.assert_allclose(out[0], [1 + np.cos(0.5), np.sin(0.5), 1.0], atol=1e-12)


def test_prediction_noise_has_the_configured_spread() -> None:
    p = params(sigma_v=1.0, sigma_turn=0.0)
    out = predict(np.zeros((20000, 3)), np.array([0.1]), np.array([[3.0, 0.0]]), p,
                  np.random.default_rng(1))
    assert out[:, 0].mean() == pytest.approx(0.3, abs=0.01)
    assert out[:, 0].std() == pytest.approx(0.1, rel=0.05)
    assert predict(out, np.zeros(0), np.zeros((0, 2)), p, np.random.default_rng(1)) is out


def test_observation_model_by_hand_and_jacobian_numerically() -> None:
    R = np.diag([1.0, 0.01])
    pose = np.array([1.0, 1.0, np.pi / 2])
    m = np.array([4.0, 5.0])
    zhat, H, S = observation_model(pose, m, np.eye(2) * 0.5, R)
    np.testing.assert_allclose(zhat, [5.0, np.arctan2(4, 3) - np.pi / 2])
    eps = 1e-6
    for k in range(2):
        dm = np.zeros(2)
        dm[k] = eps
        zp, _, _ = observation_model(pose, m + dm, np.eye(2), R)
        zm, _, _ = observation_model(pose, m - dm, np.eye(2), R)
        np.testing.assert_allclose((zp - zm) / (2 * eps), H[:, k], atol=1e-6)
    np.testing.assert_allclose(S, H @ (0.5 * np.eye(2)) @ H.T + R, atol=1e-12)


def test_bearing_wraps_at_pi() -> None:
    R = np.eye(2)
    zhat, _, _ = observation_model(np.array([0.0, 0.0, np.pi - 0.1]),
                                   np.array([-10.0, -1.0]), np.eye(2), R)
    assert -np.pi <= zhat[1] < np.pi
    assert zhat[1] == pytest.approx(np.arctan2(-1, -10) - np.pi + 0.1 + 2 * np.pi)


def test_init_landmarks_inverts_the_observation_model() -> None:
    rng = np.random.default_rng(2)
    poses = rng.normal(0, 5, (10, 3))
    z = np.column_stack([rng.uniform(1, 30, 10), rng.uniform(-3, 3, 10)])
    R = np.diag([1.0, 0.03])
    means, covs = init_landmarks(poses, z, R)
    zhat, H, _ = observation_model(poses, means, covs, R)
    np.testing.assert_allclose(zhat, z, atol=1e-9)
    # Sigma = G R G^T with G = H^-1.
    Hinv, _ = inv2(H)
    np.testing.assert_allclose(covs, Hinv @ R @ np.swapaxes(Hinv, -1, -2), atol=1e-9)


def test_ekf_update_is_consistent_and_shrinks_covariance() -> None:
    rng = np.random.default_rng(3)
    R = np.diag([1.0, np.deg2rad(10) ** 2])
    poses = np.zeros((50, 3))
    means = rng.uniform(5, 20, (50, 2))
    covs = np.tile(np.diag([4.0, 9.0]), (50, 1, 1))
    zhat, _, S = observation_model(poses, means, covs, R)
    new_m, new_c, ll = ekf_update(poses, means, covs, zhat, R)
    np.testing.assert_allclose(new_m, means, atol=1e-12)  # zero innovation
    assert (np.linalg.eigvalsh(covs - new_c) > -1e-12).all()
    assert (np.linalg.eigvalsh(new_c) > 0).all()
    np.testing.assert_allclose(new_c, np.swapaxes(new_c, -1, -2))
    np.testing.assert_allclose(ll, -0.5 * np.log(np.linalg.det(2 * np.pi * S)))


def test_systematic_and_stratified_resampling() -> None:
    rng = np.random.default_rng(4)
    heavy = np.zeros(20)
    heavy[10] = 1.0
    for resampler in ("systematic", "stratified"):
        assert (resample(resampler, heavy, rng) == 10).all()
    w = rng.dirichlet(np.ones(20))
    counts = np.bincount(resample("systematic", w, rng), minlength=20)
    # Systematic resampling keeps each count within one of N w.
    assert (np.abs(counts - 20 * w) < 1 + 1e-9).all()
    assert effective_sample_size(np.full(20, 0.05)) == pytest.approx(20)
    assert effective_sample_size(heavy) == pytest.approx(1)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 300), st.floats(0.01, 30.0), st.integers(0, 2**32),
       st.sampled_from(["systematic", "stratified"]))
def test_the_compiled_resampling_draws_the_numpy_reference_indices(
        n: int, spread: float, seed: int, resampler: str) -> None:
    """The kernel against ``resample`` on the same draws and weights, for weights from
    even to one particle holding nearly all."""
    from agents import kernels

    if not kernels.AVAILABLE:
        pytest.skip("numba is not installed")
    rng = np.random.default_rng(seed)
    log_w = rng.normal(0.0, spread, n)
    log_w -= np.log(np.sum(np.exp(log_w - log_w.max()))) + log_w.max()
    w = np.exp(log_w)
    expected = resample(resampler, w, np.random.default_rng(seed))
    u = uniforms(resampler, n, np.random.default_rng(seed))
    np.testing.assert_array_equal(kernels.slam().resample(w, u), expected)


def test_resampling_happens_only_below_the_ess_threshold() -> None:
    p = params(resample_ess=0.5)
    ps = random_particles(10, 2)
    ps.log_w = np.full(10, -np.log(10))
    assert not resample_if_needed(ps, p, np.random.default_rng(0))
    ps.log_w = np.log(np.r_[0.91, np.full(9, 0.01)])
    assert resample_if_needed(ps, p, np.random.default_rng(0))
    np.testing.assert_allclose(ps.weights(), 0.1)


def test_insert_fills_free_slots_and_grows() -> None:
    ps = ParticleSet.empty(3, capacity=2)
    rows = np.array([0, 0, 0, 2])
    ps.insert(rows, np.arange(8.0).reshape(4, 2), np.tile(np.eye(2), (4, 1, 1)),
              np.array([5, 6, 7, 8]))
    assert ps.capacity >= 3
    np.testing.assert_array_equal(ps.labels[0, :3], [5, 6, 7])
    assert ps.labels[2, 0] == 8 and (ps.labels[1] == -1).all()
    np.testing.assert_array_equal(ps.n_used, [3, 0, 1])
    ps.delete(ps.labels == 6)
    np.testing.assert_array_equal(ps.labels[0, :2], [5, 7])
    np.testing.assert_array_equal(ps.means[0, 1], [4.0, 5.0])
    assert ps.width == 2


def test_find_slots() -> None:
    labels = np.array([[3, 1, -1], [1, 7, 3]])
    np.testing.assert_array_equal(find_slots(labels, np.array([1, 3, 9])),
                                  [[1, 0, -1], [0, 2, -1]])


def test_minted_labels_are_distinct_from_known_ids() -> None:
    labels = mint_labels(2, 5, np.arange(3))
    assert (labels > 2**32).all() and np.unique(labels).size == 3
    assert mint_labels(3, 5, np.arange(1))[0] != labels[0]


def _naive_observe_known(ps: ParticleSet, obs: np.ndarray, ids: np.ndarray,
                         p: FilterParams) -> ParticleSet:
    out = ps.copy()
    for i in range(ps.n):
        for z, lid in zip(obs, ids, strict=True):
            slot = np.nonzero(out.labels[i] == lid)[0]
            if slot.size == 0:
                m, c = init_landmarks(out.poses[i:i + 1], z[None], p.R)
                out.insert(np.array([i]), m, c, np.array([lid]))
                continue
            s = slot[0]
            m, c, ll = ekf_update(out.poses[i:i + 1], out.means[i, s][None],
                                  out.covs[i, s][None], z[None], p.R)
            out.means[i, s], out.covs[i, s] = m[0], c[0]
            out.log_w[i] += ll[0]
    out.normalise()
    return out


def test_vectorised_known_observation_matches_a_per_particle_loop() -> None:
    p = params(association="known")
    rng = np.random.default_rng(6)
    ps = random_particles(6, 4)
    obs = np.column_stack([rng.uniform(2, 20, 5), rng.uniform(-2, 2, 5)])
    ids = np.array([2, 0, 9, 3, 11], np.int32)
    expect = _naive_observe_known(ps, obs, ids, p)
    observe(ps, obs, ids, p, robot=1, t=1)
    np.testing.assert_allclose(ps.log_w, expect.log_w)
    for name in ("poses", "means", "covs", "labels"):
        np.testing.assert_allclose(getattr(ps, name)[:, :6], getattr(expect, name)[:, :6],
                                   err_msg=name)


def test_unknown_association_by_maximum_likelihood_with_gates() -> None:
    p = params(sigma_range=0.2, sigma_bearing=np.deg2rad(1))
    ps = ParticleSet.empty(2, capacity=4)
    ps.insert(np.array([0, 0, 1, 1]), np.array([[10.0, 0], [0, 10], [10, 0], [0, 10]]),
              np.tile(np.eye(2) * 0.01, (4, 1, 1)), np.array([100, 101, 100, 101]))
    ps.poses[1] = [0.0, 0.0, np.pi / 2]  # particle 1 looks the other way
    obs = np.array([[10.0, 0.0],  # landmark at (10, 0) for particle 0
                    [10.05, 0.0],  # same place again: at most one may take it
                    [10.0, np.pi / 4],  # nothing there: new
                    [10.0, 0.06]])  # between the gates of (10, 0): ambiguous
    a = associate_unknown(ps, obs, p)
    assert a.slot[0, 0] == 0 and a.slot[0, 1] == -1 and not a.new[0, 1]
    assert a.new[0, 2] and a.slot[0, 2] == -1
    assert a.slot[0, 3] == -1 and not a.new[0, 3]
    # Particle 1 (heading pi/2) sees (0, 10) at bearing 0.
    assert a.slot[1, 0] == 1


def _landmarks(means: list[list[float]], compiled: bool) -> tuple[ParticleSet, FilterParams]:
    """One particle at the origin holding well-known landmarks at ``means``, and
    precise-sensor parameters for the numpy (``compiled`` False) or the compiled
    association."""
    from agents import kernels

    if compiled and not kernels.AVAILABLE:
        pytest.skip("numba is not installed")
    m = len(means)
    ps = ParticleSet.empty(1, capacity=m)
    ps.insert(np.zeros(m, np.int64), np.array(means), np.tile(np.eye(2) * 0.01, (m, 1, 1)),
              100 + np.arange(m))
    return ps, replace(params(sigma_range=0.2, sigma_bearing=np.deg2rad(1)),
                       kernels=compiled)


@pytest.mark.parametrize("compiled", [False, True])
def test_an_observation_that_loses_its_landmark_takes_its_next_best(compiled: bool) -> None:
    """One landmark is seen once a scan: of two observations that both gate to landmark
    A, the likelier takes A and the other its second choice B (not nothing), whichever
    order they come in."""
    ps, p = _landmarks([[10.0, 0.0], [10.0, 1.0]], compiled)
    at_a = [10.0, 0.0]
    nearer_a = [10.02, 0.045]  # within the gates of both, likelier A than B
    for obs, taken in (([at_a, nearer_a], [0, 1]), ([nearer_a, at_a], [1, 0])):
        a = associate_unknown(ps, np.array(obs), p)
        assert a.slot[0].tolist() == taken and not a.new.any()


@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize("count", [2, 12])
def test_tied_observations_take_landmarks_in_order(compiled: bool, count: int) -> None:
    """``count`` + 1 identical observations of ``count`` identical landmarks: the first
    takes the first landmark, the second the second, and so on; the last none (and is
    not new). At 12 the tied pairs are too many for a sort that is not stable to keep
    their order by chance."""
    ps, p = _landmarks([[10.0, 0.0]] * count, compiled)
    a = associate_unknown(ps, np.tile([10.0, 0.0], (count + 1, 1)), p)
    assert a.slot[0].tolist() == [*range(count), -1] and not a.new.any()


def test_unknown_observation_creates_shared_labels_and_prunes_unseen() -> None:
    p = params(sigma_range=0.2, sigma_bearing=np.deg2rad(1))
    ps = ParticleSet.empty(3)
    obs = np.array([[10.0, 0.0], [5.0, 1.0]])
    observe(ps, obs, np.full(2, -1, np.int32), p, robot=2, t=7)
    # Every particle made the same two landmarks, with the same minted labels.
    assert (ps.labels[:, :2] == mint_labels(2, 7, np.arange(2))).all()
    # Seen again: updated, not duplicated.
    observe(ps, obs, np.full(2, -1, np.int32), p, robot=2, t=8)
    assert (ps.n_used == 2).all()
    # Not seen although in view: counted down and removed.
    for t in range(9, 13):
        observe(ps, obs[:1], np.full(1, -1, np.int32), p, robot=2, t=t)
    assert (ps.n_used == 1).all()
    assert (ps.labels[:, 0] == mint_labels(2, 7, np.array([0]))).all()


@pytest.mark.parametrize(("detect_prob", "weight"), [(1.0, 1), (0.5, 2), (0.2, 8)])
def test_a_landmark_seen_twice_outlives_twice_as_many_misses_as_a_sighting_weighs(
        detect_prob: float, weight: int) -> None:
    """With a sensor that measures a landmark in view at ``detect_prob`` of the
    timesteps, a sighting is worth 2 (1 - p) / p misses (at least 1): a landmark made
    and seen again is kept through twice that many misses in view, deleted at the next."""
    p = params(sigma_range=0.2, sigma_bearing=np.deg2rad(1), detect_prob=detect_prob)
    assert p.sighting_weight == weight
    ps = ParticleSet.empty(3)
    obs = np.array([[10.0, 0.0], [5.0, 1.0]])
    for t in range(2):
        observe(ps, obs, np.full(2, -1, np.int32), p, robot=2, t=t)
    for t in range(2, 2 * weight + 2):  # the second is in view but not measured
        observe(ps, obs[:1], np.full(1, -1, np.int32), p, robot=2, t=t)
        assert (ps.n_used == 2).all(), t
    observe(ps, obs[:1], np.full(1, -1, np.int32), p, robot=2, t=2 * weight + 2)
    assert (ps.n_used == 1).all()


@pytest.mark.parametrize("model", ["bicycle", "unicycle"])
def test_predicted_moments_match_sampled_motion(model: str) -> None:
    p = params(motion_model=model)
    dts, ctr = np.full(8, 0.025), np.tile([3.0, 0.2], (8, 1))
    x0 = np.tile([1.0, 2.0, 0.7], (100_000, 1))
    drawn = predict(x0, dts, ctr, p, np.random.default_rng(0))
    mean, cov = predict_moments(x0[:1], dts, ctr, p)
    noise_free = predict(x0[:1], dts, ctr, params(motion_model=model, sigma_v=0.0,
                                                  sigma_turn=0.0), np.random.default_rng(0))
    np.testing.assert_allclose(mean, noise_free, atol=1e-12)
    np.testing.assert_allclose(np.cov(drawn.T), cov[0], rtol=0.12, atol=2e-5)


def _slam_errors(proposal: str, seed: int) -> float:
    """Final map error of one robot on a low-noise scenario (sensor far better than the
    odometry), run with the given proposal."""
    extra = "[sensor]\nsigma_range = 0.02\nsigma_bearing_deg = 0.1"
    sc = parse_scenario(scenario_text(robots=1, steps=250, seed=seed, method="single",
                                      association="known", extra=extra), "low.toml")
    world = World(sc, "t")
    cfg = world.agent_config(1)
    p = replace(FilterParams.from_config(cfg), proposal=proposal)
    ps, rng = ParticleSet.empty(cfg.particles), np.random.default_rng(seed)
    while (ws := world.step()) is not None:
        m = ws.sensor[1]
        slam_step(ps, m.dts, m.controls, m.obs, m.obs_ids, p, rng, 1, m.t)
    b = ps.best()
    used = ps.labels[b] >= 0
    start = world.info().starts[0]
    return map_metrics(points_to_world(start, ps.means[b, used]), world.info().landmarks,
                       5.0).mean_error


def test_fastslam2_beats_fastslam1_where_the_sensor_outclasses_the_odometry() -> None:
    """With a sensor far more precise than the motion model, FastSLAM 1.0 samples poses
    the observations then almost all reject (its particles degenerate); FastSLAM 2.0
    draws them from the observation-refined proposal."""
    one = np.mean([_slam_errors("fastslam1", s) for s in (1, 2, 3)])
    two = np.mean([_slam_errors("fastslam2", s) for s in (1, 2, 3)])
    assert two < 0.05 and two < 0.5 * one


@pytest.mark.parametrize(("model", "capacity"), [("bicycle", 32), ("unicycle", 32),
                                                 ("bicycle", 3)])
def test_compiled_kernels_give_the_numpy_reference_results(model: str, capacity: int
                                                           ) -> None:
    """The compiled known-association timestep (numba) against the numpy functions over a
    run with new landmarks and resampling: the same up to rounding. With 3 slots to
    begin with, new landmarks outgrow the set, some in a timestep that has room for
    others."""
    from agents import kernels

    if not kernels.AVAILABLE:
        pytest.skip("numba is not installed")
    sc = parse_scenario(scenario_text(robots=1, steps=60, method="single",
                                      association="known"), "k.toml")
    world = World(sc, "t")
    cfg = replace(world.agent_config(1), motion_model=model, particles=40)
    compiled = FilterParams.from_config(cfg)
    assert compiled.kernels
    numpy_only = replace(compiled, kernels=False)
    a, b = ParticleSet.empty(40, capacity), ParticleSet.empty(40, capacity)
    ra, rb = np.random.default_rng(3), np.random.default_rng(3)
    while (ws := world.step()) is not None:
        m = ws.sensor[1]
        stats = slam_step(a, m.dts, m.controls, m.obs, m.obs_ids, compiled, ra, 1, m.t)
        assert stats == slam_step(b, m.dts, m.controls, m.obs, m.obs_ids, numpy_only, rb,
                                  1, m.t)
        np.testing.assert_array_equal(a.labels, b.labels)
        np.testing.assert_array_equal(a.counts, b.counts)
        # Rounding differs (a loop against cumulative sums), nothing else.
        np.testing.assert_allclose(a.log_w, b.log_w, atol=1e-6)
        np.testing.assert_allclose(a.poses, b.poses, atol=1e-6)
        np.testing.assert_allclose(a.means, b.means, atol=1e-6)
        np.testing.assert_allclose(a.covs, b.covs, atol=1e-6)


def test_the_compiled_atan2_agrees_with_the_c_library_to_a_few_ulp() -> None:
    """The known-association update's own atan2 (vectorisable, where the C library's
    is a call per element), over every octant and scale and at the axes."""
    import math

    from agents import kernels

    if not kernels.AVAILABLE:
        pytest.skip("numba is not installed")
    atan2 = kernels.slam()._atan2
    rng = np.random.default_rng(5)
    points = [(float(y), float(x)) for scale in (1e-9, 1.0, 1e4)
              for y, x in rng.normal(0, scale, (3000, 2))]
    points += [(0.0, 0.0), (0.0, 2.0), (0.0, -2.0), (3.0, 0.0), (-3.0, 0.0), (1.0, 1.0),
               (-1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (1e-300, 1.0), (1.0, 1e-300)]
    points += [(math.sin(a), math.cos(a)) for a in np.linspace(-math.pi, math.pi, 1001)]
    for y, x in points:
        want = math.atan2(y, x)
        assert abs(atan2(y, x) - want) <= 4 * np.spacing(abs(want)) + 1e-300, (y, x)


def test_the_compiled_sine_and_cosine_agree_with_the_c_library() -> None:
    """The prediction's own sine and cosine (vectorisable), over the headings a
    prediction meets, every quadrant's edges included."""
    import math

    from agents import kernels

    if not kernels.AVAILABLE:
        pytest.skip("numba is not installed")
    sin_cos = kernels.slam()._sin_cos
    angles = list(np.random.default_rng(6).uniform(-10.0, 10.0, 20000))
    angles += [k * math.pi / 4 + d for k in range(-12, 13) for d in (0.0, 1e-12, -1e-12)]
    for a in angles:
        s, c = sin_cos(a)
        assert abs(s - math.sin(a)) <= 5e-16 and abs(c - math.cos(a)) <= 5e-16, a


def test_an_id_seen_twice_in_a_timestep_makes_two_landmarks_as_in_numpy() -> None:
    """The compiled known-association update creates both landmarks of a repeated id
    (it must not update the first with the second), as the numpy reference does."""
    from agents import kernels

    if not kernels.AVAILABLE:
        pytest.skip("numba is not installed")
    compiled = FilterParams.from_config(agent_config(association="known"))
    numpy_only = replace(compiled, kernels=False)
    obs, ids = np.array([[4.0, 0.2], [4.5, 0.1], [3.0, -0.4]]), np.array([7, 7, 2], np.int32)
    sets = []
    for p in (compiled, numpy_only):
        ps = ParticleSet.empty(5)
        slam_step(ps, np.zeros(0), np.zeros((0, 2)), obs, ids, p, np.random.default_rng(1),
                  1, 0)
        sets.append(ps)
    a, b = sets
    np.testing.assert_array_equal(a.labels[:, :4], [[7, 7, 2, -1]] * 5)
    np.testing.assert_array_equal(a.labels, b.labels)
    np.testing.assert_allclose(a.means, b.means, atol=1e-12)
    np.testing.assert_allclose(a.covs, b.covs, atol=1e-12)


def _unknown_association_run(extra: str = "") -> tuple[World, FilterParams, FilterParams]:
    """One robot's world with unknown association (80 timesteps), and its filter's
    parameters with the compiled kernels and with numpy alone (30 particles)."""
    from agents import kernels

    if not kernels.AVAILABLE:
        pytest.skip("numba is not installed")
    sc = parse_scenario(scenario_text(robots=1, steps=80, method="single",
                                      association="unknown", extra=extra), "u.toml")
    world = World(sc, "t")
    compiled = FilterParams.from_config(replace(world.agent_config(1), particles=30))
    assert compiled.kernels and not compiled.known
    return world, compiled, replace(compiled, kernels=False)


def _advanced_with_numpy(world: World, numpy_only: FilterParams
                         ) -> Iterator[tuple[ParticleSet, SensorData]]:
    """Robot 1's sensor data of each timestep, with 30 particles predicted to it by
    numpy; what the caller leaves in them is resampled before the next."""
    ps, rng = ParticleSet.empty(30), np.random.default_rng(5)
    while (ws := world.step()) is not None:
        m = ws.sensor[1]
        ps.poses = predict(ps.poses, m.dts, m.controls, numpy_only, rng)
        yield ps, m
        resample_if_needed(ps, numpy_only, rng)


@pytest.mark.parametrize(("gate_known", "gate_new"), [(None, None), (None, 60.0), (30.0, None)])
def test_compiled_unknown_gating_gives_the_numpy_reference_association(
        gate_known: float | None, gate_new: float | None) -> None:
    """The compiled gating of unknown association against the numpy one, at every
    timestep of a run (advanced with numpy): the same slots, new landmarks and
    near-candidates (a wide ``gate_new`` puts many candidates between the gates; a
    ``gate_known`` wider than ``gate_new`` leaves none there, and the kernel's skip of
    pairs beyond the gates must then go by the wider)."""
    world, compiled, numpy_only = _unknown_association_run()
    if gate_new is not None:
        compiled = replace(compiled, gate_new=gate_new)
    if gate_known is not None:
        compiled = replace(compiled, gate_known=gate_known)
    numpy_only = replace(compiled, kernels=False)
    associated = near = 0
    for ps, m in _advanced_with_numpy(world, numpy_only):
        a = associate_unknown(ps, m.obs, compiled)
        b = associate_unknown(ps, m.obs, numpy_only)
        np.testing.assert_array_equal(a.slot, b.slot)
        np.testing.assert_array_equal(a.new, b.new)
        np.testing.assert_array_equal(a.cols, b.cols)
        np.testing.assert_array_equal(a.near, b.near)
        associated += int((a.slot >= 0).sum())
        near += int(a.near.sum())
        update_map(ps, b, m.obs, m.obs_ids, numpy_only, 1, m.t, weigh=True)
    assert associated > 100
    if gate_new is not None:
        assert near > 0  # candidates near an observation that no landmark took


@pytest.mark.parametrize(("detect_prob", "weigh"), [(0.3, True), (0.3, False), (0.6, True)])
def test_the_compiled_unknown_map_update_gives_the_numpy_reference_result(
        detect_prob: float, weigh: bool) -> None:
    """The compiled map update after unknown association (EKF updates, weights,
    existence counts and deletions) against the numpy one, at every timestep of a run
    (advanced with numpy): the same labels, counts and statistics, the same numbers up
    to the last bits of a bearing (math's atan2 and log against numpy's)."""
    world, compiled, numpy_only = _unknown_association_run(
        f"[sensor]\ndetect_prob = {detect_prob}")
    associated = deleted = 0
    for ps, m in _advanced_with_numpy(world, numpy_only):
        assoc = associate_unknown(ps, m.obs, numpy_only)
        a, b = ps.copy(), ps
        got = update_map(a, assoc, m.obs, m.obs_ids, compiled, 1, m.t, weigh=weigh)
        want = update_map(b, assoc, m.obs, m.obs_ids, numpy_only, 1, m.t, weigh=weigh)
        assert got == want
        np.testing.assert_array_equal(a.labels, b.labels)
        np.testing.assert_array_equal(a.counts, b.counts)
        np.testing.assert_allclose(a.log_w, b.log_w, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.means, b.means, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.covs, b.covs, rtol=0, atol=1e-12)
        associated += want.associated
        deleted += want.deleted
    assert associated > 1000 and deleted > 0


@pytest.mark.parametrize("compiled", [False, True])
def test_a_copy_next_to_a_landmark_seen_loses_its_existence(compiled: bool) -> None:
    """An observation explains one landmark: a copy beside the landmark it took is
    missed (and removed below zero), not spared as near an observation. Beside an
    observation no landmark took (between the gates) it is spared."""
    p = replace(params(), kernels=compiled)
    ps = ParticleSet.empty(2, capacity=4)
    ps.means[:, :2] = [[10.0, 0.0], [10.0, 2.0]]  # a landmark and a copy 2 m off
    ps.covs[:, :2] = 0.05 * np.eye(2)
    ps.labels[:, :2] = [7, 8]
    ps.counts[:, :2] = [5, 0]
    seen = np.array([[10.0, 0.0]])  # range, bearing of the landmark from the origin
    stats = observe(ps.copy(), seen, np.array([-1]), p, 1, 0)
    after = ps.copy()
    observe(after, seen, np.array([-1]), p, 1, 0)
    assert stats.deleted == 2  # the copy, in both particles
    assert (after.labels[:, 0] == 7).all() and (after.labels[:, 1] < 0).all()
    # An observation 3.3 m beyond the copy (sigma_range 1 m): farther than gate_known
    # from either landmark, within gate_new of the copy. No landmark takes it, nor does
    # it make one; the copy is spared.
    between = np.array([[np.hypot(10.0, 2.0) + 3.3, np.arctan2(2.0, 10.0)]])
    assoc = associate_unknown(ps, between, p)
    assert (assoc.slot < 0).all() and not assoc.new.any()
    spared = ps.copy()
    observe(spared, between, np.array([-1]), p, 1, 0)
    assert (spared.labels[:, 1] == 8).all()
