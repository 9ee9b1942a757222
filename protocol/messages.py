"""The message types exchanged by the world, the agents and the recorder.

Every message is a frozen dataclass validated when built (see ``protocol.schema``).
Sender id 0 is the world; robots are 1..K. Angles are radians, distances metres,
times seconds of simulated time. Particle covariances travel as full 2x2
blocks; reported maps carry the three unique entries ``sxx, sxy, syy``.
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import math
from dataclasses import dataclass, field
from functools import cache
from types import ModuleType
from typing import Any, ClassVar

import numpy as np

from protocol.errors import ProtocolError
from protocol.schema import M, Validated, array, assemble, names, scalar, strings

WORLD_ID = 0
METHODS = ("single", "no-consensus", "weight", "posterior")
ASSOCIATIONS = ("known", "unknown")
MOTION_MODELS = ("bicycle", "unicycle")
RESAMPLERS = ("systematic", "stratified")
MODES = ("single", "multi")
PROPOSALS = ("fastslam1", "fastslam2")
ENCODINGS = ("full", "compact")
ROLES = ("world", "agent", "recorder")

F64 = ("<f8",)
FLOAT = ("<f8", "<f4")
I32 = ("<i4",)
I64 = ("<i8",)
FRAME_IDS = ("<i8", "<i4")

# A frame id names the local frame of one start of one robot: robot + FRAME_STRIDE * t0,
# where t0 is the first timestep the robot processed in it (0 for a robot that was
# there from the start, whose frame id is then its robot id). A robot restarted
# mid-run thus starts in a fresh frame that no other robot's old tables know.
FRAME_STRIDE = 1 << 20
MAX_FRAME = (1 << 62) - 1


def frame_id(robot: int, first_t: int) -> int:
    """The id of robot ``robot``'s local frame when it started at timestep ``first_t``."""
    return robot + FRAME_STRIDE * first_t


def frame_origin(frame: int) -> tuple[int, int]:
    """(robot, first timestep) of a frame id: its origin is that robot's true pose at
    its start (first timestep 0) or at the timestep before the first."""
    return frame % FRAME_STRIDE, frame // FRAME_STRIDE


def optional_array(*dtypes: str, shape: tuple[int | str, ...]) -> Any:
    """An array field that may be empty (every named dimension 0), as it is when a
    message is built without it. The default is the constructor's: ``encode`` always
    sends the field, and the decoders require it like any array."""
    empty = tuple(0 if isinstance(d, str) else d for d in shape)
    return field(default_factory=lambda: np.zeros(empty, dtype=dtypes[0]),
                 metadata=array(*dtypes, shape=shape).metadata)


def unchecked(cls: type[M], **values: Any) -> M:
    """A message of ``cls`` built without validation, for one a process makes of its
    own state to send: validation guards what comes in (``decode`` checks every
    message), so checking again what goes out would only double its cost. Every field
    must be given, scalars as plain Python values."""
    if values.keys() != names(cls):
        missing = sorted(names(cls) - values.keys())
        extra = sorted(values.keys() - names(cls))
        raise TypeError(f"{cls.__name__}: fields missing {missing}, unknown {extra}")
    return assemble(cls, values)


# What landmarks_problem finds, by the codes of protocol.check_kernels.
_PROBLEMS = (None, "field 'means': contains NaN or infinity",
             "field 'covs': contains NaN or infinity",
             "field 'covs': a covariance is not symmetric",
             "field 'covs': a covariance is not positive definite",
             "field 'labels': labels are -1 or non-negative")
COMPILED_CHECK = importlib.util.find_spec("numba") is not None


@cache
def _check_kernels() -> ModuleType:
    return importlib.import_module("protocol.check_kernels")


def landmarks_problem(means: np.ndarray, covs: np.ndarray, labels: np.ndarray,
                      compiled: bool = COMPILED_CHECK) -> str | None:
    """What is wrong with a consensus state's landmark arrays, or None: an entry not
    finite (in any slot), a used slot's covariance not symmetric or not positive
    definite, a label below -1. ``compiled``: in one pass through
    ``protocol.check_kernels`` (numba); else with numpy, the reference.

    means : (N, M, 2);  covs : (N, M, 2, 2);  labels : (N, M)
    """
    if compiled:
        return _PROBLEMS[_check_kernels().landmarks_problem(means, covs, labels)]
    if not np.isfinite(means).all():
        return _PROBLEMS[1]
    if not np.isfinite(covs).all():
        return _PROBLEMS[2]
    if (labels < -1).any():
        return _PROBLEMS[5]
    # Over every slot, masked afterwards: cheaper than gathering the used ones.
    sxx, sxy, syx, syy = covs[..., 0, 0], covs[..., 0, 1], covs[..., 1, 0], covs[..., 1, 1]
    used = labels >= 0
    with np.errstate(invalid="ignore", over="ignore"):
        if (used & (np.abs(sxy - syx) > 1e-9 * (np.abs(sxx) + np.abs(syy)))).any():
            return _PROBLEMS[3]
        ok = (sxx > 0) & (syy > 0) & (sxx * syy - sxy * sxy > 0)
    if (used & ~ok).any():
        return _PROBLEMS[4]
    return None


def _sym_pd(name: str, sxx: np.ndarray, sxy: np.ndarray, syy: np.ndarray) -> None:
    """Reject covariance entries that are not symmetric positive definite."""
    if not ((sxx > 0).all() and (syy > 0).all() and (sxx * syy - sxy * sxy > 0).all()):
        raise ProtocolError(f"field {name!r}: a covariance is not positive definite")


def _unique_ids(name: str, ids: np.ndarray) -> None:
    if ids.size and (np.unique(ids).size != ids.size or (ids < 0).any()):
        raise ProtocolError(f"field {name!r}: ids must be unique and non-negative")


@dataclass(frozen=True, slots=True, eq=False)
class AgentConfig(Validated):
    """Everything an agent needs to know about its run (published by the world)."""

    KIND: ClassVar[str] = "config"
    run: str = scalar(str)
    sender: int = scalar(int, low=0, high=0)
    robot: int = scalar(int, low=1, high=1 << 20)
    seed: int = scalar(int, low=0, high=(1 << 63) - 1)
    method: str = scalar(str, choices=METHODS)
    iterations: int = scalar(int, low=1, high=1000)
    tolerance: float = scalar(float, low=0.0)
    particles: int = scalar(int, low=1, high=100_000)
    resample_ess: float = scalar(float, low=0.0, high=1.0)
    resampler: str = scalar(str, choices=RESAMPLERS)
    association: str = scalar(str, choices=ASSOCIATIONS)
    motion_model: str = scalar(str, choices=MOTION_MODELS)
    wheelbase: float = scalar(float, low=1e-6)
    sigma_v: float = scalar(float, low=0.0)
    sigma_turn: float = scalar(float, low=0.0)  # steering angle (bicycle) or turn rate (unicycle)
    sensor_range: float = scalar(float, low=1e-6)
    sensor_fov: float = scalar(float, low=1e-6, high=6.2832)
    sigma_range: float = scalar(float, low=1e-9)
    sigma_bearing: float = scalar(float, low=1e-9)
    detect_sigma_range: float = scalar(float, low=1e-9)
    detect_sigma_bearing: float = scalar(float, low=1e-9)
    detect_sigma_heading: float = scalar(float, low=1e-9)
    gate_known: float = scalar(float, low=0.0)  # chi-square, 2 dof: associate below this
    gate_new: float = scalar(float, low=0.0)  # chi-square, 2 dof: new landmark above this
    map_gate: float = scalar(float, low=0.0)  # chi-square, 2 dof: global data association
    proposal: str = scalar(str, choices=PROPOSALS, default="fastslam1")
    encoding: str = scalar(str, choices=ENCODINGS, default="full")  # of consensus messages
    # chance that a landmark in range and view is measured at a timestep
    detect_prob: float = scalar(float, low=1e-9, high=1.0, default=1.0)
    # d2 margin of a landmark pair that fixes a neighbour's frame (0: any assigned pair)
    frame_margin: float = scalar(float, low=0.0, default=0.0)

    def check(self, dims: dict[str, int]) -> None:
        if self.gate_new < self.gate_known:
            raise ProtocolError("field 'gate_new': must not be below gate_known")


@dataclass(frozen=True, slots=True, eq=False)
class SensorData(Validated):
    """One robot's data for one timestep: the controls since the last timestep (noisy,
    as the robot's odometry reports them), its landmark observations, its detections of
    other robots and its current radio neighbours."""

    KIND: ClassVar[str] = "sense"
    run: str = scalar(str)
    sender: int = scalar(int, low=0, high=0)
    robot: int = scalar(int, low=1, high=1 << 20)
    t: int = scalar(int, low=0)
    time: float = scalar(float, low=0.0)
    dts: np.ndarray = array(*F64, shape=("S",))  # duration of each control step
    controls: np.ndarray = array(*F64, shape=("S", 2))  # (v, steer) or (v, turn rate)
    obs: np.ndarray = array(*F64, shape=("Z", 2))  # range, bearing
    obs_ids: np.ndarray = array(*I32, shape=("Z",))  # true landmark id, or -1 if unknown
    det_ids: np.ndarray = array(*I32, shape=("D",))  # detected robot
    det: np.ndarray = array(*F64, shape=("D", 3))  # range, bearing, relative heading
    det_has_heading: np.ndarray = array("|b1", shape=("D",))
    nbr_ids: np.ndarray = array(*I32, shape=("J",))
    nbr_strength: np.ndarray = array(*F64, shape=("J",))
    final: bool = scalar(bool)  # the last timestep of the run

    def check(self, dims: dict[str, int]) -> None:
        if (self.dts < 0).any():
            raise ProtocolError("field 'dts': negative duration")
        if (self.obs[:, 0] < 0).any() or (self.det[:, 0] < 0).any():
            raise ProtocolError("field 'obs': negative range")
        _unique_ids("nbr_ids", self.nbr_ids)
        if (self.nbr_ids == self.robot).any() or (self.det_ids == self.robot).any():
            raise ProtocolError("field 'nbr_ids': a robot cannot be its own neighbour")
        if ((self.nbr_strength <= 0) | (self.nbr_strength > 1)).any():
            raise ProtocolError("field 'nbr_strength': must be in (0, 1]")


@dataclass(frozen=True, slots=True, eq=False)
class ConsensusMsg(Validated):
    """A robot's state for iteration ``iteration`` of the consensus at timestep ``t``.

    The particle set is in the sender's current frame (``frame``: a frame id, see
    ``frame_id``). ``change`` is the sender's largest state change at its previous
    iteration (-1 before the first). The detections are the sender's of this timestep;
    the frame table lists transforms the sender knows: frame ``frame_from[i]``
    expressed in frame ``frame_to[i]`` is ``frame_T[i]``.
    """

    KIND: ClassVar[str] = "consensus"
    run: str = scalar(str)
    sender: int = scalar(int, low=1, high=1 << 20)
    t: int = scalar(int, low=0)
    iteration: int = scalar(int, low=1, high=1000)
    frame: int = scalar(int, low=1, high=MAX_FRAME)
    degree: int = scalar(int, low=0, high=1 << 20)  # sender's radio neighbour count
    change: float = scalar(float, low=-1.0)
    log_w: np.ndarray = array(*F64, shape=("N",))
    poses: np.ndarray = array(*F64, shape=("N", 3))
    # finite: checked with the covariances, by landmarks_problem
    means: np.ndarray = array(*FLOAT, shape=("N", "M", 2), finite=False)
    covs: np.ndarray = array(*FLOAT, shape=("N", "M", 2, 2), finite=False)
    labels: np.ndarray = array(*I64, shape=("N", "M"))  # -1: empty slot
    counts: np.ndarray = array("<i2", shape=("N", "M"))  # existence evidence
    det_ids: np.ndarray = array(*I32, shape=("D",))
    det: np.ndarray = array(*F64, shape=("D", 3))
    det_has_heading: np.ndarray = array("|b1", shape=("D",))
    frame_from: np.ndarray = array(*FRAME_IDS, shape=("F",))
    frame_to: np.ndarray = array(*FRAME_IDS, shape=("F",))
    frame_T: np.ndarray = array(*F64, shape=("F", 3))

    def check(self, dims: dict[str, int]) -> None:
        if dims["N"] == 0:
            raise ProtocolError("field 'log_w': empty particle set")
        problem = landmarks_problem(self.means, self.covs, self.labels)
        if problem is not None:
            raise ProtocolError(problem)


@dataclass(frozen=True, slots=True, eq=False)
class ConsensusCompact(Validated):
    """A consensus state in the compact encoding: float32 landmarks with the three
    unique covariance entries, labels through a table, and, against a base (an earlier
    message of the sender's that every receiver holds, ``base_t``/``base_iteration``;
    -1: none, a full set), only the landmarks that changed.

    Particle i descends from row ``ancestry[i]`` of the base (resampling moves rows).
    Entries are sorted by particle, ``ent_rows[i]`` of them for particle i: landmark
    ``label_table[ent_label]`` now has these values (added if the row lacks it);
    likewise ``rem_rows``/``rem_label`` list landmarks to drop from the base rows.
    ``acks`` say which of the neighbours' messages this sender holds as bases: robot
    ``acks_from[k]``'s message of (``acks_t[k]``, ``acks_it[k]``).
    """

    KIND: ClassVar[str] = "compact"
    run: str = scalar(str)
    sender: int = scalar(int, low=1, high=1 << 20)
    t: int = scalar(int, low=0)
    iteration: int = scalar(int, low=1, high=1000)
    frame: int = scalar(int, low=1, high=MAX_FRAME)
    degree: int = scalar(int, low=0, high=1 << 20)
    change: float = scalar(float, low=-1.0)
    base_t: int = scalar(int, low=-1)
    base_iteration: int = scalar(int, low=-1, high=1000)
    log_w: np.ndarray = array(*F64, shape=("N",))
    poses: np.ndarray = array(*F64, shape=("N", 3))
    ancestry: np.ndarray = array(*I32, shape=("N",))
    label_table: np.ndarray = array(*I64, shape=("U",))
    ent_rows: np.ndarray = array(*I32, shape=("N",))
    ent_label: np.ndarray = array("<i2", *I32, shape=("E",))
    ent_means: np.ndarray = array("<f4", shape=("E", 2))
    ent_covs: np.ndarray = array("<f4", shape=("E", 3))  # sxx, sxy, syy
    ent_counts: np.ndarray = array("|u1", shape=("E",))
    rem_rows: np.ndarray = array(*I32, shape=("N",))
    rem_label: np.ndarray = array("<i2", *I32, shape=("R",))
    det_ids: np.ndarray = array(*I32, shape=("D",))
    det: np.ndarray = array(*F64, shape=("D", 3))
    det_has_heading: np.ndarray = array("|b1", shape=("D",))
    frame_from: np.ndarray = array(*FRAME_IDS, shape=("F",))
    frame_to: np.ndarray = array(*FRAME_IDS, shape=("F",))
    frame_T: np.ndarray = array(*F64, shape=("F", 3))
    acks_from: np.ndarray = array(*I32, shape=("A",))
    acks_t: np.ndarray = array(*I32, shape=("A",))
    acks_it: np.ndarray = array(*I32, shape=("A",))

    def check(self, dims: dict[str, int]) -> None:
        n, u = dims["N"], dims["U"]
        if n == 0:
            raise ProtocolError("field 'log_w': empty particle set")
        if (self.base_t < 0) != (self.base_iteration < 0):
            raise ProtocolError("field 'base_t': a base needs both timestep and iteration")
        for name, rows, total in (("ent_rows", self.ent_rows, dims["E"]),
                                  ("rem_rows", self.rem_rows, dims["R"])):
            if (rows < 0).any() or int(rows.sum()) != total:
                raise ProtocolError(f"field {name!r}: row counts do not add up")
        for name, idx in (("ent_label", self.ent_label), ("rem_label", self.rem_label)):
            if idx.size and (idx.min() < 0 or idx.max() >= u):
                raise ProtocolError(f"field {name!r}: index outside the label table")
        if (self.label_table < 0).any():
            raise ProtocolError("field 'label_table': labels are non-negative")
        if self.base_t < 0 and (self.rem_label.size or (self.ancestry != np.arange(n)).any()):
            raise ProtocolError("field 'base_t': a full set has no ancestry or removals")
        c = self.ent_covs.astype(np.float64)
        _sym_pd("ent_covs", c[:, 0], c[:, 1], c[:, 2])


@dataclass(frozen=True, slots=True, eq=False)
class ConsensusDone(Validated):
    """The sender has stopped iterating at timestep ``t`` after ``iteration`` updates;
    its neighbours keep using the last state it sent."""

    KIND: ClassVar[str] = "done"
    run: str = scalar(str)
    sender: int = scalar(int, low=1, high=1 << 20)
    t: int = scalar(int, low=0)
    iteration: int = scalar(int, low=0, high=1000)



@dataclass(frozen=True, slots=True, eq=False)
class Report(Validated):
    """A robot's per-timestep report: its estimate and what the timestep cost.

    Pose and map are the best particle's, in frame ``frame``; ``transform`` is the
    robot's own start frame expressed in ``frame``. Byte and message counts cover the
    robot-to-robot (consensus) traffic of this timestep; ``peer_*`` split them per peer.
    """

    KIND: ClassVar[str] = "report"
    run: str = scalar(str)
    sender: int = scalar(int, low=1, high=1 << 20)
    t: int = scalar(int, low=0)
    time: float = scalar(float, low=0.0)
    mode: str = scalar(str, choices=MODES)
    frame: int = scalar(int, low=1, high=MAX_FRAME)
    transform: np.ndarray = array(*F64, shape=(3,))
    pose: np.ndarray = array(*F64, shape=(3,))
    map_means: np.ndarray = array(*F64, shape=("M", 2))
    map_covs: np.ndarray = array(*F64, shape=("M", 3))
    map_labels: np.ndarray = array(*I64, shape=("M",))
    nbr_ids: np.ndarray = array(*I32, shape=("J",))
    nbr_types: np.ndarray = array("|i1", shape=("J",))  # 1 mutual, 2 one-way, 3 radio only
    nbr_strength: np.ndarray = array(*F64, shape=("J",))
    iterations: int = scalar(int, low=0, high=1000)
    compute_ms: float = scalar(float, low=0.0)
    wait_ms: float = scalar(float, low=0.0)
    bytes_sent: int = scalar(int, low=0)
    bytes_recv: int = scalar(int, low=0)
    msgs_sent: int = scalar(int, low=0)
    msgs_recv: int = scalar(int, low=0)
    peer_ids: np.ndarray = array(*I32, shape=("P",))
    peer_bytes_sent: np.ndarray = array(*I64, shape=("P",))
    peer_bytes_recv: np.ndarray = array(*I64, shape=("P",))
    rejected: int = scalar(int, low=0)
    rejections: tuple[str, ...] = strings()  # "sender: reason" per rejected message
    # The particle mixture's covariances about the reported estimate (agents.mixture),
    # for NEES; empty where not reported. pose_cov: (3, 3) over x, y, heading;
    # map_mix_covs: sxx, sxy, syy per landmark of map_means.
    pose_cov: np.ndarray = optional_array(*F64, shape=("S", 3))
    map_mix_covs: np.ndarray = optional_array(*F64, shape=("Q", 3))
    # Unknown association: the most landmarks of the best map one consensus iteration
    # left unfused as inconsistent with a neighbour's estimates of them, and the
    # registrations of two maps in one frame that moved the association.
    unfused: int = scalar(int, low=0, default=0)
    revisits: int = scalar(int, low=0, default=0)

    def check(self, dims: dict[str, int]) -> None:
        if dims["S"] not in (0, 3):
            raise ProtocolError(f"field 'pose_cov': shape ({dims['S']}, 3), expected (3, 3) "
                                "or (0, 3)")
        if dims["Q"] not in (0, dims["M"]):
            raise ProtocolError(f"field 'map_mix_covs': {dims['Q']} rows, expected one per "
                                f"landmark ({dims['M']}) or none")



@dataclass(frozen=True, slots=True, eq=False)
class GroundTruth(Validated):
    """The true state at timestep ``t``, for the recorder only (never sent to agents).

    ``links[a, b]`` is the signal strength between robots ``robot_ids[a]`` and
    ``robot_ids[b]`` (0: no link); ``detects[a, b]`` is true when a detects b;
    ``valid[a]`` is false where robot a's true pose is not known at this time (recorded
    data: a gap of the motion capture) and ``poses[a]`` only holds the last known one."""

    KIND: ClassVar[str] = "truth"
    run: str = scalar(str)
    sender: int = scalar(int, low=0, high=0)
    t: int = scalar(int, low=0)
    time: float = scalar(float, low=0.0)
    robot_ids: np.ndarray = array(*I32, shape=("K",))
    poses: np.ndarray = array(*F64, shape=("K", 3))
    links: np.ndarray = array(*F64, shape=("K", "K"))
    detects: np.ndarray = array("|b1", shape=("K", "K"))
    valid: np.ndarray = array("|b1", shape=("K",))
    final: bool = scalar(bool)

    def check(self, dims: dict[str, int]) -> None:
        _unique_ids("robot_ids", self.robot_ids)


@dataclass(frozen=True, slots=True, eq=False)
class WorldInfo(Validated):
    """The run as the world resolved it: true starts and landmarks, for the recorder."""

    KIND: ClassVar[str] = "world"
    run: str = scalar(str)
    sender: int = scalar(int, low=0, high=0)
    scenario: str = scalar(str)  # name
    scenario_toml: str = scalar(str)  # the resolved scenario file
    method: str = scalar(str, choices=METHODS)
    iterations: int = scalar(int, low=1, high=1000)
    seed: int = scalar(int, low=0)
    steps: int = scalar(int, low=1)
    robot_ids: np.ndarray = array(*I32, shape=("K",))
    starts: np.ndarray = array(*F64, shape=("K", 3))
    landmarks: np.ndarray = array(*F64, shape=("L", 2))
    match_gate: float = scalar(float, low=0.0)

    def check(self, dims: dict[str, int]) -> None:
        _unique_ids("robot_ids", self.robot_ids)


@dataclass(frozen=True, slots=True, eq=False)
class ProcessStats(Validated):
    """What one process of a run put on and took off the wire, sent when it leaves.

    Row r counts the payloads of kind ``kinds[r]`` exchanged with ``peers[r]`` (a robot
    id, 0 for the world, -1 for any subscriber of a key, such as reports and truth):
    ``counts[r]`` = bytes and messages sent, sent again (as query replies), received
    (and used or rejected), dropped (received but not for this process: a second copy,
    or a message of a robot that was not a neighbour at its timestep), in
    ``protocol.accounting.COLUMNS`` order. ``rejections`` are the messages the process
    refused, ``"sender: reason"``.
    """

    KIND: ClassVar[str] = "stats"
    run: str = scalar(str)
    role: str = scalar(str, choices=ROLES)
    sender: int = scalar(int, low=0, high=1 << 20)
    peers: np.ndarray = array(*I32, shape=("R",))
    counts: np.ndarray = array(*I64, shape=("R", 8))
    kinds: tuple[str, ...] = strings()
    rejections: tuple[str, ...] = strings()

    def check(self, dims: dict[str, int]) -> None:
        if len(self.kinds) != len(self.peers):
            raise ProtocolError(f"field 'kinds': {len(self.kinds)} kinds for "
                                f"{len(self.peers)} rows")
        if (self.counts < 0).any() or (self.peers < -1).any():
            raise ProtocolError("field 'counts': counts and peers must not be negative")


LINK_ACTIONS = ("drop", "restore")
_MAX_EVENT_CHARS = 1 << 16


def _link_robots(name: str, robots: object) -> None:
    """Reject anything but one robot id (a robot's every link) or two distinct ones."""
    if (not isinstance(robots, list) or len(robots) not in (1, 2)
            or not all(isinstance(k, int) and not isinstance(k, bool) and k > 0
                       for k in robots) or len(set(robots)) != len(robots)):
        raise ProtocolError(f"field {name!r}: expected one robot id or two different ones, "
                            f"got {robots!r}")


@dataclass(frozen=True, slots=True, eq=False)
class Control(Validated):
    """A request to the world to cut (``drop``) or give back (``restore``) radio links:
    the link of two robots, or with one id every link of that robot. A drop lasts
    ``duration`` seconds of simulated time from the timestep it applies at (0: until
    restored); a restore has none. The sender is the asking process (its id is that of
    its control key, e.g. its process id)."""

    KIND: ClassVar[str] = "control"
    run: str = scalar(str)
    sender: int = scalar(int, low=1, high=(1 << 31) - 1)
    action: str = scalar(str, choices=LINK_ACTIONS)
    robots: np.ndarray = array(*I32, shape=("R",))
    duration: float = scalar(float, low=0.0)

    def check(self, dims: dict[str, int]) -> None:
        _link_robots("robots", self.robots.tolist())
        if self.action == "restore" and self.duration:
            raise ProtocolError("field 'duration': a restore has no duration")


@dataclass(frozen=True, slots=True, eq=False)
class RunEvent(Validated):
    """One event of a run as a line of events.jsonl: a JSON object with ``kind``,
    ``time`` (s, or null), ``timestep`` (or null) and the event's own fields; ``drop``
    and ``restore`` name ``robots`` (one id: every link of that robot, or two). The
    world sends its drops, restores and rejections; the recorder every line it writes."""

    KIND: ClassVar[str] = "event"
    run: str = scalar(str)
    sender: int = scalar(int, low=0, high=0)
    record: str = scalar(str)

    def check(self, dims: dict[str, int]) -> None:
        if len(self.record) > _MAX_EVENT_CHARS:
            raise ProtocolError(f"field 'record': longer than {_MAX_EVENT_CHARS} characters")
        try:
            event = json.loads(self.record)
        except ValueError:
            raise ProtocolError("field 'record': not JSON") from None
        if not isinstance(event, dict) or not isinstance(event.get("kind"), str):
            raise ProtocolError("field 'record': expected a JSON object with a 'kind'")
        time, timestep = event.get("time"), event.get("timestep")
        if not (time is None or (isinstance(time, int | float) and not isinstance(time, bool)
                                 and math.isfinite(time))):
            raise ProtocolError(f"field 'record': time {time!r} is not a number")
        if not (timestep is None or (isinstance(timestep, int)
                                     and not isinstance(timestep, bool))):
            raise ProtocolError(f"field 'record': timestep {timestep!r} is not an integer")
        if event["kind"] in LINK_ACTIONS:
            _link_robots("record", event.get("robots"))

    def event(self) -> dict[str, Any]:
        """The event as a dict."""
        return json.loads(self.record)


@dataclass(frozen=True, slots=True, eq=False)
class Metrics(Validated):
    """The recorder's evaluation of rows of metrics.csv: robot ``robots[i]`` at timestep
    ``timesteps[i]`` has map error ``map_error[i]`` and position error ``pose_error[i]``
    (m; NaN where not known: no landmark matched, no true pose) and ``coverage[i]``
    matched landmarks."""

    KIND: ClassVar[str] = "metrics"
    run: str = scalar(str)
    sender: int = scalar(int, low=0, high=0)
    timesteps: np.ndarray = array(*I32, shape=("R",))
    robots: np.ndarray = array(*I32, shape=("R",))
    map_error: np.ndarray = array(*F64, shape=("R",), finite=False)
    pose_error: np.ndarray = array(*F64, shape=("R",), finite=False)
    coverage: np.ndarray = array(*I32, shape=("R",))

    def check(self, dims: dict[str, int]) -> None:
        for name in ("map_error", "pose_error"):
            v = getattr(self, name)
            if np.isinf(v).any() or (v < 0).any():
                raise ProtocolError(f"field {name!r}: errors are >= 0, or NaN if unknown")
        if (self.timesteps < 0).any() or (self.robots < 1).any() or (self.coverage < 0).any():
            raise ProtocolError("field 'coverage': timesteps, robots and counts are >= 0")


MESSAGE_TYPES: dict[str, type] = {
    cls.KIND: cls
    for cls in (AgentConfig, SensorData, ConsensusMsg, ConsensusCompact, ConsensusDone,
                Report, GroundTruth, WorldInfo, ProcessStats, Control, RunEvent, Metrics)
}
Message = (AgentConfig | SensorData | ConsensusMsg | ConsensusCompact | ConsensusDone
           | Report | GroundTruth | WorldInfo | ProcessStats | Control | RunEvent | Metrics)
