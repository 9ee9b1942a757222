"""The measurements of `cslam bench` (see cslam/bench.py): what the filter, the
consensus and the runtime cost, as medians with min and max.

Figures (JSON keys of ``run_bench``): ``filter_ms`` (one FastSLAM timestep vs particles
and landmarks), ``filter_us_per_control_step`` (FastSLAM 1.0, 100 particles, 35 landmarks, known
association, one observation every 8 control steps, averaged over a run),
``consensus_local_ms`` (one consensus iteration in one process vs particles and
neighbours), ``consensus_iteration_ms`` (25 particles, 100 landmarks, two agent
processes over Zenoh), ``bytes_per_iteration`` (one particle set, full and compact),
``codec_ms`` (ms per message to encode and decode it, full, and compact as a delta),
``compact_bytes_ratio`` (bytes per timestep, compact over full, default scenario),
``realtime_factor`` (default `cslam run`), ``scaling`` (robots -> wall seconds per
timestep of `cslam run`, lock-step, separate teams of 4: each robot's work that of the
paper world), ``scaling_growth`` (robots -> that time over the 4-robot run's, the
median of the ratios within each round of runs; linear growth is robots / 4),
``scaling_one_team`` and ``scaling_one_team_growth`` (the same, one team: maps and
neighbourhoods grow with the world) and ``scaling_apart`` (robots -> wall seconds per
timestep of each of robots / 4 separate runs of the paper scenario at once: the same
work as ``scaling`` without one shared run, so what sharing the machine costs).
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from agents import kernels
from agents.agent import CONSENSUS, SENSE, Agent, Received
from agents.compact import CompactCodec
from agents.fastslam import FilterParams, predict, slam_step
from agents.particles import ParticleSet
from agents.se2 import wrap_angle
from protocol import (
    AgentConfig,
    ConsensusCompact,
    ConsensusMsg,
    SensorData,
    decode,
    encode,
    peek,
)
from world.scenario import Scenario, load_scenario, parse_scenario
from world.simulation import World

OBSERVED = 10  # landmarks in range at the filter benchmark's map density
LANDMARKS = 100  # per particle, in the consensus benchmarks
# Scaling: the paper scenario and its tiled copies (world.tiles), as separate teams (each
# robot's work that of the paper world: what the runtime adds) and as one team.
TEAMS = {4: "paper", 8: "teams8", 16: "teams16", 32: "teams32"}
ONE_TEAM = {4: "paper", 8: "tiles8", 16: "tiles16", 32: "tiles32"}


def stats(values: list[float]) -> dict[str, float]:
    return {"median": float(statistics.median(values)), "min": float(min(values)),
            "max": float(max(values))}


def shown(s: dict[str, float], unit: str = "", digits: int = 3) -> str:
    return (f"{s['median']:.{digits}f}{unit} [{s['min']:.{digits}f}, "
            f"{s['max']:.{digits}f}]")


def paper_config(**kw: Any) -> AgentConfig:
    """The paper scenario's agent configuration with some fields replaced."""
    return replace(World(load_scenario("paper"), "bench").agent_config(1), **kw)


def mapped_particles(n: int, landmarks: np.ndarray, rng: np.random.Generator) -> ParticleSet:
    """N particles at the origin that all hold every landmark (labels = ids)."""
    m = landmarks.shape[0]
    ps = ParticleSet.empty(n, capacity=m)
    means = np.tile(landmarks, (n, 1)) + rng.normal(0, 0.3, (n * m, 2))
    ps.insert(np.repeat(np.arange(n), m), means, np.tile(np.eye(2) * 0.2, (n * m, 1, 1)),
              np.tile(np.arange(m), n), 10)
    return ps


# --- the filter -------------------------------------------------------------------------


def filter_step_ms(n: int, m: int, known: bool, rng: np.random.Generator,
                   steps: int = 40) -> float:
    """Median time of a FastSLAM timestep (8 control steps, the landmarks in range,
    resampling when needed) with ``m`` landmarks already mapped, driving an arc."""
    p = FilterParams.from_config(paper_config(association="known" if known else "unknown"))
    # A square world with the density at which about OBSERVED landmarks are in range.
    half = 0.5 * np.sqrt(np.pi * p.sensor_range**2 * m / OBSERVED)
    landmarks = rng.uniform(-half, half, (m, 2))
    ps = mapped_particles(n, landmarks, rng)
    pose = np.zeros((1, 3))
    truth = replace(p, sigma_v=0.0, sigma_turn=0.0)
    dts, steer = np.full(8, 0.025), np.tile([3.0, 0.05], (8, 1))
    times = []
    for t in range(steps):
        pose = predict(pose, dts, steer, truth, rng)
        controls = steer + rng.normal(0, 1, (8, 2)) * [1.0, 0.17]
        d = landmarks - pose[0, :2]
        r = np.hypot(d[:, 0], d[:, 1])
        near = np.nonzero(r < p.sensor_range)[0]
        z = np.column_stack([r[near] + rng.normal(0, 1, near.size),
                             wrap_angle(np.arctan2(d[near, 1], d[near, 0]) - pose[0, 2]
                                        + rng.normal(0, 0.17, near.size))])
        started = time.perf_counter()
        slam_step(ps, dts, controls, z, near.astype(np.int32), p, rng, 1, t)
        times.append(time.perf_counter() - started)
    return float(np.median(times) * 1e3)


TARGET_SCENARIO = """
name = "filter-target"
seed = 1
steps = 400
association = "known"
[world]
size = [60.0, 60.0]
landmark_count = 35
[filter]
particles = 100
[consensus]
method = "single"
[[robots]]
id = 1
start = [10.0, 10.0, 0.0]
waypoints = [[50.0, 10.0], [50.0, 50.0], [10.0, 50.0]]
"""


def filter_us_per_control_step(seed: int) -> float:
    """Compute per control step, averaged over a whole single-robot run of FastSLAM 1.0
    with 100 particles, 35 landmarks, known association, dt 0.025 s and an observation
    every 0.2 s (the filter only: sensing is the world's)."""
    world = World(parse_scenario(TARGET_SCENARIO.replace("seed = 1", f"seed = {seed}"),
                                 "target"), "bench")
    cfg = world.agent_config(1)
    p = FilterParams.from_config(cfg)
    ps, rng = ParticleSet.empty(cfg.particles), np.random.default_rng(seed)
    data = [ws.sensor[1] for ws in iter(world.step, None)]
    started = time.perf_counter()
    for m in data:
        slam_step(ps, m.dts, m.controls, m.obs, m.obs_ids, p, rng, 1, m.t)
    return (time.perf_counter() - started) / sum(m.dts.size for m in data) * 1e6


# --- consensus in one process -----------------------------------------------------------


def _sense(robot: int, neighbours: list[int]) -> SensorData:
    return SensorData(
        run="bench", sender=0, robot=robot, t=0, time=0.0, dts=np.zeros(0),
        controls=np.zeros((0, 2)), obs=np.zeros((0, 2)), obs_ids=np.zeros(0, np.int32),
        det_ids=np.zeros(0, np.int32), det=np.zeros((0, 3)), det_has_heading=np.zeros(0, bool),
        nbr_ids=np.array(neighbours, np.int32), nbr_strength=np.full(len(neighbours), 0.9),
        final=False)


class Group:
    """A fully connected group of 1 + ``neighbours`` merged robots (``n`` particles
    each, 100 shared landmarks, known association) kept iterating: ``round()`` hands
    every agent the others' sets of the last iteration, once."""

    def __init__(self, n: int, method: str, neighbours: int, seed: int = 3) -> None:
        self.n, self.rng = n, np.random.default_rng(seed)
        landmarks = self.rng.uniform(0, 100, (LANDMARKS, 2))
        self.ids = list(range(1, neighbours + 2))
        self.agents: dict[int, Agent] = {}
        for k in self.ids:
            a = Agent(paper_config(robot=k, particles=n, iterations=1000, tolerance=0.0,
                                   association="known", method=method))
            a.ps = mapped_particles(n, landmarks, self.rng)
            a.ps.log_w = self.rng.normal(0, 1, n)
            a.ps.normalise()
            # Merged: each knows its frame in robot 1's, so it takes that frame at the
            # first iteration (a fresh agent's frame is set by its first sensor data).
            a.frames.add(k, 1, np.zeros(3))
            self.agents[k] = a
        self.outs = {k: a.handle(Received(SENSE, 0, encode(
            _sense(k, [j for j in self.ids if j != k]))), 0.0) for k, a in self.agents.items()}

    def nudge(self) -> None:
        """Merged robots reach their average at once and stop (the tolerance): nudged
        apart before every round, they go on iterating."""
        for a in self.agents.values():
            a.ps.log_w = a.ps.log_w + self.rng.normal(0.0, 0.1, self.n)
            a.ps.normalise()

    def round(self) -> None:
        """One consensus iteration of every agent."""
        new: dict[int, list] = {k: [] for k in self.ids}
        for k, a in self.agents.items():
            for j in self.ids:
                if j != k:
                    for s in self.outs[j]:
                        if s.channel == CONSENSUS:
                            new[k] += a.handle(Received(CONSENSUS, j, s.payload), 0.0)
        self.outs = new

    def check_going(self) -> None:
        """RuntimeError if an agent stopped iterating at the last round (a measure would
        then time nothing); outside what a measure times."""
        if not all(any(s.channel == CONSENSUS and peek(s.payload).kind == ConsensusMsg.KIND
                       for s in out) for out in self.outs.values()):
            raise RuntimeError("the consensus stopped: the measure would time nothing")


def consensus_local_ms(n: int, method: str, neighbours: int, rounds: int = 20) -> float:
    """Median time of one consensus iteration for one agent (its share of decoding,
    aligning, updating and encoding) in a fully connected group of 1 + ``neighbours``
    merged robots with 100 shared landmarks (``Group``)."""
    group = Group(n, method, neighbours)
    times = []
    for _ in range(rounds):
        group.nudge()
        started = time.perf_counter()
        group.round()
        times.append((time.perf_counter() - started) / len(group.ids))
        group.check_going()
    return float(np.median(times) * 1e3)


def particle_set(run: str, robot: int, n: int, iteration: int) -> ConsensusMsg:
    """A particle set of ``n`` particles that all hold ``LANDMARKS`` landmarks."""
    rng = np.random.default_rng(robot)
    covs = np.tile(np.eye(2) * 0.5, (n, LANDMARKS, 1, 1))
    return ConsensusMsg(
        run=run, sender=robot, t=0, iteration=iteration, frame=robot, degree=1,
        change=-1.0, log_w=np.full(n, -np.log(n)), poses=rng.normal(0, 1, (n, 3)),
        means=rng.uniform(0, 100, (n, LANDMARKS, 2)), covs=covs,
        labels=np.tile(np.arange(LANDMARKS, dtype=np.int64), (n, 1)),
        counts=np.full((n, LANDMARKS), 5, np.int16), det_ids=np.zeros(0, np.int32),
        det=np.zeros((0, 3)), det_has_heading=np.zeros(0, bool),
        frame_from=np.zeros(0, np.int32), frame_to=np.zeros(0, np.int32),
        frame_T=np.zeros((0, 3)))


@dataclass
class Exchange:
    """Robot 1's particle set of ``n`` particles as it goes to robot 2: ``msg`` in
    full, ``first`` compact as a full set, and, once robot 2 has acknowledged it, the
    next iteration's state (a tenth of the landmarks moved: ``moved``, of ``ps``) that
    robot 1's ``codec`` sends as a delta to robot 2's ``peer``."""

    msg: ConsensusMsg
    first: ConsensusCompact
    moved: ConsensusMsg
    ps: ParticleSet
    codec: CompactCodec
    peer: CompactCodec

    @classmethod
    def of(cls, n: int) -> Exchange:
        msg = particle_set("bench", 1, n, 1)
        ps = ParticleSet(msg.log_w.copy(), msg.poses.copy(), msg.means.copy(),
                         msg.covs.copy(), msg.labels.copy(), msg.counts.copy())
        codec, peer = CompactCodec(1, kernels.AVAILABLE), CompactCodec(2, kernels.AVAILABLE)
        first = codec.outgoing(msg, ps, [2])
        peer.incoming(first)
        codec.incoming(peer.outgoing(particle_set("bench", 2, n, 1), ps.copy(), [1]))
        ps.means[:, : LANDMARKS // 10] += 0.5
        return cls(msg, first, replace(msg, iteration=2, means=ps.means), ps, codec, peer)

    def delta(self) -> ConsensusCompact:
        """Robot 1's compact message of the moved state (the same each time)."""
        return self.codec.outgoing(self.moved, self.ps, [2])


def bytes_per_iteration(n: int) -> dict[str, int]:
    """Encoded size of one particle set: full, compact as a full set, and compact as a
    delta in which a tenth of the landmarks moved."""
    ex = Exchange.of(n)
    return {"full": len(encode(ex.msg)), "compact_full_set": len(encode(ex.first)),
            "compact_delta_10pct": len(encode(ex.delta()))}


def codec_ms(n: int, rounds: int = 200) -> dict[str, float]:
    """Median ms per message of what each encoding costs the processes: full, encode
    and decode, and the read of its routing header (``peek``, on every send and
    receive); compact, a 10% delta made (with the sender's rebuild of what its
    receivers will hold) and encoded, and decoded and rebuilt by the receiver."""
    ex = Exchange.of(n)
    payload, delta = encode(ex.msg), encode(ex.delta())

    def receive() -> None:
        msg = decode(delta)
        assert isinstance(msg, ConsensusCompact)
        ex.peer.incoming(msg)

    steps: dict[str, Callable[[], object]] = {
        "full_encode": lambda: encode(ex.msg), "full_decode": lambda: decode(payload),
        "peek": lambda: peek(payload),
        "compact_send": lambda: encode(ex.delta()), "compact_receive": receive}
    out = {}
    for name, step in steps.items():
        times = []
        for _ in range(rounds):
            t0 = time.perf_counter()
            step()
            times.append(time.perf_counter() - t0)
        out[name] = 1e3 * statistics.median(times)
    return out


# --- over Zenoh -------------------------------------------------------------------------


def exchange(robot: int, other: int, port: int, listen: bool, n: int,
             iterations: int) -> list[float]:
    """Take part in ``iterations`` exchanges with ``other``; return the seconds from
    publishing each of this robot's sets to holding the other's of that iteration."""
    from protocol.bus import Bus, Incoming, Presence
    from protocol.keys import AGENT, agent_key
    from protocol.session import build_config

    endpoint = f"tcp/127.0.0.1:{port}"
    config = (build_config([], [endpoint]) if listen
              else build_config([endpoint], ["tcp/127.0.0.1:0"]))
    with Bus.open(config, "bench") as bus:
        bus.subscribe(agent_key("bench", other, CONSENSUS), CONSENSUS)
        bus.watch(AGENT)
        bus.announce(AGENT, robot)
        while not isinstance(ev := bus.next(30.0), Presence) or ev.ident != other:
            assert ev is not None, "the other agent did not come"
        time.sleep(0.5)  # both subscriptions in place
        msgs = [encode(particle_set("bench", robot, n, i)) for i in range(1, 3)]
        key = agent_key("bench", robot, CONSENSUS)
        times = []
        for i in range(1, iterations + 1):
            started = time.perf_counter()
            bus.put(key, msgs[i % 2])
            while True:
                ev = bus.next(30.0)
                assert ev is not None, "the other agent went silent"
                if isinstance(ev, Incoming):
                    decode(ev.payload)
                    break
            times.append(time.perf_counter() - started)
        time.sleep(0.5)  # let the other one get its last message
    return times


def zenoh_iteration_ms(n: int, iterations: int) -> dict[str, float]:
    """One consensus iteration between two agent processes over Zenoh on 127.0.0.1."""
    from cslam.launcher import free_port

    port = free_port()
    peer = subprocess.Popen([sys.executable, "-m", "cslam.measure", "--peer", str(port),
                             "--particles", str(n), "--iterations", str(iterations)])
    try:
        times = exchange(1, 2, port, True, n, iterations)
    finally:
        try:
            peer.wait(timeout=60)
        except subprocess.TimeoutExpired:
            peer.kill()
            peer.wait()
    ms = np.array(times[10:]) * 1e3  # without the warm-up
    return {"median": float(np.median(ms)), "min": float(ms.min()), "max": float(ms.max()),
            "p90": float(np.percentile(ms, 90))}


# --- whole runs -------------------------------------------------------------------------


def _with(scenario: Scenario, **consensus: Any) -> Scenario:
    return replace(scenario, consensus=replace(scenario.consensus, **consensus))


def compact_bytes_ratio(steps: int | None, seed: int = 1) -> dict[str, float]:
    """Bytes per timestep and accuracy of the default scenario with the full and the
    compact encoding (one-process driver; the bytes are what the network carries)."""
    from cslam.sim import simulate

    out: dict[str, float] = {}
    paper = load_scenario("paper").with_overrides(steps=steps, seed=seed)
    with tempfile.TemporaryDirectory() as work:
        for encoding in ("full", "compact"):
            s = simulate(_with(paper, encoding=encoding), Path(work) / encoding)
            t = s["totals"]
            out[f"{encoding}_bytes_per_step"] = (t["bytes_sent"] + t["bytes_recv"]) / (
                t["rows"] or 1)
            out[f"{encoding}_map_error_m"] = t["map_error_m"]
            out[f"{encoding}_ate_m"] = t["ate_rmse_m"]
    out["ratio"] = out["compact_bytes_per_step"] / out["full_bytes_per_step"]
    return out


def _start_run(args: list[str], out: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-m", "cslam", "run", "--quiet",
                             "--no-dashboard", f"--out={out}", *args],
                            stdout=subprocess.DEVNULL)


class RunFailed(Exception):
    """A `cslam run` of the bench did not end well; ``str(err)`` is one line."""


def _finished(proc: subprocess.Popen[bytes], out: Path) -> dict:
    """The summary of a run started by ``_start_run``, once it has ended well; raises
    ``RunFailed`` otherwise (what the run said is on standard error already)."""
    def command() -> str:
        return " ".join(str(a) for a in proc.args[3:])  # type: ignore[index]

    if proc.wait() != 0:
        raise RunFailed(f"`cslam {command()}` exited with code {proc.returncode}")
    try:
        return json.loads((out / "summary.json").read_text())
    except (OSError, ValueError) as err:
        raise RunFailed(f"`cslam {command()}` left no readable summary: {err}") from None


def failed(failures: list[str], err: RunFailed) -> None:
    """Say that a measurement failed, and keep it in ``failures``: the bench goes on
    with the others."""
    print(f"  failed: {err}; going on", flush=True)
    failures.append(str(err))


def timed_run(args: list[str]) -> tuple[float, dict]:
    """Wall seconds of a `cslam run` and its summary; raises ``RunFailed``."""
    with tempfile.TemporaryDirectory() as work:
        out = Path(work) / "r"
        started = time.perf_counter()
        summary = _finished(_start_run(args, out), out)
        return time.perf_counter() - started, summary


def attempt(args: list[str], failures: list[str]) -> tuple[float, dict] | None:
    """``timed_run``, or None once a failure is said and kept in ``failures``."""
    try:
        return timed_run(args)
    except RunFailed as err:
        failed(failures, err)
        return None


def simultaneous(runs: int, scenario: str, steps: int, repeats: int,
                 failures: list[str]) -> dict[str, float] | None:
    """Wall seconds per timestep of ``runs`` separate `cslam run`s of ``scenario``,
    started at once (median, min and max over runs and repeats, each from its first
    timestep to its last): the work of as many teams in one run, without a shared mesh,
    world or recorder, so what sharing the machine alone costs. A run that fails goes
    to ``failures``; None if every one did."""
    per_step = []
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as work:
            outs = [Path(work) / f"r{i}" for i in range(runs)]
            procs = [_start_run([f"--scenario={scenario}", f"--steps={steps}"], out)
                     for out in outs]
            try:
                for p, out in zip(procs, outs, strict=True):
                    try:
                        s = _finished(p, out)
                    except RunFailed as err:
                        failed(failures, err)
                        continue
                    per_step.append(s["totals"]["wall_s"] / s["totals"]["steps"])
            finally:  # interrupted, the bench leaves no run behind
                for p in procs:
                    p.kill()
                    p.wait()
    return stats(per_step) if per_step else None


def scaling(scenarios: dict[int, str], steps: int, repeats: int, failures: list[str],
            base_runs: int = 1) -> dict[str, Any]:
    """Wall seconds per timestep and real-time factor of `cslam run` (lock-step) on
    each scenario, by robot count, and how the time per timestep grows from the
    smallest robot count: its ratio to the smallest's within each round (``growth``;
    ``linear`` is the ratio of the robot counts). The repeats go round the scenarios in
    turn, so that the machine's drift falls on every robot count of a round alike and
    their ratios hold; the smallest runs ``base_runs`` times a round, the median of
    which is the round's. A run that fails goes to ``failures``; a robot count none of
    whose runs ended well is left out."""
    walls: dict[int, list[float]] = {k: [] for k in scenarios}
    per_step: dict[int, list[float]] = {k: [] for k in scenarios}
    rtf: dict[int, list[float]] = {k: [] for k in scenarios}
    rounds: list[dict[int, float]] = []
    base = min(scenarios)
    for i in range(repeats):
        this: dict[int, list[float]] = {}
        for k, scenario in scenarios.items():
            for _ in range(base_runs if k == base else 1):
                if (timed := attempt([f"--scenario={scenario}", f"--steps={steps}"],
                                     failures)) is None:
                    continue
                wall, summary = timed
                done, run_wall = summary["totals"]["steps"], summary["totals"]["wall_s"]
                walls[k].append(wall)
                # Per timestep from the first timestep on: process start-up (k agents
                # importing numpy and friends) is a one-off that short runs would smear.
                per_step[k].append(run_wall / done)
                this.setdefault(k, []).append(run_wall / done)
                rtf[k].append(0.2 * done / run_wall)
                print(f"  {k:2d} robots, round {i + 1} of {repeats}: {run_wall / done:.4f} s "
                      "per timestep", flush=True)
        rounds.append({k: statistics.median(v) for k, v in this.items()})
    out: dict[str, Any] = {}
    for k in scenarios:
        if not walls[k]:
            continue
        out[str(k)] = {"wall_s": stats(walls[k]), "wall_s_per_timestep": stats(per_step[k]),
                       "realtime_factor": stats(rtf[k]), "steps": steps}
        line = (f"  {k:2d} robots: {shown(out[str(k)]['wall_s_per_timestep'], ' s', 3)} "
                f"per timestep, real-time factor {shown(out[str(k)]['realtime_factor'])}")
        ratios = [r[k] / r[base] for r in rounds if k != base and k in r and base in r]
        if ratios:
            out[str(k)]["growth"] = {**stats(ratios), "linear": k / base}
            line += (f"; {shown(out[str(k)]['growth'], ' x', 2)} the {base}-robot time "
                     f"(linear: {k / base:g} x)")
        print(line, flush=True)
    return out


# --- the whole bench --------------------------------------------------------------------


def repeat(f: Callable[[], float], times: int) -> dict[str, float]:
    return stats([f() for _ in range(times)])


def run_bench(quick: bool, result: dict[str, Any]) -> None:
    """Every figure, printed as it comes, into ``result`` (what the JSON file holds:
    interrupted, the figures measured so far). A `cslam run` that fails is said and
    listed under ``failed``; the bench goes on without it."""
    reps = 1 if quick else 5
    rng = np.random.default_rng(1)
    failures: list[str] = []
    result.update(quick=quick, failed=failures)
    print("FastSLAM timestep, ms: median [min, max]", flush=True)
    grid = []
    for known in (False, True):
        for n in ((25, 100) if quick else (25, 100, 1000)):
            for m in ((30, 100) if quick else (30, 100, 300)):
                s = repeat(lambda n=n, m=m, known=known: filter_step_ms(n, m, known, rng), reps)
                grid.append({"association": "known" if known else "unknown", "particles": n,
                             "landmarks": m, **s})
                print(f"  {grid[-1]['association']:>7} N={n:<4} landmarks={m:<3} {shown(s)}",
                      flush=True)
    result["filter_ms"] = grid
    filter_us_per_control_step(1)  # warm-up: compiled kernels load or compile once
    s = repeat(lambda: filter_us_per_control_step(1), 3 if quick else 5)
    result["filter_us_per_control_step"] = s["median"]
    result["filter_us_per_control_step_spread"] = s
    print(f"FastSLAM 1.0, 100 particles, 35 landmarks, known: {shown(s, ' us', 1)} per "
          "control step (target <= 20)", flush=True)
    print("consensus iteration in one process, ms per agent", flush=True)
    local = []
    for method in ("posterior", "weight"):
        for n in (25, 100):
            for nb in ((1, 2) if quick else (1, 2, 4)):
                s = repeat(lambda n=n, method=method, nb=nb: consensus_local_ms(n, method, nb),
                           reps)
                local.append({"method": method, "particles": n, "neighbours": nb, **s})
                print(f"  {method:>9} N={n:<3} neighbours={nb} {shown(s)}", flush=True)
    result["consensus_local_ms"] = local
    zen = {str(n): zenoh_iteration_ms(n, 100 if quick else 300) for n in (25, 100)}
    result["consensus_iteration_ms"] = zen["25"]["median"]
    result["consensus_zenoh_ms"] = zen
    print(f"consensus iteration over Zenoh, 100 landmarks: 25 particles "
          f"{shown(zen['25'], ' ms', 2)}, 100 particles {shown(zen['100'], ' ms', 2)} "
          "(target at 25: <= 3 ms)", flush=True)
    result["bytes_per_iteration"] = {str(n): bytes_per_iteration(n) for n in (25, 100)}
    print(f"bytes per particle set: {result['bytes_per_iteration']}", flush=True)
    result["codec_ms"] = {str(n): codec_ms(n) for n in (25, 100)}
    for n, c in result["codec_ms"].items():
        print(f"ms per message, {n} particles: full encode {c['full_encode']:.3f}, decode "
              f"{c['full_decode']:.3f}, peek {c['peek']:.4f}; compact 10% delta sent "
              f"{c['compact_send']:.3f}, received {c['compact_receive']:.3f}", flush=True)
    ratio = compact_bytes_ratio(150 if quick else None)
    result["compact_bytes_ratio"] = ratio["ratio"]
    result["compact"] = ratio
    print(f"compact / full bytes per timestep, default scenario: {ratio['ratio']:.3f} "
          f"(target <= 0.35); map error {ratio['full_map_error_m']:.3f} -> "
          f"{ratio['compact_map_error_m']:.3f} m, ATE {ratio['full_ate_m']:.3f} -> "
          f"{ratio['compact_ate_m']:.3f} m", flush=True)
    runs = [r for _ in range(1 if quick else 3) if (r := attempt([], failures))]
    if runs:
        walls = [wall for wall, _ in runs]
        run_walls = [summary["totals"]["wall_s"] for _, summary in runs]
        simulated = 0.2 * runs[0][1]["totals"]["steps"]
        result["realtime_factor"] = simulated / statistics.median(run_walls)
        result["realtime_factor_with_startup"] = simulated / statistics.median(walls)
        result["default_run_wall_s"] = stats(walls)
        result["default_run_timesteps_wall_s"] = stats(run_walls)
        print(f"default cslam run: {shown(stats(walls), ' s', 1)} in all, "
              f"{shown(stats(run_walls), ' s', 1)} from the first timestep to the last; "
              f"real-time factor {result['realtime_factor']:.1f} (target >= 10), "
              f"{result['realtime_factor_with_startup']:.1f} with start-up", flush=True)
    steps, repeats = (90, 2) if quick else (150, 3)
    print("cslam run vs robot count (lock-step), separate teams of 4 (teams*): wall s per "
          "timestep", flush=True)
    # The 4-robot run, a second or so of lock-step that waits on messages, is the
    # noisiest and the cheapest, and the denominator of every growth: three a round.
    teams = scaling(TEAMS, steps, repeats, failures, base_runs=3)
    print("the same, one team (tiles*)", flush=True)
    one = scaling(ONE_TEAM, steps, repeats, failures, base_runs=3)
    for key, detail in (("scaling", teams), ("scaling_one_team", one)):
        result[f"{key}_detail"] = detail
        result[key] = {k: v["wall_s_per_timestep"]["median"] for k, v in detail.items()}
        result[f"{key}_growth"] = {k: v["growth"]["median"] for k, v in detail.items()
                                   if "growth" in v}
    print("separate 4-robot runs (paper) at once, as many as teams: wall s per timestep "
          "of each", flush=True)
    apart: dict[str, Any] = {}
    result["scaling_apart_detail"] = apart
    for k in TEAMS:
        if k > 4 and (s := simultaneous(k // 4, TEAMS[4], steps, repeats, failures)):
            apart[str(k)] = s
            print(f"  {k // 4} runs ({k:2d} robots): {shown(s, ' s', 3)}", flush=True)
    result["scaling_apart"] = {k: v["median"] for k, v in apart.items()}


if __name__ == "__main__":  # the other agent of ``zenoh_iteration_ms``
    import argparse as _argparse

    _p = _argparse.ArgumentParser()
    _p.add_argument("--peer", type=int, required=True)
    _p.add_argument("--particles", type=int, default=25)
    _p.add_argument("--iterations", type=int, default=300)
    _a = _p.parse_args()
    exchange(2, 1, _a.peer, False, _a.particles, _a.iterations)
