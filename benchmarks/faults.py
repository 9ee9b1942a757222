"""Faults against live runs, and what each costs the processes that survive it.

    python benchmarks/faults.py [--steps N] [--deadline S]

Every run is the paper scenario (4 robots, posterior consensus) cut to ``--steps``
timesteps, in lock-step, its processes started one by one (world, recorder, agents)
on 127.0.0.1 — the veth fault in network namespaces — and watched by an observer that
timestamps every report as it arrives. The faults, each in a run of its own:

  agent SIGKILL       robot 2's agent killed (kill -9), not started again
  agent SIGSTOP 5 s   robot 2's agent frozen for 5 s, then continued
  world kill          the world killed (kill -9): the others must stop by themselves
  recorder restart    the recorder killed, started again 2 s later with --resume
  veth link down 10 s four robots in network namespaces, robot 1's links to the
                      other agents down for 10 s
  ... between hosts   the same without Zenoh's shared memory, as between hosts (a
                      cut link's queue fills, as it does not when the sets travel
                      in shared memory)
  10,000 fuzzed msgs  spoiled messages (tests/fuzz.py) on the robots' sensor,
                      consensus and report keys while the run goes on

Columns: how long the other robots stalled (the longest gap between two of a robot's
reports around the fault, less the median gap of the run), rows lost for robots that
were alive (must be 0), and whether the run completed (every timestep written). For
the fuzz run also whether the results equal those of a run without it (every column
but the timing and traffic ones). Needs root for the namespaces (else that row says
why not).
"""

from __future__ import annotations

import argparse
import csv
import itertools
import os
import random
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from protocol import ProtocolError, Report, encode  # noqa: E402
from protocol.bus import Bus, Incoming, Presence, decode_incoming, signals_as_flag  # noqa: E402
from protocol.keys import (  # noqa: E402
    CONSENSUS,
    REPORT,
    SENSE,
    WORLD,
    agent_key,
    robot_world_key,
)
from protocol.session import build_config, connect_in_background  # noqa: E402
from tests import netns  # noqa: E402
from tests.factories import consensus_msg, random_particles, report_msg, sensor_data  # noqa: E402
from tests.fuzz import CATEGORIES, corrupt  # noqa: E402
from tests.live_support import write_row  # noqa: E402
from tests.runtime_support import (  # noqa: E402
    Processes,
    new_run_id,
    option_of,
    rows,
    start_by_hand,
    wait_until,
)

ROBOTS = [1, 2, 3, 4]
VICTIM = 2
FUZZ_MESSAGES = 10_000
# The columns that must not change with the fuzz (timing and traffic counts do).
RESULT_COLUMNS = ("timestep", "robot", "mode", "neighbours", "map_error", "map_rmse",
                  "pose_error", "coverage", "iterations", "spurious", "frame")


# --- the observer: a process of its own, so that it can run inside a namespace ----------


def observe(connect: list[str], listen: list[str], run: str, out: Path) -> None:
    """Append ``<monotonic time> <robot> <timestep>`` to ``out`` for every report of
    run ``run``, until the world has come and gone (or SIGTERM)."""
    config = build_config(connect, listen)
    connect_in_background(config)
    with Bus.open(config, run) as bus, out.open("a") as f, signals_as_flag() as stopped:
        bus.subscribe(agent_key(run, "*", REPORT), REPORT)
        bus.watch(WORLD)
        while not stopped():
            ev = bus.next(0.2)
            if isinstance(ev, Incoming):
                try:
                    rep = decode_incoming(ev, Report, run)
                except ProtocolError:
                    continue  # a fuzzed one
                f.write(f"{time.monotonic():.4f} {rep.sender} {rep.t}\n")
                f.flush()
            elif isinstance(ev, Presence) and not ev.alive:
                return


def start_observer(connect: list[str], listen: list[str], run: str, out: Path,
                   prefix: list[str] | None = None) -> subprocess.Popen[bytes]:
    argv = [*(prefix or []), sys.executable, __file__, "--observe", run, str(out),
            *(f"--connect={e}" for e in connect), *(f"--listen={e}" for e in listen)]
    return subprocess.Popen(argv, start_new_session=True)


def arrivals(path: Path) -> dict[int, dict[int, float]]:
    """robot -> timestep -> when its report first arrived (the observer may be in the
    middle of a line: what follows the last newline is not read)."""
    found: dict[int, dict[int, float]] = {}
    if path.exists():
        for line in path.read_text().split("\n")[:-1]:
            when, robot, t = line.split()
            found.setdefault(int(robot), {}).setdefault(int(t), float(when))
    return found


def stall_s(seen: dict[int, dict[int, float]], robots: list[int], start: float,
            end: float) -> float:
    """The longest gap between two successive reports of any of ``robots`` that
    overlaps [start, end], less that robot's median gap."""
    worst = 0.0
    for k in robots:
        times = [seen[k][t] for t in sorted(seen.get(k, {}))]
        gaps = [(a, b - a) for a, b in itertools.pairwise(times)]
        if not gaps:
            continue
        usual = statistics.median(g for _, g in gaps)
        around = [g for a, g in gaps if a <= end and a + g >= start]
        worst = max(worst, max(around, default=usual) - usual)
    return worst


# --- one run with one fault ---------------------------------------------------------------


@dataclass
class Outcome:
    fault: str
    stalled: str
    lost: int | str
    completed: str
    note: str = ""


def lost_rows(out: Path, live: list[int], upto: int | None = None) -> int:
    """Rows missing or repeated for robots that were alive throughout: each should have
    one row per timestep up to the last one written (or ``upto``)."""
    table = rows(out)
    last = max((int(r["timestep"]) for r in table), default=-1) if upto is None else upto
    table = [r for r in table if int(r["timestep"]) <= last]
    lost = 0
    for k in live:
        steps = [int(r["timestep"]) for r in table if r["robot"] == str(k)]
        lost += (last + 1 - len(set(steps))) + (len(steps) - len(set(steps)))
    return lost


def completed(codes: dict[str, int], dead: tuple[str, ...] = ()) -> bool:
    """Whether the run ended as runs end: the world (after its final timestep), the
    recorder and every agent not killed exited 0."""
    return all(code == 0 for name, code in codes.items() if name not in dead)


class Run:
    """A run started by hand, observed; ``fault()`` is applied once it is under way."""

    def __init__(self, procs: Processes, tmp: Path, steps: int, deadline_s: float) -> None:
        self.procs, self.tmp, self.steps, self.deadline_s = procs, tmp, steps, deadline_s
        self.run, self.out = new_run_id(), tmp / "out"
        self.seen_path = tmp / "seen.txt"
        self.started: dict[str, subprocess.Popen[str]] = {}
        self.observer: subprocess.Popen[bytes] | None = None
        self.endpoint = ""

    def start(self) -> None:
        self.started = start_by_hand(self.procs, self.run, Path("paper"), self.out, ROBOTS,
                                     f"--steps={self.steps}", deadline_s=self.deadline_s)
        self.endpoint = option_of(self.started["world"].pid, "listen")
        self.observer = start_observer([self.endpoint], ["tcp/127.0.0.1:0"], self.run,
                                       self.seen_path)

    def seen(self) -> dict[int, dict[int, float]]:
        return arrivals(self.seen_path)

    def wait_for_step(self, t: int) -> None:
        wait_until(lambda: all(t in self.seen().get(k, {}) for k in ROBOTS), 120,
                   f"every robot at timestep {t}")

    def finish(self, timeout_s: float = 180.0) -> dict[str, int]:
        codes = {}
        for name, proc in self.started.items():
            try:
                codes[name] = self.procs.finish(proc, timeout_s)[0]
            except subprocess.TimeoutExpired:
                codes[name] = -999  # (killed when the run's Processes end)
        if self.observer is not None:
            if self.observer.poll() is None:
                self.observer.send_signal(signal.SIGTERM)
            self.observer.wait(10)
        return codes


KEEP: list[Path] = []  # --keep: where to copy each run's results folder


def with_run(steps: int, deadline_s: float, body: Callable[[Run], Outcome]) -> Outcome:
    with tempfile.TemporaryDirectory(prefix="cslam-faults-") as tmp, Processes() as procs:
        run = Run(procs, Path(tmp), steps, deadline_s)
        try:
            run.start()
            return body(run)
        finally:
            if run.observer is not None and run.observer.poll() is None:
                run.observer.kill()
            for keep in KEEP:
                if run.out.exists():
                    shutil.copytree(run.out, keep / f"{getattr(body, '__name__', 'run')}-"
                                    f"{run.run}")


def fault_time(run: Run) -> tuple[float, int]:
    """Wait until a third of the run is done; return the time and that timestep."""
    t = run.steps // 3
    run.wait_for_step(t)
    return time.monotonic(), t


def agent_sigkill(run: Run) -> Outcome:
    at, _ = fault_time(run)
    run.started[str(VICTIM)].kill()
    codes = run.finish()
    others = [k for k in ROBOTS if k != VICTIM]
    return Outcome("agent SIGKILL", f"{stall_s(run.seen(), others, at, at + 10):.2f}",
                   lost_rows(run.out, others), _yes(completed(codes, (str(VICTIM),))))


def agent_sigstop(run: Run) -> Outcome:
    at, _ = fault_time(run)
    victim = run.started[str(VICTIM)]
    os.kill(victim.pid, signal.SIGSTOP)
    time.sleep(5.0)
    os.kill(victim.pid, signal.SIGCONT)
    codes = run.finish()
    others = [k for k in ROBOTS if k != VICTIM]
    return Outcome("agent SIGSTOP 5 s", f"{stall_s(run.seen(), others, at, at + 15):.2f}",
                   lost_rows(run.out, ROBOTS), _yes(completed(codes)),
                   "lock-step: the world waits for a frozen agent whose token is there")


def world_kill(run: Run) -> Outcome:
    at, _ = fault_time(run)
    run.started["world"].kill()
    agents = {str(k): run.started[str(k)] for k in ROBOTS}
    codes = {k: run.procs.finish(p, 60)[0] for k, p in agents.items()}
    took = time.monotonic() - at
    run.started.pop("world")
    record = run.procs.finish(run.started.pop("record"), 60)[0]
    run.finish()
    ok = all(c == 0 for c in codes.values()) and record == 0
    last = max(int(r["timestep"]) for r in rows(run.out))
    # the world may die while it publishes its last timestep: not every robot got it
    return Outcome("world kill", "-", lost_rows(run.out, ROBOTS, last - 1),
                   "no (world killed)",
                   f"agents and recorder exit {'0' if ok else codes} within {took:.1f} s; "
                   f"rows counted up to the timestep before the world's last ({last})")


def recorder_restart(run: Run) -> Outcome:
    at, _ = fault_time(run)
    run.started["record"].kill()
    time.sleep(2.0)
    run.started["record"] = run.procs.start(
        "record", f"--run={run.run}", "--log-level=warning", f"--connect={run.endpoint}",
        "--listen=tcp/127.0.0.1:0", f"--out={run.out}", "--resume", "--quiet",
        "--no-progress", run=run.run)
    codes = run.finish()
    return Outcome("recorder restart", f"{stall_s(run.seen(), ROBOTS, at, at + 5):.2f}",
                   lost_rows(run.out, ROBOTS), _yes(completed(codes)))


def fuzz(run: Run, clean: Path, messages: int, duration_s: float) -> Outcome:
    """Spoiled messages on every robot's sensor, consensus and report keys, spread over
    the first ``duration_s`` seconds of the run."""
    rng = random.Random(1)
    config = build_config([run.endpoint], ["tcp/127.0.0.1:0"])
    run.wait_for_step(1)
    at = time.monotonic()
    with Bus.open(config, run.run) as bus:
        time.sleep(0.5)  # the agents link up with this peer (gossip)
        start = time.monotonic()
        for i in range(messages):
            k, t, kind = rng.choice(ROBOTS), rng.randrange(run.steps), rng.randrange(3)
            if kind == 0:
                key, good = robot_world_key(run.run, k, SENSE), sensor_data(
                    robot=k, t=t, nbrs=(), run=run.run)
            elif kind == 1:
                key, good = agent_key(run.run, k, CONSENSUS), consensus_msg(
                    random_particles(5, 3, seed=i), sender=k, t=t, run=run.run)
            else:
                key, good = agent_key(run.run, k, REPORT), report_msg(sender=k, t=t,
                                                                      run=run.run)
            bus.put(key, corrupt(encode(good), rng.choice(CATEGORIES), rng.randrange))
            lag = start + duration_s * (i + 1) / messages - time.monotonic()
            if lag > 0:
                time.sleep(lag)
        sending_s = time.monotonic() - start
    codes = run.finish()
    same = _results(run.out) == _results(clean)
    rejected = sum(1 for line in (run.out / "events.jsonl").read_text().splitlines()
                   if '"kind": "rejected"' in line)
    return Outcome(f"{messages:,} fuzzed msgs",
                   f"{stall_s(run.seen(), ROBOTS, at, at + sending_s):.2f}",
                   lost_rows(run.out, ROBOTS), _yes(completed(codes)),
                   f"results {'unchanged' if same else 'CHANGED'}; {rejected} rejections "
                   "logged (a bad report is refused by the world, the recorder and the "
                   "robot's neighbours; one on a key no one listens to is never delivered)")


def veth_down(steps: int, deadline_s: float, down_s: float,
              between_hosts: bool = False) -> Outcome:
    """Four robots side by side (tests/live_support.write_row), linked to and detecting
    each other throughout, each in a namespace of its own, in real time (10 timesteps a
    second: in lock-step, alone, they would finish the run inside the cut); robot 1's
    links to the other three agents down for ``down_s`` from timestep 60 (its link to
    the world stays up). ``between_hosts``: without shared memory."""
    name = f"veth link down {down_s:g} s" + (" between hosts" if between_hosts else "")
    reason = netns.unavailable()
    if reason is not None:
        return Outcome(name, "-", "-", "-", f"skipped: {reason}")
    robots = [1, 2, 3, 4]
    with tempfile.TemporaryDirectory(prefix="cslam-faults-") as tmp, \
            Processes() as procs, netns.mesh(robots) as net:
        tmp_path = Path(tmp)
        config = tmp_path / "zenoh.json5"
        config.write_text(netns.ZENOH_CONFIG_BETWEEN_HOSTS if between_hosts
                          else netns.ZENOH_CONFIG)
        run, out, seen = new_run_id(), tmp_path / "out", tmp_path / "seen.txt"
        scenario = write_row(tmp_path / "row.toml", len(robots), steps=steps)
        started, world = netns.start_in_namespaces(procs, net, run, scenario, out, config,
                                                   robots, "--realtime", "--rate=2",
                                                   deadline_s=deadline_s)
        listen = [f"tcp/{net.address('w', f'a{k}')}:{_port()}" for k in robots]
        observer = start_observer(world, listen, run, seen, net.exec_prefix("w"))
        try:
            wait_until(lambda: all(60 in arrivals(seen).get(k, {}) for k in robots), 120,
                       "timestep 60")
            at = time.monotonic()
            net.cut_for("a1", [f"a{k}" for k in robots[1:]], down_s)
            codes = {name: procs.finish(p, 180)[0] for name, p in started.items()}
        finally:
            if observer.poll() is None:
                observer.send_signal(signal.SIGTERM)
            observer.wait(10)
        modes = "".join("m" if r["mode"] == "multi" else "s"
                        for r in rows(out) if r["robot"] == "1")
        cut_from = modes.find("s", 60)
        back = modes.find("m", cut_from)
        note = (f"4 robots, robot 1 cut off from the other agents: single for "
                f"{back - cut_from} timesteps, then consensus again"
                if cut_from >= 0 and back > cut_from else f"modes of robot 1: {modes}")
        return Outcome(name, f"{stall_s(arrivals(seen), robots, at, at + down_s + 2):.2f}",
                       lost_rows(out, robots), _yes(set(codes.values()) == {0}), note)


def _port() -> int:
    from cslam.launcher import free_port

    return free_port()


def _results(out: Path) -> list[tuple[str, ...]]:
    with (out / "metrics.csv").open() as f:
        return sorted(tuple(r[c] for c in RESULT_COLUMNS) for r in csv.DictReader(f))


def _yes(ok: bool) -> str:
    return "yes" if ok else "no"


def baseline(run: Run, keep: Path) -> Outcome:
    start = time.monotonic()
    codes = run.finish()
    wall = time.monotonic() - start
    keep.mkdir(parents=True, exist_ok=True)
    (keep / "metrics.csv").write_bytes((run.out / "metrics.csv").read_bytes())
    gaps = [statistics.median(b - a for a, b in itertools.pairwise(ts))
            for ts in ([v for _, v in sorted(s.items())] for s in run.seen().values())]
    return Outcome("none (baseline)", "0.00", lost_rows(run.out, ROBOTS),
                   _yes(completed(codes)),
                   f"{wall:.1f} s, a report every {1000 * statistics.median(gaps):.0f} ms")


def table(outcomes: list[Outcome]) -> str:
    head = ("fault", "others stalled (s)", "rows lost (live robots)", "run completed", "note")
    cells = [head] + [(o.fault, o.stalled, str(o.lost), o.completed, o.note)
                      for o in outcomes]
    widths = [max(len(c[i]) for c in cells) for i in range(len(head))]
    lines = [" | ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip()
             for row in cells]
    lines.insert(1, "-+-".join("-" * w for w in widths))
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=240)
    parser.add_argument("--deadline", type=float, default=2.0,
                        help="the consensus deadline of every process (s)")
    parser.add_argument("--keep", type=Path, help="copy each run's results folder there")
    parser.add_argument("--only", help="comma-separated faults to run (baseline always): "
                        "sigkill,sigstop,world,recorder,veth,hosts,fuzz")
    parser.add_argument("--observe", nargs=2, metavar=("RUN", "OUT"), help=argparse.SUPPRESS)
    parser.add_argument("--connect", action="append", default=[], help=argparse.SUPPRESS)
    parser.add_argument("--listen", action="append", default=[], help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.observe:
        observe(args.connect, args.listen, args.observe[0], Path(args.observe[1]))
        return
    steps, deadline = args.steps, args.deadline
    if args.keep is not None:
        args.keep.mkdir(parents=True, exist_ok=True)
        KEEP.append(args.keep)
    only = set(args.only.split(",")) if args.only else None
    outcomes: list[Outcome] = []
    with tempfile.TemporaryDirectory(prefix="cslam-clean-") as keep:
        clean = Path(keep)
        timing: dict[str, float] = {}

        def clean_run(run: Run) -> Outcome:
            started = time.monotonic()
            outcome = baseline(run, clean)
            timing["wall"] = time.monotonic() - started
            return outcome

        faults: list[tuple[str, Callable[[], Outcome]]] = [
            ("baseline", lambda: with_run(steps, deadline, clean_run)),
            ("sigkill", lambda: with_run(steps, deadline, agent_sigkill)),
            ("sigstop", lambda: with_run(steps, deadline, agent_sigstop)),
            ("world", lambda: with_run(steps, deadline, world_kill)),
            ("recorder", lambda: with_run(steps, deadline, recorder_restart)),
            ("veth", lambda: veth_down(steps, deadline, 10.0)),
            ("hosts", lambda: veth_down(steps, deadline, 10.0, between_hosts=True)),
            ("fuzz", lambda: with_run(steps, deadline, lambda run: fuzz(
                run, clean, FUZZ_MESSAGES, 0.8 * timing["wall"])))]
        for name, go in faults:
            if name == "baseline" or only is None or name in only:
                print(f"... {name}", file=sys.stderr, flush=True)
                outcomes.append(go())
    print(f"paper scenario, 4 robots, {steps} timesteps, lock-step, deadline {deadline:g} s")
    print(table(outcomes))


if __name__ == "__main__":
    main()
