"""Filter and consensus timing, in one process (no network).

    python benchmarks/bench_filter.py [--repeats 5]

Prints, as median [min, max] over repeats:
- one FastSLAM 1.0 timestep (8 control steps; every landmark in range observed, about
  10 at the map density used; resampling when needed; unknown and known association)
  for N = 25, 100, 1000 particles with 30, 100, 300 landmarks already mapped;
- one consensus iteration between two robots (encode, decode, align, update) for
  posterior and weight consensus at 25 and 100 particles with 100 landmarks.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

from agents.agent import CONSENSUS, SENSE, Agent, Received
from agents.fastslam import FilterParams, observe, predict, resample_if_needed
from agents.particles import ParticleSet
from agents.se2 import wrap_angle
from protocol import AgentConfig, SensorData, encode
from world.scenario import load_scenario
from world.simulation import World

OBSERVED = 10  # landmarks in range at the benchmark's map density
STEPS = 40


def config(**kw: object) -> AgentConfig:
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


def filter_step_ms(n: int, m: int, known: bool, rng: np.random.Generator) -> float:
    """Median wall time of a FastSLAM timestep over a short drive through the map."""
    p = FilterParams.from_config(config(association="known" if known else "unknown"))
    # A square world with the density at which about OBSERVED landmarks are in range.
    half = 0.5 * np.sqrt(np.pi * p.sensor_range**2 * m / OBSERVED)
    landmarks = rng.uniform(-half, half, (m, 2))
    ps = mapped_particles(n, landmarks, rng)
    pose = np.zeros(3)
    times = []
    for _ in range(STEPS):
        # The true robot drives a wide arc; its odometry is noisy.
        for _ in range(8):
            pose = np.array([pose[0] + 0.075 * np.cos(0.05 + pose[2]),
                             pose[1] + 0.075 * np.sin(0.05 + pose[2]),
                             pose[2] + 0.075 * np.sin(0.05) / 4.0])
        controls = np.column_stack([np.full(8, 3.0) + rng.normal(0, 1, 8),
                                    np.full(8, 0.05) + rng.normal(0, 0.17, 8)])
        d = landmarks - pose[:2]
        r = np.hypot(d[:, 0], d[:, 1])
        near = np.nonzero(r < p.sensor_range)[0]
        z = np.column_stack([r[near] + rng.normal(0, 1, near.size),
                             wrap_angle(np.arctan2(d[near, 1], d[near, 0]) - pose[2]
                                        + rng.normal(0, 0.17, near.size))])
        t0 = time.perf_counter()
        ps.poses = predict(ps.poses, np.full(8, 0.025), controls, p, rng)
        observe(ps, z, near.astype(np.int32), p, robot=1, t=1)
        resample_if_needed(ps, p, rng)
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def consensus_iteration_ms(n: int, method: str) -> float:
    """Median time of one consensus iteration between two agents with 100 landmarks
    each (both agents' work: their update of the iteration, plus encoding/decoding)."""
    rng = np.random.default_rng(3)
    landmarks = rng.uniform(0, 100, (100, 2))
    agents = []
    for k in (1, 2):
        a = Agent(config(robot=k, particles=n, iterations=1000, tolerance=0.0, association="known",
                         method=method))
        a.ps = mapped_particles(n, landmarks, rng)
        a.ps.log_w = rng.normal(0, 1, n)
        a.ps.normalise()
        a.frame = 1  # already merged: every iteration fuses
        agents.append(a)
    sense = {k: SensorData(
        run="bench", sender=0, robot=k, t=0, time=0.0, dts=np.zeros(0),
        controls=np.zeros((0, 2)), obs=np.zeros((0, 2)), obs_ids=np.zeros(0, np.int32),
        det_ids=np.zeros(0, np.int32), det=np.zeros((0, 3)), det_has_heading=np.zeros(0, bool),
        nbr_ids=np.array([3 - k], np.int32), nbr_strength=np.array([0.9]), final=False)
        for k in (1, 2)}
    outs = {k: a.handle(Received(SENSE, 0, encode(sense[k])), 0.0)
            for k, a in zip((1, 2), agents, strict=True)}
    times = []
    for _ in range(30):
        t0 = time.perf_counter()
        new = {}
        for k, a in zip((1, 2), agents, strict=True):
            other = outs[3 - k]
            new[k] = [s for m in other if m.channel == CONSENSUS
                      for s in a.handle(Received(CONSENSUS, 3 - k, m.payload), 0.0)]
        outs = new
        times.append((time.perf_counter() - t0) / 2)  # per agent
    return float(np.median(times) * 1e3)


def summarise(values: list[float]) -> str:
    return f"{np.median(values):8.3f} [{min(values):.3f}, {max(values):.3f}]"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    rng = np.random.default_rng(1)
    print("FastSLAM 1.0 timestep, ms: median [min, max] of per-run medians")
    print(f"{'association':>11} {'N':>5} {'landmarks':>9}   time")
    for known in (False, True):
        for n in (25, 100, 1000):
            for m in (30, 100, 300):
                vals = [filter_step_ms(n, m, known, rng) for _ in range(args.repeats)]
                print(f"{'known' if known else 'unknown':>11} {n:>5} {m:>9}   {summarise(vals)}")
    print("\nconsensus iteration (one agent's share), 100 landmarks, ms")
    for method in ("posterior", "weight"):
        for n in (25, 100):
            vals = [consensus_iteration_ms(n, method) for _ in range(args.repeats)]
            print(f"{method:>11} {n:>5}   {summarise(vals)}")


if __name__ == "__main__":
    main()
