"""Replay of a recorded MRCLAM dataset, with the interface of ``world.simulation.World``.

Time. Times are seconds since the origin T0, the latest first odometry timestamp among
the robots (before it some robot has no command yet; the few measurements earlier than
T0 - P/2 are skipped). Timestep t is at time t P, P = ``[sensor] period``.

Controls. Timestep 0 has none. Timestep t >= 1 carries the odometry commands
(v, angular velocity) active over [(t-1) P, t P): each command lasts until the next
one, clipped to the timestep, so that ``dts`` sum to P (a command repeated at the same
timestamp lasts 0 and is left out).

Measurements. A measurement taken at time s belongs to the timestep nearest to it,
round(s / P), so that it is at most P/2 away from the pose the filter evaluates it at.
At most one measurement per subject and timestep is kept, the one nearest the
timestep's time (the others are counted in ``duplicates``). Landmark observations carry
``obs_ids`` = the landmark's index, its rank among the landmark subjects in ascending
order (0..14 for subjects 6..20), in known association and -1 in unknown association;
``WorldInfo.landmarks`` lists the true positions in that order. Measurements of other
robots are detections of range and bearing only: heading 0.0, ``det_has_heading``
False.

Links. ``[dataset] radio_range`` 0: every two robots are linked at strength 1; else
``max(0, 1 - d / radio_range)`` of their true distance; times the drops (scheduled and
live), as in the simulation.

Ground truth (for the recorder only) is interpolated to each timestep's time (the
heading unwrapped). A robot's truth is valid within its recording and at most
``TRUTH_MAX_AGE`` from a sample; elsewhere (after its recording ends, as robot 1's does
128 s early in Dataset 6, or inside a gap of the motion capture) the pose is the last
one held or the interpolation across the gap, and ``GroundTruth.valid`` is False.
``WorldInfo.starts`` are the true poses at timestep 0; each agent starts at the origin
of its own frame.

The run ends at the last timestep within every robot's odometry, within
``[dataset] duration`` (if not 0), and within ``steps`` timesteps.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from protocol.messages import WORLD_ID, AgentConfig, GroundTruth, SensorData, WorldInfo
from world.motion import wrap_angle
from world.mrclam import ROBOT_SUBJECTS, MrclamData, RobotLog, check_folder, load_mrclam
from world.radio import Cut, LinkDrops, link_strengths
from world.scenario import Scenario, ScenarioError, scenario_from_dict
from world.simulation import World, WorldStep, agent_config, world_info

TRUTH_MAX_AGE = 0.25  # s: truth farther from a sample (a gap of the motion capture) is invalid
SNAP = 1e-6  # s: times this close are one (the recordings are stamped to the millisecond)


# --- pure functions over one robot's recordings ----------------------------------------


def timestep_count(ends: list[float], period: float, duration: float, steps: int) -> int:
    """How many timesteps a replay has: times t P up to the earliest of ``ends`` (each
    robot's last odometry time since T0), ``duration`` (0: no limit), at most ``steps``."""
    end = min(ends) if duration <= 0 else min(*ends, duration)
    return max(1, min(steps, math.floor(end / period + SNAP) + 1))


def control_pieces(odo: np.ndarray, period: float,
                   n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The odometry commands of every timestep with their durations.

    A command stamped within ``SNAP`` of a timestep's time counts as stamped at it (no
    sliver of the previous command is left by rounding of the clock).

    odo : shape (c, 3) time since T0 (sorted, the first <= 0), v, w; n timesteps
    -> dts : shape (S,); controls : shape (S, 2) v, w; offsets : shape (n + 1,) int, the
       pieces of timestep t being ``offsets[t]:offsets[t + 1]`` (none for t = 0)
    """
    grid = np.arange(n) * period
    stamps = odo[:, 0].copy()
    nearest = np.rint(stamps / period) * period
    snap = np.abs(stamps - nearest) < SNAP
    stamps[snap] = nearest[snap]
    inner = stamps[(stamps > 0.0) & (stamps < grid[-1])]
    bounds = np.union1d(grid, inner)  # sorted, unique: no zero-length piece
    starts = bounds[:-1]
    command = np.searchsorted(stamps, starts, side="right") - 1  # the latest one
    step = np.searchsorted(grid, starts, side="right")  # [grid[t-1], grid[t]) -> t
    offsets = np.searchsorted(step, np.arange(n + 1), side="left")
    return np.diff(bounds), odo[command, 1:3].copy(), offsets


def measurement_steps(times: np.ndarray, subjects: np.ndarray, period: float,
                      n: int) -> tuple[np.ndarray, np.ndarray, int]:
    """The measurements kept, in timestep order (then recorded order), and their
    timesteps: the nearest timestep, at most one per subject and timestep (the nearest
    in time).

    times : shape (m,) since T0, sorted; subjects : shape (m,)
    -> rows : shape (k,) indices of the kept measurements; steps : shape (k,) int; the
       number left out as duplicates
    """
    step = np.rint(times / period).astype(np.int64)
    inside = np.flatnonzero((step >= 0) & (step < n))
    off = np.abs(times[inside] - step[inside] * period)
    by_key = inside[np.lexsort((off, subjects[inside], step[inside]))]
    new_key = np.ones(by_key.size, dtype=bool)
    new_key[1:] = ((step[by_key[1:]] != step[by_key[:-1]])
                   | (subjects[by_key[1:]] != subjects[by_key[:-1]]))
    rows = np.sort(by_key[new_key])  # times are sorted: recorded order is timestep order
    return rows, step[rows], int(inside.size - rows.size)


def truth_on_grid(truth: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """True poses at ``times`` and whether each is valid: within the recording (to
    ``SNAP``) and at most ``TRUTH_MAX_AGE`` from a sample; outside the recording the
    first or last pose is held.

    truth : shape (g, 4) time, x, y, heading; times : shape (n,), same clock
    -> poses : shape (n, 3), heading wrapped; valid : shape (n,) bool
    """
    t = truth[:, 0]
    heading = np.unwrap(truth[:, 3])
    poses = np.stack([np.interp(times, t, truth[:, 1]), np.interp(times, t, truth[:, 2]),
                      wrap_angle(np.interp(times, t, heading))], axis=-1)
    inside = (times >= t[0] - SNAP) & (times <= t[-1] + SNAP)
    after = np.clip(np.searchsorted(t, times), 0, t.size - 1)
    before = np.maximum(after - 1, 0)
    nearest = np.minimum(np.abs(t[after] - times), np.abs(times - t[before]))
    return poses, inside & (nearest <= TRUTH_MAX_AGE)


# --- the replay world -------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Track:
    """One robot's replay, precomputed (shapes as in ``control_pieces`` and
    ``measurement_steps``; ``obs_offsets`` : shape (n + 1,) into the measurement rows)."""

    dts: np.ndarray
    controls: np.ndarray
    control_offsets: np.ndarray
    meas_subject: np.ndarray  # (k,)
    meas_landmark: np.ndarray  # (k,) int32: the landmark's index, -1 for a robot
    meas_z: np.ndarray  # (k, 2)
    obs_offsets: np.ndarray


class ReplayWorld:
    """A dataset scenario's recording, stepped one timestep at a time.

    ``data`` is the dataset if already read (else it is read from ``[dataset] path``).
    Raises ``ScenarioError`` (``DatasetError``) for a scenario that is not a dataset
    scenario, a dataset that cannot be read or a drop naming a robot it lacks.
    """

    def __init__(self, scenario: Scenario, run: str, data: MrclamData | None = None) -> None:
        if scenario.dataset is None:
            raise ScenarioError(f"{scenario.name}: no [dataset] to replay")
        self.scenario = scenario
        self.run = run
        self.data = data if data is not None else load_mrclam(scenario.dataset.path)
        self.robot_ids: list[int] = sorted(self.data.robots)
        self._ids = np.array(self.robot_ids, dtype=np.int32)
        for i, drop in enumerate(scenario.drops):
            for a in drop.link:
                if a not in self.robot_ids:
                    raise ScenarioError(f"{scenario.name}: drops[{i}].link: robot {a} is "
                                        f"not in the dataset (robots "
                                        f"{', '.join(map(str, self.robot_ids))})")
        self._drops = LinkDrops(self.robot_ids, scenario.drops, scenario.name)
        self._radio_range = scenario.dataset.radio_range
        logs = [self.data.robots[k] for k in self.robot_ids]
        period = scenario.sensor.period
        self.origin = max(float(log.odometry[0, 0]) for log in logs)  # T0, Unix time
        self.steps = timestep_count([float(log.odometry[-1, 0]) - self.origin for log in logs],
                                    period, scenario.dataset.duration, scenario.steps)
        self.times = np.arange(self.steps) * period
        self.duplicates = 0
        self._tracks = [self._track(log) for log in logs]
        truth = [truth_on_grid(log.truth, self.times + self.origin) for log in logs]
        self._truth = np.stack([p for p, _ in truth], axis=1)  # (n, K, 3)
        self._valid = np.stack([v for _, v in truth], axis=1)  # (n, K)
        self._t = 0

    def _track(self, log: RobotLog) -> _Track:
        """Robot ``log.subject``'s commands and measurements, by timestep."""
        period = self.scenario.sensor.period
        odo = log.odometry.copy()
        odo[:, 0] -= self.origin
        dts, controls, control_offsets = control_pieces(odo, period, self.steps)
        other = np.flatnonzero(log.meas_subject != log.subject)  # never itself
        rows, steps, duplicates = measurement_steps(log.meas_time[other] - self.origin,
                                                    log.meas_subject[other], period,
                                                    self.steps)
        self.duplicates += duplicates
        subjects = log.meas_subject[other[rows]]
        rank = np.searchsorted(self.data.landmark_subjects, subjects)
        is_landmark = ~np.isin(subjects, self._ids)  # the loader kept robots and landmarks
        return _Track(dts, controls, control_offsets, subjects,
                      np.where(is_landmark, rank, -1).astype(np.int32),
                      log.meas_z[other[rows]],
                      np.searchsorted(steps, np.arange(self.steps + 1), side="left"))

    # --- what the world tells the others ---------------------------------------------

    def info(self) -> WorldInfo:
        """The run as resolved: true starts (timestep 0) and landmarks, in index order;
        ``steps`` is the number of timesteps the replay has."""
        return world_info(self.scenario, self.run, self.steps, self._ids, self._truth[0],
                          self.data.landmarks)

    def agent_config(self, robot: int) -> AgentConfig:
        """The configuration of robot ``robot``'s agent (``world.simulation.agent_config``).

        Raises ``ValueError`` for an unknown robot and ``ScenarioError`` when a noise
        the agents' filter divides by is zero."""
        self._drops.require(robot)
        return agent_config(self.scenario, self.run, robot)

    def set_drop(self, a: int, b: int | None, active: bool, duration: float | None = None
                 ) -> bool:
        """As ``World.set_drop``."""
        return self._drops.set(a, b, active, duration)

    # --- stepping ------------------------------------------------------------------------

    def _links(self, t: int, poses: np.ndarray) -> tuple[np.ndarray, frozenset[Cut]]:
        """Signal strengths at timestep t, shape (K, K), 0 on the diagonal and where cut,
        and the cuts in force."""
        k = len(self.robot_ids)
        strength = (link_strengths(poses, self._radio_range) if self._radio_range > 0
                    else np.ones((k, k)) - np.eye(k))
        return self._drops.apply(float(self.times[t]), strength)

    def step(self) -> WorldStep | None:
        """The next timestep, or None once the final one has been produced."""
        t = self._t
        if t >= self.steps:
            return None
        time, final = float(self.times[t]), t == self.steps - 1
        poses = self._truth[t]
        links, cut = self._links(t, poses)
        detects = np.zeros(links.shape, dtype=bool)
        sensor = {robot: self._sense(k, robot, t, time, links[k], detects[k], final)
                  for k, robot in enumerate(self.robot_ids)}
        truth = GroundTruth(run=self.run, sender=WORLD_ID, t=t, time=time,
                            robot_ids=self._ids.copy(), poses=poses.copy(), links=links,
                            detects=detects, valid=self._valid[t].copy(), final=final)
        self._t = t + 1
        return WorldStep(t=t, time=time, sensor=sensor, truth=truth, final=final, cut=cut)

    def _sense(self, k: int, robot: int, t: int, time: float, links: np.ndarray,
               detects: np.ndarray, final: bool) -> SensorData:
        """Robot ``robot``'s recorded data at timestep t; marks in ``detects`` (shape
        (K,), row k of the truth's matrix) the robots it measured."""
        tr = self._tracks[k]
        c0, c1 = tr.control_offsets[t], tr.control_offsets[t + 1]
        m0, m1 = tr.obs_offsets[t], tr.obs_offsets[t + 1]
        landmark, z = tr.meas_landmark[m0:m1], tr.meas_z[m0:m1]
        is_robot = landmark < 0
        seen = tr.meas_subject[m0:m1][is_robot].astype(np.int32)
        detects[np.searchsorted(self._ids, seen)] = True
        ids = (landmark[~is_robot] if self.scenario.association == "known"
               else np.full(int((~is_robot).sum()), -1, dtype=np.int32))
        nbrs = np.flatnonzero(links > 0)
        return SensorData(
            run=self.run, sender=WORLD_ID, robot=robot, t=t, time=time,
            dts=tr.dts[c0:c1].copy(), controls=tr.controls[c0:c1].copy(),
            obs=z[~is_robot].copy(), obs_ids=ids, det_ids=seen,
            det=np.column_stack([z[is_robot], np.zeros(seen.size)]),
            det_has_heading=np.zeros(seen.size, dtype=bool),
            nbr_ids=self._ids[nbrs], nbr_strength=links[nbrs].copy(), final=final)


# --- building and choosing worlds ------------------------------------------------------------


def scenario_robot_ids(scenario: Scenario) -> list[int]:
    """The robots of a scenario without building its world: the ``[[robots]]``, or a
    dataset's (its folder is checked)."""
    if scenario.dataset is None:
        return sorted(r.id for r in scenario.robots)
    check_folder(Path(scenario.dataset.path))
    return list(ROBOT_SUBJECTS)


def _scenario_name(folder: str) -> str:
    """A scenario name from a folder name: runs of other characters become '-'."""
    name = re.sub(r"[^A-Za-z0-9_.-]+", "-", folder).lstrip("_.-")[:64]
    return name or "dataset"


def load_world(scenario: Scenario, run: str) -> World | ReplayWorld:
    """The world of a scenario: a replay of its ``[dataset]``, else the simulation."""
    return ReplayWorld(scenario, run) if scenario.dataset is not None else World(scenario, run)


def dataset_scenario(path: Path | str, *, association: str | None = None,
                     duration: float | None = None, method: str | None = None,
                     kind: str = "mrclam") -> Scenario:
    """A scenario replaying the dataset folder ``path`` with the defaults of its kind
    (``DATASET_DEFAULTS``); None keeps a default (association "unknown", the whole
    recording, method "posterior"). The name is the folder's.

    Raises ``ScenarioError`` (``DatasetError``) for a folder that lacks a file."""
    folder = check_folder(Path(path))
    data: dict[str, Any] = {"name": _scenario_name(folder.name),
                            "dataset": {"path": str(folder), "kind": kind}}
    if association is not None:
        data["association"] = association
    if duration is not None:
        data["dataset"]["duration"] = duration
    if method is not None:
        data["consensus"] = {"method": method}
    return scenario_from_dict(data, str(path))
