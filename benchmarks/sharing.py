"""What sharing the machine costs each process: the same work, done in turn by more
processes.

    python benchmarks/sharing.py [--counts 2,4,8,16,24,32] [--rounds 300] [--repeats 2]
                                 [--cores N] [--json FILE]

No Zenoh, world or recorder takes part. K fresh interpreters (the spawn start method,
as cslam's processes are started) are dealt round-robin to one ring per core, each
process pinned to its ring's core. A token goes round each ring through pipes; on each
token a process runs one consensus round of two merged robots of its own
(``cslam.measure.Group``: 25 particles, 100 landmarks, posterior, both agents decoding,
fusing and encoding, some 0.3 ms), then passes the token on: the lock-step of `cslam
run`, where the agents compute in turn. Each process times its own CPU in its rounds
(after ``WARM_ROUNDS``; not the wait for the token, nor ``Group.nudge``), so the work
of a round never changes; what grows with K is what that work costs once the others
have run between two of its turns (its caches and TLB entries refilled from memory).
The table gives, per K, the median over the processes of the CPU per round, as median
[min, max] over the repeats, and its ratio to the smallest K's within each repeat (the
repeats go round the counts in turn, so that the machine's drift falls on each alike).

That growth is the machine's, and `cslam run` pays it whatever its runtime does: on a
2-core machine where a round cost 2.0 times as much at K = 32 as at K = 4, an agent's
main thread took 1.5-1.6 times the CPU per timestep among 32 robots as among 4 for the
same work (the README, under "Benchmarks").
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import queue
import statistics
import sys
import time
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cslam.bench import writable  # noqa: E402
from cslam.cli import UserError  # noqa: E402
from cslam.measure import shown, stats  # noqa: E402

WARM_ROUNDS = 30  # not timed: the first rounds of a process fault in its memory
PARTICLES = 25


def member(cpu: int, seed: int, inbox: Connection, outbox: Connection, rounds: int,
           ready: Any, results: Any) -> None:
    """One process of a ring: build its group, say it is ready, then take the token
    ``WARM_ROUNDS + rounds`` times, each time running a round and passing it on; put
    its CPU seconds per timed round on ``results``."""
    os.sched_setaffinity(0, {cpu})
    from agents import kernels
    from cslam.measure import Group

    if kernels.AVAILABLE:
        kernels.warm_up()
    group = Group(PARTICLES, "posterior", 1, seed)
    ready.put(seed)
    spent = 0.0
    for i in range(WARM_ROUNDS + rounds):
        inbox.recv_bytes()
        group.nudge()
        started = time.process_time()
        group.round()
        if i >= WARM_ROUNDS:
            spent += time.process_time() - started
        group.check_going()
        outbox.send_bytes(b"t")
    results.put(spent / rounds)


def cpu_per_round(count: int, cores: list[int], rounds: int) -> float:
    """The median over ``count`` processes, in one ring per core, of the CPU seconds of
    a round."""
    ctx = mp.get_context("spawn")
    rings = [list(range(k, count, len(cores))) for k in range(min(count, len(cores)))]
    pipes = {k: ctx.Pipe(duplex=False) for k in range(count)}  # k's inbox: (recv, send)
    ready, results = ctx.Queue(), ctx.Queue()
    procs = []
    try:
        for r, ring in enumerate(rings):
            for pos, k in enumerate(ring):
                nxt = ring[(pos + 1) % len(ring)]
                procs.append(ctx.Process(target=member, args=(
                    cores[r], k + 1, pipes[k][0], pipes[nxt][1], rounds, ready, results)))
        for p in procs:
            p.start()
        collect(ready, procs)  # every group built before any round: start-up is not shared
        for ring in rings:
            pipes[ring[0]][1].send_bytes(b"t")
        per_round = collect(results, procs)
        for p in procs:
            p.join()
    finally:
        for p in procs:
            if p.is_alive():
                p.kill()
                p.join()
    return statistics.median(per_round)


def collect(q: Any, procs: list[Any], poll_s: float = 0.5) -> list[Any]:
    """One item of ``q`` per process of ``procs``; RuntimeError as soon as one of them has
    ended in error (it would never send its item, nor its ring pass the token on)."""
    items: list[Any] = []
    while len(items) < len(procs):
        try:
            items.append(q.get(timeout=poll_s))
        except queue.Empty:
            if any(p.exitcode for p in procs):
                raise RuntimeError("a ring process failed (its error is above)") from None
    return items


def counts_arg(text: str) -> list[int]:
    try:
        counts = sorted({int(x) for x in text.split(",")})
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected counts like 2,4,8, got {text!r}") from None
    if counts[0] < 1:
        raise argparse.ArgumentTypeError(f"process counts must be >= 1, got {text!r}")
    return counts


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="benchmarks/sharing.py",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--counts", type=counts_arg, default=[2, 4, 8, 16, 24, 32],
                   help="process counts K (default: 2,4,8,16,24,32)")
    p.add_argument("--rounds", type=int, default=300, help="timed rounds per process")
    p.add_argument("--repeats", type=int, default=2, help="times round the counts")
    p.add_argument("--cores", type=int, help="cores to use, one ring each (default: all "
                   "this process may run on)")
    p.add_argument("--json", type=Path, metavar="FILE", help="also write the figures here")
    args = p.parse_args(argv)
    mine = sorted(os.sched_getaffinity(0))
    cores = mine[: args.cores] if args.cores else mine
    if args.rounds < 1 or args.repeats < 1 or (args.cores is not None and args.cores < 1):
        p.error("--rounds, --repeats and --cores must be >= 1")
    if args.cores is not None and args.cores > len(mine):
        p.error(f"--cores {args.cores}: this process may run on {len(mine)} core(s)")
    if args.json is not None:
        try:
            writable(args.json, "--json")
        except UserError as err:
            p.exit(2, f"{p.prog}: {err}\n")
    print(f"{len(cores)} core(s), {args.rounds} rounds per process; CPU per round "
          "(median over the processes), median [min, max] over the repeats", flush=True)
    runs: dict[int, list[float]] = {k: [] for k in args.counts}
    ratios: dict[int, list[float]] = {k: [] for k in args.counts}
    for i in range(args.repeats):
        this = {}
        for k in args.counts:
            try:
                this[k] = cpu_per_round(k, cores, args.rounds)
            except RuntimeError as err:
                print(f"{p.prog}: {k} processes: {err}", file=sys.stderr)
                return 1
            runs[k].append(this[k])
            ratios[k].append(this[k] / this[args.counts[0]])
            print(f"  repeat {i + 1}: {k:3d} processes {this[k] * 1e6:7.0f} us", flush=True)
    out: dict[str, Any] = {"cores": len(cores), "rounds": args.rounds, "counts": {}}
    base = args.counts[0]
    for k in args.counts:
        us, ratio = stats([v * 1e6 for v in runs[k]]), stats(ratios[k])
        out["counts"][str(k)] = {"us_per_round": us, "ratio": ratio}
        print(f"{k:3d} processes: {shown(us, ' us', 0)} per round, {shown(ratio, ' x', 2)} "
              f"the {base}-process figure", flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
