"""Builders of valid messages and particle sets for tests."""

from __future__ import annotations

import numpy as np

from agents.particles import ParticleSet
from agents.se2 import wrap_angle
from protocol import AgentConfig, ConsensusMsg, Report, SensorData

I32 = np.int32


def agent_config(**overrides: object) -> AgentConfig:
    fields: dict[str, object] = dict(
        run="test", sender=0, robot=1, seed=1, method="posterior", iterations=5,
        tolerance=1e-3, particles=25, resample_ess=0.5, resampler="systematic",
        association="unknown", motion_model="bicycle", wheelbase=4.0, sigma_v=1.0,
        sigma_turn=np.deg2rad(10), sensor_range=30.0, sensor_fov=2 * np.pi - 1e-3,
        sigma_range=1.0, sigma_bearing=np.deg2rad(10), detect_sigma_range=0.5,
        detect_sigma_bearing=np.deg2rad(2), detect_sigma_heading=np.deg2rad(5),
        gate_known=9.21, gate_new=13.82, map_gate=9.21)
    fields.update(overrides)
    return AgentConfig(**fields)  # type: ignore[arg-type]


def sensor_data(robot: int = 1, t: int = 1, n_obs: int = 3, nbrs: tuple[int, ...] = (),
                **overrides: object) -> SensorData:
    rng = np.random.default_rng(t)
    fields: dict[str, object] = dict(
        run="test", sender=0, robot=robot, t=t, time=0.2 * t, dts=np.full(8, 0.025),
        controls=np.tile([3.0, 0.0], (8, 1)),
        obs=np.column_stack([rng.uniform(1, 30, n_obs), rng.uniform(-3, 3, n_obs)]),
        obs_ids=np.full(n_obs, -1, I32), det_ids=np.zeros(0, I32), det=np.zeros((0, 3)),
        det_has_heading=np.zeros(0, bool), nbr_ids=np.array(nbrs, I32),
        nbr_strength=np.full(len(nbrs), 0.5), final=False)
    fields.update(overrides)
    return SensorData(**fields)  # type: ignore[arg-type]


def random_particles(n: int = 5, m: int = 4, seed: int = 0, labels: np.ndarray | None = None
                     ) -> ParticleSet:
    """A particle set with ``m`` landmarks per particle, random but valid."""
    rng = np.random.default_rng(seed)
    ps = ParticleSet.empty(n, capacity=m)
    ps.poses = rng.normal(0, 3, (n, 3))
    ps.poses[:, 2] = wrap_angle(ps.poses[:, 2])
    ps.log_w = rng.normal(0, 1, n)
    ps.normalise()
    ps.means = rng.uniform(-20, 20, (n, m, 2))
    A = rng.normal(0, 1, (n, m, 2, 2))
    ps.covs = A @ np.swapaxes(A, -1, -2) + 0.5 * np.eye(2)
    ps.labels = np.tile(np.arange(m, dtype=np.int64), (n, 1)) if labels is None else labels
    ps.counts = np.ones((n, m), np.int16)
    return ps


def consensus_msg(ps: ParticleSet, sender: int = 2, t: int = 1, iteration: int = 1,
                  **overrides: object) -> ConsensusMsg:
    fields: dict[str, object] = dict(
        run="test", sender=sender, t=t, iteration=iteration, frame=sender, degree=1,
        change=-1.0, log_w=ps.log_w, poses=ps.poses, means=ps.means, covs=ps.covs,
        labels=ps.labels, counts=ps.counts, det_ids=np.zeros(0, I32), det=np.zeros((0, 3)),
        det_has_heading=np.zeros(0, bool), frame_from=np.zeros(0, I32),
        frame_to=np.zeros(0, I32), frame_T=np.zeros((0, 3)))
    fields.update(overrides)
    return ConsensusMsg(**fields)  # type: ignore[arg-type]


def scenario_text(robots: int = 2, steps: int = 40, seed: int = 1, method: str = "posterior",
                  iterations: int = 5, association: str = "unknown", extra: str = "") -> str:
    """A small scenario: robots on squares in a 60 m x 60 m world with 40 landmarks,
    the first two starting close enough to meet at once (head-on: mutual detection)."""
    squares = [
        ((10.0, 10.0, 0.0), [[40.0, 10.0], [40.0, 40.0], [10.0, 40.0]]),
        ((40.0, 16.0, 3.1416), [[10.0, 16.0], [10.0, 46.0], [40.0, 46.0]]),
        ((50.0, 50.0, 3.1416), [[20.0, 50.0], [20.0, 20.0], [50.0, 20.0]]),
        ((5.0, 55.0, 0.0), [[55.0, 55.0], [55.0, 5.0], [5.0, 5.0]]),
        ((30.0, 5.0, 1.5708), [[30.0, 55.0], [5.0, 55.0], [5.0, 5.0]]),
        ((55.0, 30.0, 3.1416), [[5.0, 30.0], [5.0, 5.0], [55.0, 5.0]]),
    ]
    lines = [f'name = "small"\nseed = {seed}\nsteps = {steps}\nassociation = "{association}"',
             "[world]\nsize = [60.0, 60.0]\nlandmark_count = 40",
             f'[consensus]\nmethod = "{method}"\niterations = {iterations}', extra]
    for k in range(robots):
        start, wps = squares[k]
        lines.append(f"[[robots]]\nid = {k + 1}\nstart = {list(start)}\nwaypoints = {wps}\n"
                     "loops = 1")
    return "\n\n".join(lines) + "\n"


def report_msg(sender: int = 1, t: int = 0, **overrides: object) -> Report:
    """A report with a small map and no traffic."""
    fields: dict[str, object] = dict(
        run="test", sender=sender, t=t, time=0.2 * t, mode="single", frame=sender,
        transform=np.zeros(3), pose=np.array([1.0, 2.0, 0.1]),
        map_means=np.array([[3.0, 4.0], [5.0, -1.0]]),
        map_covs=np.array([[0.5, 0.0, 0.5], [0.4, 0.1, 0.3]]),
        map_labels=np.array([0, 1], np.int64), nbr_ids=np.zeros(0, I32),
        nbr_types=np.zeros(0, np.int8), nbr_strength=np.zeros(0), iterations=0,
        compute_ms=1.0, wait_ms=0.0, bytes_sent=0, bytes_recv=0, msgs_sent=0, msgs_recv=0,
        peer_ids=np.zeros(0, I32), peer_bytes_sent=np.zeros(0, np.int64),
        peer_bytes_recv=np.zeros(0, np.int64), rejected=0, rejections=())
    fields.update(overrides)
    return Report(**fields)  # type: ignore[arg-type]
