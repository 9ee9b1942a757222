"""The ground-truth simulation: one ``World.step()`` per observation timestep.

Timestep 0 is the initial state (no controls, observations at time 0); every later
timestep applies ``period / dt`` control steps, then senses. The run ends after
``steps`` timesteps or once every robot has finished its loops, whichever comes
first; that last timestep is marked ``final``.

Random streams, one ``numpy.random.Generator`` each, come from
``SeedSequence(seed, spawn_key=(robot_id, stream))`` with the streams below (drawn
landmarks use spawn key ``(0,)``, see ``world.scenario.landmark_rng``): one seed gives
one output, and one robot's noise does not depend on the other robots.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from protocol.messages import (
    WORLD_ID,
    AgentConfig,
    GroundTruth,
    SensorData,
    WorldInfo,
    unchecked,
)
from world.motion import Controller, Drive, Pose, Route, drive, wrap
from world.radio import Cut, LinkDrops, link_strengths
from world.scenario import Scenario, ScenarioError, dump_scenario
from world.sensors import add_noise, landmarks_in_view, robot_detections

CONTROL_NOISE, OBSERVATION_NOISE, DETECTION_NOISE, SHUFFLE, MISSES = range(5)


@dataclass(frozen=True, eq=False)
class WorldStep:
    """Everything the world produces at timestep ``t``: each robot's own sensor data
    (for its agent), the ground truth (for the recorder only) and the link drops in
    force (``world.radio.Cut``s)."""

    t: int
    time: float
    sensor: dict[int, SensorData]
    truth: GroundTruth
    final: bool
    cut: frozenset[Cut]


def world_info(s: Scenario, run: str, steps: int, ids: np.ndarray, starts: np.ndarray,
               landmarks: np.ndarray) -> WorldInfo:
    """The description of a run a world publishes (simulated or replayed): the scenario
    as resolved, the robots, their true starts (K, 3) and the true landmarks (L, 2)."""
    return WorldInfo(run=run, sender=WORLD_ID, scenario=s.name, scenario_toml=dump_scenario(s),
                     method=s.consensus.method, iterations=s.consensus.iterations,
                     seed=s.seed, steps=steps, robot_ids=ids.copy(), starts=starts.copy(),
                     landmarks=landmarks.copy(), match_gate=s.evaluation.match_gate)


def agent_config(s: Scenario, run: str, robot: int) -> AgentConfig:
    """The configuration of robot ``robot``'s agent in scenario ``s``; angles in
    radians, the turn noise that of the motion model (steering angle or turn rate).

    Raises ``ScenarioError`` when a noise the agents' filter divides by is zero."""
    for where, value in (("[sensor] sigma_range", s.sensor.sigma_range),
                         ("[sensor] sigma_bearing_deg", s.sensor.sigma_bearing_deg),
                         ("[detect] sigma_range", s.detect.sigma_range),
                         ("[detect] sigma_bearing_deg", s.detect.sigma_bearing_deg),
                         ("[detect] sigma_heading_deg", s.detect.sigma_heading_deg)):
        if value <= 0:
            raise ScenarioError(f"{s.name}: {where}: the agents' filter needs a noise "
                                f"> 0, got {value:g}")
    m = s.motion
    turn_deg = m.sigma_steer_deg if m.model == "bicycle" else m.sigma_turn_deg
    return AgentConfig(
        run=run, sender=WORLD_ID, robot=robot, seed=s.seed,
        method=s.consensus.method, iterations=s.consensus.iterations,
        tolerance=s.consensus.tolerance, particles=s.filter.particles,
        resample_ess=s.filter.resample_ess, resampler=s.filter.resampler,
        association=s.association, motion_model=m.model,
        wheelbase=m.wheelbase, sigma_v=m.sigma_v,
        sigma_turn=math.radians(turn_deg), sensor_range=s.sensor.max_range,
        sensor_fov=math.radians(s.sensor.fov_deg),
        sigma_range=s.sensor.sigma_range,
        sigma_bearing=math.radians(s.sensor.sigma_bearing_deg),
        detect_prob=s.sensor.detect_prob, detect_sigma_range=s.detect.sigma_range,
        detect_sigma_bearing=math.radians(s.detect.sigma_bearing_deg),
        detect_sigma_heading=math.radians(s.detect.sigma_heading_deg),
        gate_known=s.filter.gate_known, gate_new=s.filter.gate_new,
        map_gate=s.consensus.map_gate, proposal=s.filter.proposal,
        encoding=s.consensus.encoding, frame_margin=s.consensus.frame_margin)


def _rngs(seed: int, robot: int) -> list[np.random.Generator]:
    return [np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(robot, s)))
            for s in (CONTROL_NOISE, OBSERVATION_NOISE, DETECTION_NOISE, SHUFFLE, MISSES)]


class World:
    """The simulated world of a scenario, stepped one observation timestep at a time."""

    def __init__(self, scenario: Scenario, run: str) -> None:
        if scenario.motion.model != "bicycle":
            raise ScenarioError(f"{scenario.name}: [motion] model: the simulator drives "
                                f"bicycles; {scenario.motion.model!r} is for recorded data")
        self.scenario = scenario
        self.run = run
        robots = sorted(scenario.robots, key=lambda r: r.id)
        self.robot_ids: list[int] = [r.id for r in robots]
        self._ids = np.array(self.robot_ids, dtype=np.int32)
        starts = [Pose(r.start[0], r.start[1], wrap(r.start[2])) for r in robots]
        self._starts = np.array(starts, dtype=float)
        self._routes = [Route.closed(p, r.waypoints, r.loops)
                        for p, r in zip(starts, robots, strict=True)]
        self._states = [Drive(p) for p in starts]
        self._landmarks = np.array(scenario.world.landmarks, dtype=float).reshape(-1, 2)
        m = scenario.motion
        self._controller = Controller(m.speed, m.dt, m.wheelbase,
                                      math.radians(m.max_steer_deg),
                                      math.radians(m.steer_rate_deg) * m.dt)
        self._substeps = round(scenario.sensor.period / m.dt)
        self._rngs = {r: _rngs(scenario.seed, r) for r in self.robot_ids}
        self._control_sigma = np.array([m.sigma_v, np.deg2rad(m.sigma_steer_deg)])
        s, d = scenario.sensor, scenario.detect
        self._obs_sigma = np.array([s.sigma_range, np.deg2rad(s.sigma_bearing_deg)])
        self._det_sigma = np.array([d.sigma_range, np.deg2rad(d.sigma_bearing_deg),
                                    np.deg2rad(d.sigma_heading_deg)])
        self._drops = LinkDrops(self.robot_ids, scenario.drops, scenario.name)
        self._t = 0
        self._done = False

    # --- what the world tells the others ---------------------------------------------

    def info(self) -> WorldInfo:
        """The run as resolved, with true starts and landmarks (for the recorder)."""
        return world_info(self.scenario, self.run, self.scenario.steps, self._ids,
                          self._starts, self._landmarks)

    def agent_config(self, robot: int) -> AgentConfig:
        """The configuration of robot ``robot``'s agent (see ``agent_config``).

        Raises ``ValueError`` for an unknown robot and ``ScenarioError`` when a noise
        the agents' filter divides by is zero."""
        self._drops.require(robot)
        return agent_config(self.scenario, self.run, robot)

    # --- link drops ----------------------------------------------------------------------

    def set_drop(self, a: int, b: int | None, active: bool, duration: float | None = None
                 ) -> bool:
        """Cut (``active``) or restore a live link drop: the link a-b, or with ``b``
        None every link of a; a cut lasts ``duration`` seconds of simulated time from
        the next timestep (None: until restored). Scheduled drops of the scenario apply
        regardless. Return False for a restore with no live drop to end."""
        return self._drops.set(a, b, active, duration)

    # --- stepping ------------------------------------------------------------------------

    def step(self) -> WorldStep | None:
        """The next timestep, or None once the final one has been produced."""
        if self._done:
            return None
        t, s = self._t, self.scenario
        time = t * s.sensor.period
        n = self._substeps if t > 0 else 0
        moved = [drive(state, route, self._controller, n)
                 for state, route in zip(self._states, self._routes, strict=True)]
        self._states = [state for state, _ in moved]
        controls = [c for _, c in moved]
        poses = np.array([state.pose for state in self._states], dtype=float)
        final = t == s.steps - 1 or all(state.finished(route) for state, route
                                        in zip(self._states, self._routes, strict=True))

        links, cut = self._drops.apply(time, link_strengths(poses, s.radio.range))
        detects, det = robot_detections(poses, s.detect.max_range,
                                        np.deg2rad(s.detect.fov_deg))
        seen = landmarks_in_view(poses, self._landmarks, s.sensor.max_range,
                                 np.deg2rad(s.sensor.fov_deg))
        sensor = {robot: self._sense(robot, t, time, controls[k], *seen[k], det[k],
                                     detects[k], links[k], final)
                  for k, robot in enumerate(self.robot_ids)}
        truth = GroundTruth(run=self.run, sender=WORLD_ID, t=t, time=time,
                            robot_ids=self._ids.copy(), poses=poses.copy(), links=links,
                            detects=detects, valid=np.ones(len(self._ids), bool),
                            final=final)
        self._t, self._done = t + 1, final
        return WorldStep(t=t, time=time, sensor=sensor, truth=truth, final=final, cut=cut)

    def _sense(self, robot: int, t: int, time: float, controls: np.ndarray,
               ids: np.ndarray, z: np.ndarray, det: np.ndarray, detects: np.ndarray,
               links: np.ndarray, final: bool) -> SensorData:
        """Robot ``robot``'s noisy data for one timestep.

        controls : shape (S, 2) true (v, steer); ids : shape (n,) the landmarks in view,
        ascending, z : shape (n, 2) their true range-bearing; det : shape (K, 3) true
        detection measurements of every robot, detects : shape (K,) which it sees;
        links : shape (K,) its signal strengths.
        """
        rng_control, rng_obs, rng_det, rng_shuffle, rng_miss = self._rngs[robot]
        # the odometry reports the commanded controls plus noise; the truth used none
        noisy = controls + rng_control.standard_normal(controls.shape) * self._control_sigma
        p = self.scenario.sensor.detect_prob
        if p < 1.0:  # (no draw at 1: the other streams are those of a sensor that never misses)
            hit = rng_miss.random(len(ids)) < p
            ids, z = ids[hit], z[hit]
        obs = add_noise(z, self._obs_sigma, rng_obs)
        if self.scenario.association == "unknown":
            order = rng_shuffle.permutation(len(ids))  # the order must not leak identity
            obs, ids = obs[order], np.full(len(ids), -1, dtype=np.int32)
        seen_robots = np.flatnonzero(detects)
        nbrs = np.flatnonzero(links > 0)
        return unchecked(  # built of the world's own arrays; every receiver validates
            SensorData, run=self.run, sender=WORLD_ID, robot=robot, t=t, time=time,
            dts=np.full(len(controls), self.scenario.motion.dt), controls=noisy,
            obs=obs, obs_ids=ids, det_ids=self._ids[seen_robots],
            det=add_noise(det[seen_robots], self._det_sigma, rng_det),
            det_has_heading=np.ones(len(seen_robots), dtype=bool),
            nbr_ids=self._ids[nbrs], nbr_strength=links[nbrs].copy(), final=final)

