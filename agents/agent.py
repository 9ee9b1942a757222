"""One robot as a sans-IO state machine (Algorithms 2 and 3).

``Agent.handle(event, now)`` takes an event (bytes that arrived on a channel, a passed
deadline, a peer that left) and returns the messages to send, as bytes. It owns no
socket, thread or clock: ``now`` is passed in (it drives deadlines and the waiting
time), and an injected ``clock`` only measures compute time for the report. The same
code runs under the one-process driver and inside the networked agent process.

Per timestep: single-robot FastSLAM on the robot's own data; then, with radio
neighbours and a multi-robot method, consensus iterations: publish the particle set,
wait (up to a deadline) for every neighbour's set of the same (timestep, iteration),
and apply them all at once in a fixed order (descending signal strength, then id). A
neighbour that misses a deadline, or has finished the timestep without us (its report
came first), is not waited for again in that timestep. An agent behind the world (newer
sensor data has come: real-time mode) ends the consensus with the iteration at hand.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from enum import Enum

import numpy as np

from agents.compact import CompactCodec
from agents.consensus import (
    NeighbourView,
    add_missing_landmarks,
    align_labels,
    consistent,
    fuse_landmarks,
    metropolis_weights,
    pose_covariance,
    posterior_consensus_poses,
    posterior_consensus_weights,
    rank_pairing,
    state_change,
    weight_consensus_weights,
)
from agents.duplicates import CoSeen, find_duplicates, merge_labels, scan_matches
from agents.fastslam import FilterParams, resample_if_needed, slam_step
from agents.frames import (
    TABLE_COV,
    FrameTable,
    PointEvidence,
    TransformEvidence,
    detection_transform,
    fuse_transform,
)
from agents.global_association import (
    best_labels,
    best_map,
    duplicate_slots,
    relabel,
    unify,
    unshared,
)
from agents.jcbb import jcbb
from agents.mixture import landmark_mixture_covs, pose_mixture_cov
from agents.particles import ParticleSet
from agents.registration import register
from agents.se2 import compose, inverse, mean_pose, pose_from_detection, wrap_angle
from protocol import (
    AgentConfig,
    ConsensusCompact,
    ConsensusDone,
    ConsensusMsg,
    ProtocolError,
    Report,
    SensorData,
    decode,
    encode,
)
from protocol.messages import frame_id, unchecked

# Unknown association: a landmark is handed to neighbours once its existence count
# reaches this, so that tentative (possibly spurious) landmarks stay local until
# confirmed: three sightings where a sighting counts 1 (detect_prob 2/3 or more), two at
# 0.5, one at 0.4 or less, where it counts 3 or more (see the README on Dataset 6).
SHARE_MIN_COUNT = 3

# Duplicate landmarks (unknown association): two estimates within the map gate of each
# other, under their covariances plus a floor for the error that FastSLAM's
# pose-conditional covariances leave out, and never seen in one scan, are merged. Pairs
# seen in one scan are recorded up to a radius, beyond which none is merged. Both scale
# with the sensor's range noise (in its standard deviations), as the error does.
MERGE_FLOOR_SIGMAS = 0.5
MERGE_RADIUS_SIGMAS = 5.0

# The spread of a common shift (in the sensor's range standard deviations) and turn (rad)
# of a neighbour's map against ours in one frame, for the joint test of association.
FRAME_SHIFT_SIGMAS = 1.0
FRAME_TURN = np.deg2rad(2.0)

# Landmarks that each of two robots in one frame must hold and the other lack before
# their maps are registered again (they met again after time apart).
REVISIT_MIN_LANDMARKS = 8

# The key of the random stream of map registration (the filter's has none).
REGISTRATION_STREAM = 1

# Reasons of rejected messages a report carries at most (all are counted): a flood of
# bad messages must not make the report too large to send.
MAX_REASONS = 100

# Variance standing for "not measured" (a heading a detection does not give).
UNKNOWN_VARIANCE = 1e6

SENSE = "sense"
CONSENSUS = "consensus"
REPORT = "report"


@dataclass(frozen=True, slots=True)
class Received:
    """Bytes that arrived on ``channel`` under the key of robot ``sender`` (0: world)."""

    channel: str
    sender: int
    payload: bytes


@dataclass(frozen=True, slots=True)
class Deadline:
    """The wait for neighbours is over (the caller's clock passed ``Agent.deadline``, or
    the caller knows nothing more will come): go on with the messages that came."""


@dataclass(frozen=True, slots=True)
class PeerLeft:
    """Robot ``robot`` is gone (its liveliness token vanished): do not wait for it."""

    robot: int


@dataclass(frozen=True, slots=True)
class PeerJoined:
    """Robot ``robot`` is there (its liveliness token appeared): after a ``PeerLeft`` it
    is a fresh start of that robot, to be waited for again."""

    robot: int


@dataclass(frozen=True, slots=True)
class PeerFinished:
    """Robot ``robot`` has finished timestep ``t`` (its report of t came, after every
    message it sent of t): whatever it sent of t, and of any timestep before, is in, so
    it is not waited for there. The networked shell says so when the agent still waits
    for it, once it has handed over every message it holds: a neighbour that is ahead
    (in real-time mode) costs no deadline."""

    robot: int
    t: int


@dataclass(frozen=True, slots=True)
class NewerData:
    """The world has published this robot's sensor data of timestep ``t`` (the shell
    still holds it). Working on an earlier timestep, the agent is behind the world (in
    real-time mode): it ends that timestep's consensus with the iteration at hand, so
    that it catches up instead of falling further behind. In lock-step the world
    publishes t only once every agent has finished t - 1 (or its step deadline has
    passed), so this does not cut a consensus short there."""

    t: int


Event = Received | Deadline | PeerLeft | PeerJoined | PeerFinished | NewerData


@dataclass(frozen=True, slots=True)
class Send:
    """Bytes to publish on ``channel``; ``to`` are the robots meant to receive them."""

    channel: str
    payload: bytes
    to: tuple[int, ...] = ()


class Phase(Enum):
    IDLE = "idle"  # waiting for the next timestep's sensor data
    ITERATING = "iterating"  # waiting for neighbours' messages of (t, iteration)


@dataclass(slots=True)
class Traffic:
    """Robot-to-robot bytes and messages of one timestep, per peer."""

    sent: dict[int, int] = field(default_factory=dict)
    recv: dict[int, int] = field(default_factory=dict)
    msgs_sent: int = 0
    msgs_recv: int = 0

    def add_sent(self, peers: tuple[int, ...], size: int) -> None:
        for p in peers:
            self.sent[p] = self.sent.get(p, 0) + size
        self.msgs_sent += len(peers)

    def add_recv(self, peer: int, size: int) -> None:
        self.recv[peer] = self.recv.get(peer, 0) + size
        self.msgs_recv += 1


@dataclass(slots=True)
class Step:
    """What the agent knows about the timestep it is working on."""

    sense: SensorData
    neighbours: list[int]  # in processing order: descending strength, then id
    strength: dict[int, float]
    iteration: int = 0
    deadline: float = float("inf")
    wait_start: float = 0.0
    wait_s: float = 0.0
    fused: bool = False
    updates: int = 0
    last_change: float = -1.0  # own change at the last iteration (-1: none yet)
    pairing: dict[int, np.ndarray] = field(default_factory=dict)
    # Per peer: (our labels, its paired labels, their alignment); labels rarely change
    # between iterations, so the alignment is reused while both stay the same.
    aligned: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=dict)
    last: dict[int, ConsensusMsg] = field(default_factory=dict)  # newest state per peer
    done_at: dict[int, int] = field(default_factory=dict)  # peer -> its last iteration
    types: dict[int, int] = field(default_factory=dict)  # communication type per peer
    # Peers whose detection of us has moved our pose this timestep: a detection is one
    # measurement, used once; iterating on it would let inconsistent detections drag a
    # pair of robots along together.
    pose_fused: set[int] = field(default_factory=set)
    detected: set[int] = field(default_factory=set)  # peers whose detections were used
    # Peers that missed a deadline of this timestep (hung, or cut off while their token
    # is still seen), or that finished it without us (``PeerFinished``): their messages
    # are used if they come, but not waited for again until the next timestep, so that
    # a silent peer costs one deadline, not one per iteration.
    missed: set[int] = field(default_factory=set)
    # The most of the best particle's landmarks that one iteration left unfused, as
    # inconsistent with a neighbour's estimates of them (unknown association).
    unfused: int = 0
    revisits: int = 0  # registrations of two maps in one frame that moved the association
    # Per peer: (the alignment tested, it with the inconsistent slots unaligned, their
    # count in the best particle).
    consistent: dict[int, tuple[np.ndarray, np.ndarray, int]] = field(default_factory=dict)


def detection_covariance(det: np.ndarray, detector_heading: float,
                         cfg: AgentConfig) -> np.ndarray:
    """Covariance of the pose a detection gives of the detected robot, from the range,
    bearing and heading noise (the detector's own uncertainty is added separately).

    det : shape (3,) range, bearing, relative heading  ->  shape (3, 3)
    """
    a = detector_heading + det[1]
    J = np.array([[np.cos(a), -det[0] * np.sin(a)], [np.sin(a), det[0] * np.cos(a)]])
    cov = np.zeros((3, 3))
    cov[:2, :2] = J @ np.diag([cfg.detect_sigma_range**2, cfg.detect_sigma_bearing**2]) @ J.T
    cov[2, 2] = cfg.detect_sigma_heading**2
    return cov


class Agent:
    """A robot's filter and consensus protocol; see the module docstring."""

    def __init__(self, config: AgentConfig, deadline_s: float = 2.0,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        self.config = config
        self.robot = config.robot
        self.params = FilterParams.from_config(config)
        self.rng = np.random.default_rng(np.random.SeedSequence([config.seed, config.robot]))
        self.ps = ParticleSet.empty(config.particles)
        self.frame = config.robot
        self.T_own = np.zeros(3)  # own start frame expressed in the current frame
        self.frames = FrameTable()
        # Detection-based estimates of other frames in ours, gathered until good enough.
        self._evidence: dict[int, TransformEvidence] = {}
        self._points: dict[int, PointEvidence] = {}
        self.phase = Phase.IDLE
        self.deadline_s = deadline_s
        self._clock = clock
        self._queue: deque[SensorData] = deque()
        self._last_t = -1  # newest timestep queued
        self._newest = -1  # newest timestep the world has published, as far as we know
        self._finished_t = -1  # newest timestep done
        self._step: Step | None = None
        self._inbox: dict[tuple[int, int, int], ConsensusMsg] = {}  # (t, sender, it)
        self._done: dict[tuple[int, int], int] = {}  # (t, sender) -> iteration
        self._traffic: dict[int, Traffic] = {}
        self._rejections: list[str] = []  # the first MAX_REASONS of this timestep
        self._rejected = 0
        self._compute_s = 0.0
        self._mark = 0.0
        self.left: set[int] = set()
        self._codec = CompactCodec(config.robot, self.params.kernels)
        sigma_range = float(np.sqrt(self.params.R[0, 0]))
        self._merge_floor = MERGE_FLOOR_SIGMAS * sigma_range
        self._coseen = CoSeen(MERGE_RADIUS_SIGMAS * sigma_range)
        self._reach = self.params.sensor_range + 5.0 * sigma_range  # what a scan can see
        # How far two robots' maps in one frame may sit apart as a whole (they were joined
        # by a transform with an error, and drift apart while the robots are apart).
        self._frame_cov = np.diag([(FRAME_SHIFT_SIGMAS * sigma_range) ** 2] * 2
                                  + [FRAME_TURN**2])
        # Registration's own stream, so that it leaves the filter's draws as they are.
        self._reg_rng = np.random.default_rng(
            np.random.SeedSequence([config.seed, config.robot, REGISTRATION_STREAM]))
        # Labels that are now other labels (a merge of duplicates, or the min-consensus of
        # labels), so that a neighbour still sending the old one is understood; values
        # are never keys.
        self._alias: dict[int, int] = {}
        self._alias_sorted: tuple[np.ndarray, np.ndarray] | None = None  # keys, values
        self._renames = 0  # calls of _renamed so far
        # Per sender: (renames then, its labels, them aliased), see _aliased.
        self._alias_cache: dict[int, tuple[int, np.ndarray, np.ndarray]] = {}

    @property
    def deadline(self) -> float | None:
        """When the agent's wait should end (then send it ``Deadline``), or None."""
        return self._step.deadline if self.phase is Phase.ITERATING and self._step else None

    @property
    def timestep(self) -> int:
        """The timestep being worked on, or the last finished one."""
        return self._step.sense.t if self._step else self._last_t

    @property
    def iteration(self) -> int:
        """The consensus iteration whose messages the agent waits for (0 when idle)."""
        return self._step.iteration if self.phase is Phase.ITERATING and self._step else 0

    @property
    def waiting_for(self) -> list[int]:
        """The neighbours whose message of the current iteration is still to come."""
        step = self._step
        return self._expected(step) if self.phase is Phase.ITERATING and step else []

    # --- events -------------------------------------------------------------------------

    def handle(self, event: Event, now: float) -> list[Send]:
        """Feed one event; return what to send."""
        self._mark = self._clock()
        out: list[Send] = []
        if isinstance(event, Received):
            if event.channel == SENSE:
                self._on_sense(event, now, out)
            elif event.channel == CONSENSUS:
                self._on_consensus(event, now, out)
            else:
                self._reject(event.sender, f"unknown channel {event.channel!r}")
        elif isinstance(event, PeerLeft):
            self.left.add(event.robot)
            self._advance(now, out)
        elif isinstance(event, PeerJoined):
            if event.robot in self.left:
                self.left.discard(event.robot)
                self._codec.forget(event.robot)  # what it held of ours died with it
        elif isinstance(event, NewerData):
            self._newest = max(self._newest, event.t)
        elif isinstance(event, PeerFinished):
            step = self._step
            if self.phase is Phase.ITERATING and step and step.sense.t <= event.t:
                step.missed.add(event.robot)  # nothing more of it will come this timestep
                self._advance(now, out)
        else:
            self._advance(now, out, force=True)
        self._compute_s += self._clock() - self._mark
        return out

    def _reject(self, sender: int | str, reason: str) -> None:
        self._rejected += 1
        if len(self._rejections) < MAX_REASONS:
            self._rejections.append(f"{sender}: {reason}")

    def _on_sense(self, ev: Received, now: float, out: list[Send]) -> None:
        try:
            msg = decode(ev.payload, expect=SensorData)
        except ProtocolError as err:
            self._reject("world", str(err))
            return
        if msg.run != self.config.run or msg.robot != self.robot:
            self._reject("world", f"sensor data for run {msg.run!r} robot {msg.robot}")
            return
        if msg.t <= self._last_t:
            self._reject("world", f"timestep {msg.t} is not after {self._last_t}")
            return
        if self._last_t < 0:  # the first data: our frame starts here
            self.frame = frame_id(self.robot, msg.t)
        self._last_t = msg.t
        self._queue.append(msg)
        if self.phase is Phase.IDLE:
            self._start_next(now, out)

    def _on_consensus(self, ev: Received, now: float, out: list[Send]) -> None:
        current = self._finished_t + 1
        try:
            msg = decode(ev.payload)
            if not isinstance(msg, ConsensusMsg | ConsensusCompact | ConsensusDone):
                raise ProtocolError(f"unexpected message kind {msg.KIND!r}")
            if msg.sender != ev.sender:
                raise ProtocolError(f"sender id {msg.sender} does not match its key "
                                    f"({ev.sender})")
            if msg.run != self.config.run:
                raise ProtocolError(f"message of run {msg.run!r}")
            if isinstance(msg, ConsensusCompact):  # rebuilt even if late: a future base
                msg = self._codec.incoming(msg)
        except ProtocolError as err:
            self._traffic_at(current).add_recv(ev.sender, len(ev.payload))
            self._reject(ev.sender, str(err))
            return
        self._traffic_at(max(msg.t, current)).add_recv(ev.sender, len(ev.payload))
        if msg.t < current:
            return  # late: that timestep is over
        if isinstance(msg, ConsensusDone):
            self._done[(msg.t, msg.sender)] = msg.iteration
        else:
            self._inbox[(msg.t, msg.sender, msg.iteration)] = msg
        self._advance(now, out)

    def _traffic_at(self, t: int) -> Traffic:
        return self._traffic.setdefault(t, Traffic())

    # --- one timestep -------------------------------------------------------------------

    def _start_next(self, now: float, out: list[Send]) -> None:
        while self.phase is Phase.IDLE and self._queue:
            sense = self._queue.popleft()
            self._slam_step(sense)
            order = sorted(zip(sense.nbr_strength.tolist(), sense.nbr_ids.tolist(),
                               strict=True), key=lambda p: (-p[0], p[1]))
            neighbours = [j for _, j in order]
            self._step = Step(sense, neighbours, {j: s for s, j in order})
            if self.config.method == "single" or not neighbours:
                self._finish(out)
                continue
            self.phase = Phase.ITERATING
            self._send_state(now, out)
            self._advance(now, out)

    def _slam_step(self, sense: SensorData) -> None:
        """Single-robot FastSLAM: predict, observe, resample (Algorithm 2, line 3)."""
        # Controls are in the robot's body frame, so prediction works in any frame.
        slam_step(self.ps, sense.dts, sense.controls, sense.obs, sense.obs_ids, self.params,
                  self.rng, self.robot, sense.t)
        if not self.params.known:
            self._merge_duplicates(sense)

    def _merge_duplicates(self, sense: SensorData) -> None:
        """Record which landmarks this scan saw together, then merge the best map's
        duplicates in every particle."""
        means, covs, labels = best_map(self.ps)
        seen = scan_matches(self.ps.poses[self.ps.best()], means, covs, sense.obs,
                            self.params.R, self.params.gate_known, self._reach)
        self._coseen.add_scan(labels[seen], means[seen])
        pairs = find_duplicates(means, covs, labels, self._coseen, self.config.map_gate,
                                self._merge_floor)
        if pairs.size:
            merge_labels(self.ps, pairs)
            self._renamed(pairs[:, 1], pairs[:, 0])

    def _renamed(self, old: np.ndarray, new: np.ndarray) -> None:
        """Our label old[j] is now new[j]: keep the record of scans and the aliases."""
        if old.size == 0:
            return
        self._coseen.relabel(old, new)
        self._alias_sorted = None
        self._renames += 1
        for a, b in zip(old.tolist(), new.tolist(), strict=True):
            b = self._alias.get(b, b)
            if a == b:
                continue
            for k, v in self._alias.items():
                if v == a:
                    self._alias[k] = b
            self._alias[a] = b

    def _aliased(self, labels: np.ndarray, sender: int) -> np.ndarray:
        """A neighbour's labels with our aliases applied (a slot whose label then occurs
        twice in its particle is dropped). A neighbour's labels rarely change from one
        iteration to the next: the last answer per sender is reused while they and our
        aliases stay the same."""
        cached = self._alias_cache.get(sender)
        if (cached is not None and cached[0] == self._renames
                and np.array_equal(cached[1], labels)):
            return cached[2]
        out = self._apply_aliases(labels)
        self._alias_cache[sender] = (self._renames, labels.copy(), out)
        return out

    def _apply_aliases(self, labels: np.ndarray) -> np.ndarray:
        if self._alias_sorted is None:
            if not self._alias:
                return labels
            old = np.array(sorted(self._alias), dtype=np.int64)
            self._alias_sorted = old, np.array([self._alias[k] for k in old.tolist()],
                                               dtype=np.int64)
        old, new = self._alias_sorted
        pos = np.searchsorted(old, labels).clip(0, old.size - 1)
        hit = old[pos] == labels
        if not hit.any():  # the usual case: the neighbour renamed them too
            return labels
        out = np.where(hit, new[pos], labels)
        return np.where(duplicate_slots(out), -1, out)

    @property
    def _iterations(self) -> int:
        return 1 if self.config.method == "no-consensus" else self.config.iterations

    def _send_state(self, now: float, out: list[Send]) -> None:
        step = self._step
        assert step is not None
        step.iteration += 1
        step.wait_start = now
        step.deadline = now + self.deadline_s
        ps, w = self.ps, self.ps.width
        frm, to, Ts = self.frames.arrays()
        sense = step.sense
        msg = unchecked(
            ConsensusMsg,
            run=self.config.run, sender=self.robot, t=sense.t, iteration=step.iteration,
            frame=self.frame, degree=len(step.neighbours),
            change=step.last_change,
            log_w=ps.log_w, poses=ps.poses, means=ps.means[:, :w], covs=ps.covs[:, :w],
            labels=ps.labels[:, :w], counts=ps.counts[:, :w],
            det_ids=sense.det_ids, det=sense.det, det_has_heading=sense.det_has_heading,
            frame_from=frm, frame_to=to, frame_T=Ts)
        if self.config.encoding == "compact":
            t = sense.t
            receivers = [j for j in step.neighbours
                         if j not in self.left and self._done.get((t, j), step.iteration) >=
                         step.iteration]
            self._publish(CONSENSUS, encode(self._codec.outgoing(msg, ps, receivers)),
                          tuple(step.neighbours), out)
        else:
            self._publish(CONSENSUS, encode(msg), tuple(step.neighbours), out)

    def _publish(self, channel: str, payload: bytes, to: tuple[int, ...],
                 out: list[Send]) -> None:
        assert self._step is not None
        self._traffic_at(self._step.sense.t).add_sent(to, len(payload))
        out.append(Send(channel, payload, to))

    def _expected(self, step: Step) -> list[int]:
        """Neighbours whose message of the current iteration is still to come."""
        t, it = step.sense.t, step.iteration
        return [j for j in step.neighbours
                if j not in self.left and j not in step.missed
                and self._done.get((t, j), it) >= it and (t, j, it) not in self._inbox]

    def _advance(self, now: float, out: list[Send], force: bool = False) -> None:
        while self.phase is Phase.ITERATING:
            step = self._step
            assert step is not None
            expected = self._expected(step)
            if expected and not force:
                return
            if force:  # who missed the deadline is not waited for again in this timestep
                step.missed.update(expected)
            force = False
            step.wait_s += max(0.0, now - step.wait_start)
            if self._iterate(step):
                if step.iteration < self._iterations:
                    self._publish(CONSENSUS, encode(ConsensusDone(
                        run=self.config.run, sender=self.robot, t=step.sense.t,
                        iteration=step.iteration)), tuple(step.neighbours), out)
                self._finish(out)
                self._start_next(now, out)
                return
            self._send_state(now, out)

    def _messages(self, step: Step) -> list[ConsensusMsg]:
        """This iteration's neighbour states, in processing order (a neighbour that
        stopped iterating contributes the last state it sent)."""
        t, it = step.sense.t, step.iteration
        msgs = []
        for j in step.neighbours:
            m = self._inbox.pop((t, j, it), None)
            if m is not None:
                step.last[j] = m
            elif self._done.get((t, j), it) < it and j in step.last:
                m = step.last[j]
            if m is not None:
                msgs.append(m)
        return msgs

    def _iterate(self, step: Step) -> bool:
        """Apply one consensus iteration; return True when the loop is over."""
        msgs = self._messages(step)
        for m in msgs:
            self.frames.merge(m.frame_from, m.frame_to, m.frame_T)
            if step.iteration == 1 or m.sender not in step.types:
                step.types[m.sender] = self._comm_type(step, m)
        before = self.ps.copy()
        if self._agree_frame(step, msgs):
            change = float("inf")
        else:
            same = [m for m in msgs if m.frame == self.frame]
            if same:
                self._fuse(step, same)
                step.fused = True
            change = state_change(before, self.ps, self.params.kernels)
        step.updates = step.iteration
        step.last_change = change if np.isfinite(change) else -1.0
        if step.iteration >= self._iterations:
            return True
        if max(self._last_t, self._newest) > step.sense.t:  # behind the world: catch up
            return True
        tol = self.config.tolerance
        return bool(msgs) and change <= tol and all(0.0 <= m.change <= tol for m in msgs)

    # --- frames -------------------------------------------------------------------------

    def _detection_of(self, det_ids: np.ndarray, det: np.ndarray, has_heading: np.ndarray,
                      robot: int) -> tuple[np.ndarray, bool] | None:
        """A detection of ``robot`` (one with heading if there is one): (range, bearing,
        heading) and whether the heading was measured."""
        if not det_ids.size:
            return None
        hit = np.nonzero(det_ids == robot)[0]
        if not hit.size:
            return None
        with_heading = hit[has_heading[hit]]
        i = with_heading[0] if with_heading.size else hit[0]
        return det[i], bool(has_heading[i])

    def _pose_detections(self, mine: tuple[np.ndarray, bool] | None,
                         theirs: tuple[np.ndarray, bool] | None
                         ) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray] | None:
        """Detections that fix the relative pose, and their noise: those with a measured
        heading; or, with none, a mutual pair whose two bearings give the relative
        heading (th' - th = b - b' + pi). None when only headingless one-way ones exist.
        """
        c = self.config
        noise = np.array([c.detect_sigma_range, c.detect_sigma_bearing, c.detect_sigma_heading])
        full = [d[0] if d is not None and d[1] else None for d in (mine, theirs)]
        if full[0] is not None or full[1] is not None:
            return full[0], full[1], np.diag(noise**2)
        if mine is None or theirs is None:
            return None
        h = wrap_angle(mine[0][1] - theirs[0][1] + np.pi)
        noise[2] = np.sqrt(2.0) * c.detect_sigma_bearing
        return (np.array([mine[0][0], mine[0][1], h]), np.array([theirs[0][0], theirs[0][1], -h]),
                np.diag(noise**2))

    def _add_point(self, points: PointEvidence, my_pose: np.ndarray, my_cov: np.ndarray,
                   their_pose: np.ndarray, their_cov: np.ndarray,
                   mine: tuple[np.ndarray, bool] | None,
                   theirs: tuple[np.ndarray, bool] | None) -> None:
        """Pair, for each headingless detection, the detected robot's position in both
        frames: from the detector's pose and the range and bearing, and from the detected
        robot's own estimate."""
        for det, (p_pose, p_cov), (q_pose, q_cov), flip in (
                (mine, (my_pose, my_cov), (their_pose, their_cov), False),
                (theirs, (their_pose, their_cov), (my_pose, my_cov), True)):
            if det is None:
                continue
            seen = compose(p_pose, pose_from_detection(det[0]))[:2]
            seen_cov = detection_covariance(det[0], p_pose[2], self.config)[:2, :2]
            # The detector's heading uncertainty swings the point round it.
            lever = np.array([-(seen[1] - p_pose[1]), seen[0] - p_pose[0]])
            seen_cov = seen_cov + p_cov[:2, :2] + p_cov[2, 2] * np.outer(lever, lever)
            other, other_cov = q_pose[:2], q_cov[:2, :2]
            if flip:  # their detection of me: the point is mine (p), seen in theirs (q)
                points.add(other, seen, other_cov, seen_cov)
            else:
                points.add(seen, other, seen_cov, other_cov)

    def _comm_type(self, step: Step, m: ConsensusMsg) -> int:
        mine = bool((step.sense.det_ids == m.sender).any())
        theirs = bool((m.det_ids == self.robot).any())
        return 1 if mine and theirs else 2 if mine or theirs else 3

    def _agree_frame(self, step: Step, msgs: list[ConsensusMsg]) -> bool:
        """Adopt the lowest frame among neighbours to which a transform is known well
        enough (min-consensus, (9)); return True if the frame changed.

        A detection adds to the evidence about the neighbour's frame (once per timestep);
        the frame is adopted when that evidence is ready, or at once when the frame table
        already links the two frames (communication type 3)."""
        best: tuple[int, tuple[np.ndarray, np.ndarray], ConsensusMsg] | None = None
        mine_now: tuple[np.ndarray, np.ndarray] | None = None  # own pose and spread, if needed
        for m in msgs:
            if m.frame >= self.frame or (best is not None and m.frame >= best[0]):
                continue
            mine = self._detection_of(step.sense.det_ids, step.sense.det,
                                      step.sense.det_has_heading, m.sender)
            theirs = self._detection_of(m.det_ids, m.det, m.det_has_heading, self.robot)
            estimate: tuple[np.ndarray, np.ndarray] | None = None
            known = self.frames.find(m.frame, self.frame)
            if known is not None:
                estimate = (known, TABLE_COV)
            elif (mine is not None or theirs is not None) and m.sender not in step.detected:
                step.detected.add(m.sender)
                if mine_now is None:
                    my_w = self.ps.weights()
                    mine_now = (mean_pose(self.ps.poses, my_w),
                                pose_covariance(self.ps.poses, my_w))
                my_pose, my_cov = mine_now
                w = np.exp(m.log_w - m.log_w.max())
                w /= w.sum()
                their_pose, their_cov = mean_pose(m.poses, w), pose_covariance(m.poses, w)
                dets = self._pose_detections(mine, theirs)
                if dets is not None:
                    found = detection_transform(my_pose, my_cov, their_pose, their_cov, *dets)
                    assert found is not None
                    evidence = self._evidence.get(m.frame)
                    if evidence is None:
                        evidence = self._evidence[m.frame] = TransformEvidence(*found)
                    else:
                        evidence.add(*found)
                    if evidence.ready():
                        estimate = evidence.estimate()
                else:
                    points = self._points.setdefault(m.frame, PointEvidence())
                    self._add_point(points, my_pose, my_cov, their_pose, their_cov,
                                    mine, theirs)
                    if points.ready():
                        estimate = points.estimate()
            if estimate is not None:
                best = (m.frame, estimate, m)
        if best is None:
            return False
        frame, (T0, P0), m = best
        b = int(np.argmax(m.log_w))
        used = m.labels[b] >= 0
        theirs = (np.asarray(m.means[b, used], float), np.asarray(m.covs[b, used], float),
                  m.labels[b, used])
        T = None
        if not self.params.known:  # the maps' own registration, where they are confident
            sure = m.counts[b, used] >= SHARE_MIN_COUNT
            T = self._registered(theirs[0][sure], theirs[1][sure], (T0, P0))
        if T is None:
            T = fuse_transform(T0, P0, best_map(self.ps), theirs, self.params.known,
                               self.config.map_gate, self.config.frame_margin,
                               compiled=self.params.kernels)
        mine_in_theirs = inverse(T)
        self.ps.transform(mine_in_theirs)
        self.frames.add(self.frame, frame, mine_in_theirs)
        self.T_own = compose(mine_in_theirs, self.T_own)
        self.frame = frame
        self._evidence.clear()  # it was about frames in our old frame
        self._points.clear()
        return True

    def _registered(self, means: np.ndarray, covs: np.ndarray,
                    prior: tuple[np.ndarray, np.ndarray]) -> np.ndarray | None:
        """The neighbour's frame in ours from registering its best map (``means``,
        ``covs``, in its frame) with ours, fused with the detections' estimate
        ``prior``; None when the maps do not fix it confidently or contradict the
        detections. Only confirmed landmarks take part, each with the floor added to
        its covariance, as in every comparison of two maps."""
        mine, mine_covs, _ = self._confirmed_map()
        floor = self._merge_floor**2 * np.eye(2)
        reg = register(mine, mine_covs + floor, means, covs + floor, prior, self._reg_rng,
                       gate=self.config.map_gate)
        # One that contradicts the detections is not taken: maps alike in two places
        # can register confidently and wrongly.
        return None if reg is None or not reg.prior_used else reg.T

    def _confirmed_map(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The best particle's landmarks whose existence count has reached the share
        threshold: means (M, 2), covs (M, 2, 2), labels (M,)."""
        b = self.ps.best()
        keep = (self.ps.labels[b] >= 0) & (self.ps.counts[b] >= SHARE_MIN_COUNT)
        return self.ps.means[b, keep], self.ps.covs[b, keep], self.ps.labels[b, keep]

    # --- fusion -------------------------------------------------------------------------

    def _fuse(self, step: Step, msgs: list[ConsensusMsg]) -> None:
        self_w, ws = metropolis_weights(len(step.neighbours),
                                        np.array([m.degree for m in msgs]))
        self_w = 1.0 - ws.sum()
        mine = None if self.params.known else best_labels(self.ps)
        renames = self._renames
        associated = []
        for m in msgs:
            labels = m.labels
            if mine is not None:
                labels, unified = self._associate(step, m, mine)
                if unified:  # our labels may have changed, and the best map's with them
                    mine = best_labels(self.ps)
            associated.append(labels)
        if mine is not None and self._renames != renames:
            # Our labels were renamed meanwhile: in the earlier neighbours' labels too.
            associated = [self._aliased(labels, m.sender)
                          for m, labels in zip(msgs, associated, strict=True)]
        # Views once every association is done: an alignment made before our labels
        # changed would let a landmark we hold under a new label be copied in again.
        views = [self._view(step, m, float(w), labels)
                 for m, w, labels in zip(msgs, ws, associated, strict=True)]
        method = self.config.method
        ps = self.ps
        fusing = views
        if mine is not None:  # unknown association: fuse only what agrees with ours
            checked = [self._consistent(step, v) for v in views]
            fusing = [v for v, _ in checked]
            step.unfused = max(step.unfused, sum(n for _, n in checked))
        if method == "weight":
            log_w = weight_consensus_weights(ps, views, self_w)
            fuse_landmarks(ps, fusing, self_w, self.params.kernels)
            ps.log_w = log_w
        elif method == "posterior":
            log_w = posterior_consensus_weights(ps, views, self_w)
            poses = posterior_consensus_poses(ps, views, self_w)
            fuse_landmarks(ps, fusing, self_w, self.params.kernels)
            ps.log_w, ps.poses = log_w, poses
        if self.params.known:
            add_missing_landmarks(ps, views, compiled=self.params.kernels)
        else:
            add_missing_landmarks(ps, views, SHARE_MIN_COUNT, self.config.map_gate,
                                  self.params.kernels, self._merge_floor)

    def _consistent(self, step: Step, view: NeighbourView) -> tuple[NeighbourView, int]:
        """``consistent`` of a view, tested again only when its alignment changed (an
        estimate that agreed at the first iteration agrees at the next: fusion brings
        the two nearer)."""
        cached = step.consistent.get(view.robot)
        if cached is not None and cached[0] is view.align:
            return replace(view, align=cached[1]), cached[2]
        checked, off = consistent(self.ps, view, self.config.map_gate, self._merge_floor)
        step.consistent[view.robot] = (view.align, checked.align, off)
        return checked, off

    def _associate(self, step: Step, m: ConsensusMsg, mine: np.ndarray
                   ) -> tuple[np.ndarray, bool]:
        """Global data association (20)-(22) of our best map (its labels ``mine``:
        ``best_labels``) with the neighbour's: pairs take the smaller label on both
        sides. Returns the neighbour's labels so relabelled, and whether any pair was
        found (then ours may have changed too)."""
        labels = self._aliased(m.labels, m.sender)
        b = int(np.argmax(m.log_w))
        used = labels[b] >= 0
        theirs = labels[b, used]
        ours_only, theirs_only = unshared(mine, theirs, self.params.kernels)
        if not (ours_only.size and theirs_only.size):  # no candidates (most iterations)
            return labels, False
        means, covs, ours = best_map(self.ps)  # ``mine`` are its labels
        means, covs = means[ours_only], covs[ours_only] + self._merge_floor**2 * np.eye(2)
        their_means = np.asarray(m.means[b, used][theirs_only], float)
        their_covs = np.asarray(m.covs[b, used][theirs_only], float)
        # How our two maps sit in the common frame: as the frame says, give or take a
        # shift or turn of them all together; or, where both hold enough landmarks the
        # other lacks (robots meeting again after time apart), as those landmarks'
        # registration says, which revisits the transform the frame was joined with.
        T, P_T = np.zeros(3), self._frame_cov
        if min(ours_only.size, theirs_only.size) >= REVISIT_MIN_LANDMARKS:
            mine_sure = self.ps.counts[self.ps.best()][self.ps.labels[self.ps.best()] >= 0]
            sure_p = mine_sure[ours_only] >= SHARE_MIN_COUNT
            sure_q = m.counts[b, used][theirs_only] >= SHARE_MIN_COUNT
            reg = register(means[sure_p], covs[sure_p], their_means[sure_q],
                           their_covs[sure_q], (T, P_T), self._reg_rng,
                           gate=self.config.map_gate)
            if reg is not None and reg.prior_used:  # within how far the maps may sit apart
                T, P_T = reg.T, reg.cov
                step.revisits += 1
        # Jointly compatible pairs under that, with the floor for the error the
        # covariances leave out, as for duplicates.
        ia, ib = jcbb(means, covs, their_means, their_covs, T, P_T)
        pairs = np.stack([ours[ours_only[ia]], theirs[theirs_only[ib]]], axis=1)
        if not pairs.size:
            return labels, False
        unify(self.ps, pairs)
        target = pairs.min(axis=1)
        mine_changed = pairs[:, 0] != target
        self._renamed(pairs[mine_changed, 0], target[mine_changed])
        change = pairs[:, 1] != target
        labels = relabel(labels, pairs[change, 1], target[change])
        return np.where(duplicate_slots(labels), -1, labels), True

    def _view(self, step: Step, m: ConsensusMsg, weight: float, labels: np.ndarray
              ) -> NeighbourView:
        """What fusion needs of neighbour message ``m`` (its labels as associated)."""
        pair = step.pairing.get(m.sender)
        if pair is None or pair.shape[0] != self.ps.n:
            pair = step.pairing[m.sender] = rank_pairing(self.ps.log_w, m.log_w)
        theirs = labels[pair]
        cached = step.aligned.get(m.sender)
        if (cached is not None and np.array_equal(cached[0], self.ps.labels)
                and np.array_equal(cached[1], theirs)):
            align = cached[2]
        else:
            align = align_labels(self.ps.labels, theirs, self.params.kernels)
            step.aligned[m.sender] = (self.ps.labels.copy(), theirs, align)
        found = self._detection_of(m.det_ids, m.det, m.det_has_heading, self.robot)
        pose_of_me = pose_of_me_cov = None
        if found is not None and m.sender not in step.pose_fused:
            step.pose_fused.add(m.sender)
            det, has_heading = found
            pose_of_me = compose(m.poses[pair], pose_from_detection(det))
            their_w = np.exp(m.log_w - m.log_w.max())
            heading = mean_pose(m.poses, their_w / their_w.sum())[2]
            pose_of_me_cov = (pose_covariance(pose_of_me, self.ps.weights())
                              + detection_covariance(det, heading, self.config))
            if not has_heading:  # a position fix only: the heading stays ours
                pose_of_me[:, 2] = self.ps.poses[:, 2]
                pose_of_me_cov[2, :] = pose_of_me_cov[:, 2] = 0.0
                pose_of_me_cov[2, 2] = UNKNOWN_VARIANCE
        return NeighbourView(m.sender, weight, m.log_w, m.poses, np.asarray(m.means, float),
                             np.asarray(m.covs, float), labels, m.counts, pair, align,
                             pose_of_me, pose_of_me_cov)

    # --- the end of a timestep ----------------------------------------------------------

    def _finish(self, out: list[Send]) -> None:
        step = self._step
        assert step is not None
        if step.fused and self.config.method == "weight":
            resample_if_needed(self.ps, self.params, self.rng, force=True)
        t = step.sense.t
        now_c = self._clock()
        self._compute_s += now_c - self._mark
        self._mark = now_c
        traffic = self._traffic.pop(t, Traffic())
        for key in [k for k in self._inbox if k[0] <= t]:
            del self._inbox[key]
        for key in [k for k in self._done if k[0] <= t]:
            del self._done[key]
        out.append(Send(REPORT, encode(self._report(step, traffic)), ()))
        self._compute_s = 0.0
        self._rejections = []
        self._rejected = 0
        self._finished_t = t
        self._step = None
        self.phase = Phase.IDLE

    def _report(self, step: Step, traffic: Traffic) -> Report:
        ps = self.ps
        b = ps.best()
        used = ps.labels[b] >= 0
        covs = ps.covs[b, used]
        weights = ps.weights()
        peers = sorted(set(traffic.sent) | set(traffic.recv))
        nbrs = step.neighbours
        return unchecked(
            Report,
            run=self.config.run, sender=self.robot, t=step.sense.t, time=step.sense.time,
            mode="multi" if step.fused else "single", frame=self.frame,
            transform=self.T_own.copy(), pose=ps.poses[b].copy(),
            map_means=ps.means[b, used].copy(),
            map_covs=np.stack([covs[:, 0, 0], covs[:, 0, 1], covs[:, 1, 1]], axis=-1),
            map_labels=ps.labels[b, used].copy(),
            nbr_ids=np.array(nbrs, dtype=np.int32),
            nbr_types=np.array([step.types.get(j, 0) for j in nbrs], dtype=np.int8),
            nbr_strength=np.array([step.strength[j] for j in nbrs], dtype=float),
            iterations=step.updates, compute_ms=self._compute_s * 1e3,
            wait_ms=step.wait_s * 1e3,
            bytes_sent=sum(traffic.sent.values()), bytes_recv=sum(traffic.recv.values()),
            msgs_sent=traffic.msgs_sent, msgs_recv=traffic.msgs_recv,
            peer_ids=np.array(peers, dtype=np.int32),
            peer_bytes_sent=np.array([traffic.sent.get(p, 0) for p in peers], dtype=np.int64),
            peer_bytes_recv=np.array([traffic.recv.get(p, 0) for p in peers], dtype=np.int64),
            rejected=self._rejected, rejections=tuple(self._rejections),
            unfused=step.unfused, revisits=step.revisits,
            pose_cov=pose_mixture_cov(ps.poses, weights, ps.poses[b]),
            map_mix_covs=landmark_mixture_covs(ps.means, ps.covs, ps.labels, weights,
                                               ps.labels[b, used], ps.means[b, used]))
