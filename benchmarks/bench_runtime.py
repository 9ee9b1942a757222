"""The multi-process runtime over Zenoh, on this machine.

    python benchmarks/bench_runtime.py [--repeats 3] [--iterations 300] [--steps N]

Prints:
- wall time of the default scenario (posterior, 20 iterations) with `cslam run` and with
  `cslam sim`, median [min, max] of ``--repeats``, and their ratio;
- the real-time factor of `cslam run` (simulated seconds per wall second);
- bytes per timestep per robot (sent + received, all rows and rows with neighbours);
- one consensus iteration between two agent processes over Zenoh on 127.0.0.1 (from
  publishing this agent's particle set to having the neighbour's set of the same
  iteration decoded and validated) at 25 and 100 particles with 100 landmarks, and the
  bytes per iteration per link (one encoded particle set) against the raw array bytes.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from cslam.launcher import free_port
from protocol import ConsensusMsg, decode, encode
from protocol.bus import Bus, Incoming, Presence
from protocol.keys import AGENT, CONSENSUS, agent_key
from protocol.session import build_config

LANDMARKS = 100
ARRAYS = ("log_w", "poses", "means", "covs", "labels", "counts", "det_ids", "det",
          "det_has_heading", "frame_from", "frame_to", "frame_T")


def spread(values: list[float]) -> str:
    return (f"{statistics.median(values):.2f} [{min(values):.2f}, {max(values):.2f}]")


# --- whole runs ---------------------------------------------------------------------------


def timed(command: list[str]) -> float:
    started = time.perf_counter()
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - started


def whole_runs(repeats: int, steps: int | None, work: Path) -> None:
    extra = [f"--steps={steps}"] if steps else []
    run_s, sim_s = [], []
    for i in range(repeats):
        for name, walls in (("run", run_s), ("sim", sim_s)):
            walls.append(timed([sys.executable, "-m", "cslam", name, "--quiet",
                                f"--out={work / f'{name}{i}'}", *extra]))
            print(f"  (cslam {name} #{i + 1}: {walls[-1]:.2f} s)", file=sys.stderr)
    ratio = statistics.median(run_s) / statistics.median(sim_s)
    print(f"default scenario, wall s, median [min, max] of {repeats}:")
    print(f"  cslam run  {spread(run_s)}")
    print(f"  cslam sim  {spread(sim_s)}")
    print(f"  ratio run / sim  {ratio:.2f}  (target <= 2)")
    summary = json.loads((work / "run0" / "summary.json").read_text())
    simulated = 0.2 * summary["totals"]["steps"]
    print(f"  real-time factor of cslam run  {simulated / statistics.median(run_s):.1f} "
          f"simulated s per wall s ({simulated:.0f} s simulated)")
    per_row, linked = [], []
    with (work / "run0" / "metrics.csv").open() as f:
        header = f.readline().strip().split(",")
        for line in f:
            r = dict(zip(header, line.strip().split(","), strict=True))
            size = int(r["bytes_sent"]) + int(r["bytes_recv"])
            per_row.append(size)
            if r["neighbours"]:
                linked.append(size)
    print(f"  bytes per timestep per robot (sent + received)  mean {np.mean(per_row):,.0f}"
          f"  with neighbours: mean {np.mean(linked):,.0f}, median {np.median(linked):,.0f}")


# --- one consensus iteration over Zenoh ---------------------------------------------------


def particle_set_msg(run: str, robot: int, n: int, iteration: int) -> ConsensusMsg:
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


def exchange(robot: int, other: int, port: int, listen: bool, n: int,
             iterations: int) -> list[float]:
    """Take part in ``iterations`` exchanges with ``other``; return the seconds from
    publishing each of this robot's sets to holding the other's of that iteration."""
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
        msgs = [encode(particle_set_msg("bench", robot, n, i)) for i in range(1, 3)]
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


def iteration_times(n: int, iterations: int) -> None:
    port = free_port()
    peer = subprocess.Popen([sys.executable, __file__, "--peer", str(port), "--particles",
                             str(n), "--iterations", str(iterations)])
    try:
        times = exchange(1, 2, port, True, n, iterations)
    finally:
        peer.wait(timeout=60)
    ms = np.array(times[10:]) * 1e3  # without the warm-up
    msg = particle_set_msg("bench", 1, n, 1)
    size = len(encode(msg))
    raw = sum(getattr(msg, name).nbytes for name in ARRAYS)
    print(f"  {n:4d} particles: median {np.median(ms):.2f} ms, p90 "
          f"{np.percentile(ms, 90):.2f} ms (target at 25: <= 3 ms); "
          f"{size:,} B per iteration per link, {size / raw:.4f} x the raw arrays")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--iterations", type=int, default=300)
    p.add_argument("--steps", type=int, help="timesteps of the whole runs (default: all)")
    p.add_argument("--particles", type=int, default=25)
    p.add_argument("--peer", type=int, help=argparse.SUPPRESS)  # the other agent's side
    args = p.parse_args()
    if args.peer is not None:
        exchange(2, 1, args.peer, False, args.particles, args.iterations)
        return
    print(f"consensus iteration between two agent processes over Zenoh, {LANDMARKS} "
          f"landmarks, {args.iterations} iterations:")
    for n in (25, 100):
        iteration_times(n, args.iterations)
    with tempfile.TemporaryDirectory() as work:
        whole_runs(args.repeats, args.steps, Path(work))


if __name__ == "__main__":
    main()
