"""`cslam run`: the world, the recorder and one agent per robot as separate processes.

Each child is a fresh interpreter started with ``subprocess`` (never a fork of this
process), in its own process group, and asked by the kernel to end if this process
dies. They meet over Zenoh on 127.0.0.1 only: the world listens on a free port picked
at start (below the kernel's ephemeral ports, see ``free_port``), the others connect to
it and listen on ports of their own that gossip scouting makes known (multicast
scouting is off). The world waits for every agent and
the recorder, steps to the end and leaves; then the agents and the recorder leave.

Scheduling: in lock-step, every child runs under Linux's batch policy (``SCHED_BATCH``):
a process woken by a message does not preempt the one running, so each runs its slice
out with its caches warm. The default run took 8% less time, the 32-robot run 6% less;
results are the same. In real time the children keep the normal policy, which favours
the process just woken.

Stopping: when the recorder or the world fails, or on Ctrl-C or SIGTERM, every child
gets SIGINT (the recorder then writes the summary), and what is still there after
``STOP_GRACE_S`` is killed. An agent that dies does not stop the run: the world and
the other agents go on without it.

Watching: given a ``Watcher`` (the live dashboard), ``run_children`` lets it take the
run's messages between its looks at the children, and shows it what the children
write on stderr, line by line (so that their logs do not break a live view).
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import logging
import os
import queue
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Protocol

from agents import kernels

log = logging.getLogger("cslam.run")

STOP_GRACE_S = 10.0  # how long children may take to leave once the world is done
POLL_S = 0.05  # how often the children are looked at
HOST = "127.0.0.1"
_PR_SET_PDEATHSIG = 1
# The ports the kernel hands out to sockets bound to port 0 and to outgoing connections
# (Linux); ``free_port`` picks below them, from PORT_FLOOR on.
EPHEMERAL_RANGE = Path("/proc/sys/net/ipv4/ip_local_port_range")
PORT_FLOOR = 20000


def ephemeral_ports() -> tuple[int, int] | None:
    """The kernel's range of ephemeral ports, or None where it cannot be read."""
    try:
        low, high = (int(x) for x in EPHEMERAL_RANGE.read_text().split())
    except (OSError, ValueError):
        return None
    return low, high


def free_port(host: str = HOST) -> int:
    """A TCP port that is free on ``host`` now, for a child to listen on.

    It lies below the kernel's ephemeral range where there is room: a port of that
    range, free now, can go to any socket bound to port 0 or connecting out before the
    child binds it a second later, and with eight runs starting at once one did (the
    world could not listen). Below the range only another explicit pick can take it.
    """
    span = ephemeral_ports()
    if span is not None and span[0] > PORT_FLOOR:
        pick = random.Random()  # not a stream of the simulation
        for _ in range(100):
            port = pick.randrange(PORT_FLOOR, span[0])
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
                try:
                    s.bind((host, port))
                except OSError:  # in use
                    continue
            return port
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def _end_with_parent() -> None:
    """In the child, before exec: get SIGTERM when the parent dies (Linux)."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


def _batch_child() -> None:
    """``_end_with_parent``, and the batch scheduling policy for the child and every
    thread it starts (Linux; elsewhere the normal one)."""
    _end_with_parent()
    if hasattr(os, "SCHED_BATCH"):
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))


@dataclass
class Child:
    """One started process."""

    name: str
    proc: subprocess.Popen[bytes]

    def signal(self, sig: int) -> None:
        """Send ``sig`` to the child's whole process group, if it is still there."""
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, sig)


@dataclass(frozen=True)
class Plan:
    """What to start: the argument lists of each child's ``cslam`` subcommand, and
    the endpoint the world listens on."""

    world: list[str]
    recorder: list[str]
    agents: dict[int, list[str]]
    endpoint: str
    batch: bool = False  # run them under the batch scheduling policy


def plan(robot_ids: Sequence[int], world_options: list[str], run: str, out: Path,
         deadline_s: float, zenoh_config: Path | None, progress: bool,
         batch: bool = False) -> Plan:
    """The children of a run on 127.0.0.1; ``world_options`` select the scenario and
    the stepping; ``batch`` for a lock-step run (see the module docstring)."""
    endpoint = f"tcp/{HOST}:{free_port()}"
    common = ["--run", run, "--log-level", "warning", "--connect-timeout", "30",
              "--join-timeout", "60"]
    if zenoh_config is not None:
        common.append(f"--zenoh-config={zenoh_config}")
    joiner = [*common, f"--connect={endpoint}", f"--listen=tcp/{HOST}:0"]
    return Plan(
        world=["world", *world_options, *common, f"--listen={endpoint}",
               "--expect-recorder", f"--deadline={deadline_s:g}"],
        recorder=["record", *joiner, f"--out={out}", "--quiet",
                  "--progress" if progress else "--no-progress"],
        agents={k: ["agent", f"--id={k}", *joiner, f"--deadline={deadline_s:g}"]
                for k in robot_ids},
        endpoint=endpoint, batch=batch)


class Watcher(Protocol):
    """What watches a run while it goes on (the live dashboard)."""

    def watch(self, timeout_s: float) -> None:
        """Take the run's messages for ``timeout_s`` seconds."""

    def print(self, line: str) -> None:
        """Show a line a child wrote on stderr."""


class Relay:
    """The lines the children write on stderr, read by one thread per child and handed
    to the main thread with ``drain``."""

    def __init__(self) -> None:
        self._lines: queue.SimpleQueue[str] = queue.SimpleQueue()
        self._threads: list[threading.Thread] = []

    def follow(self, stream: IO[bytes]) -> None:
        """Read ``stream`` to its end in a thread of its own."""
        thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        thread.start()
        self._threads.append(thread)

    def _read(self, stream: IO[bytes]) -> None:
        with stream:
            for raw in stream:
                self._lines.put(raw.decode(errors="replace").rstrip())

    def drain(self, wait_s: float = 0.0) -> list[str]:
        """The lines read so far; with ``wait_s``, after waiting that long at most for
        every stream to end (the children have exited)."""
        until = time.monotonic() + wait_s
        for thread in self._threads:
            thread.join(max(until - time.monotonic(), 0.0))
        lines = []
        while not self._lines.empty():
            lines.append(self._lines.get())
        return lines


class Launch:
    """The children of one run; a context manager that leaves none behind."""

    def __init__(self, relay: Relay | None = None) -> None:
        self.children: list[Child] = []
        self.relay = relay

    def __enter__(self) -> Launch:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self, name: str, argv: list[str], batch: bool = False) -> Child:
        """Start ``cslam <argv>`` as a child named ``name`` (its stderr to the relay,
        if there is one), under the batch scheduling policy if ``batch``."""
        proc = subprocess.Popen([sys.executable, "-m", "cslam", *argv],
                                stdin=subprocess.DEVNULL, start_new_session=True,
                                stderr=None if self.relay is None else subprocess.PIPE,
                                preexec_fn=_batch_child if batch else _end_with_parent)
        if self.relay is not None and proc.stderr is not None:
            self.relay.follow(proc.stderr)
        child = Child(name, proc)
        self.children.append(child)
        return child

    def stop(self, patience_s: float = 0.0, grace_s: float = STOP_GRACE_S) -> None:
        """Give the children ``patience_s`` to end by themselves, then ask those still
        running to stop (SIGINT), and kill what is left after ``grace_s``. Ctrl-C and
        SIGTERM wait until this is done."""
        held = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
        try:
            self._wait(patience_s)
            for c in self._running():
                c.signal(signal.SIGINT)
            self._wait(grace_s)
            for c in self._running():
                log.warning("%s did not stop; killed", c.name)
                c.signal(signal.SIGKILL)
                c.proc.wait()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, held)

    def _running(self) -> list[Child]:
        return [c for c in self.children if c.proc.poll() is None]

    def _wait(self, timeout_s: float) -> None:
        until = time.monotonic() + timeout_s
        for c in self._running():
            try:
                c.proc.wait(timeout=max(until - time.monotonic(), 0.0))
            except subprocess.TimeoutExpired:
                return


def _describe(code: int) -> str:
    return f"signal {-code}" if code < 0 else f"code {code}"


def run_children(children: Plan, watcher: Watcher | None = None) -> tuple[list[str], bool]:
    """Start the children and wait until the run is over, letting ``watcher`` (if any)
    watch it; return the failures (one line each) and whether one was fatal (the
    world's or the recorder's). On Ctrl-C or SIGTERM, stops them and raises
    ``KeyboardInterrupt``."""
    relay = Relay() if watcher is not None else None
    try:
        with Launch(relay) as launch:
            failures, fatal = _supervise(launch, children, watcher)
            launch.stop(patience_s=STOP_GRACE_S)
    finally:
        if watcher is not None and relay is not None:
            for line in relay.drain(wait_s=1.0):
                watcher.print(line)
    return failures, fatal


def _supervise(launch: Launch, children: Plan, watcher: Watcher | None
               ) -> tuple[list[str], bool]:
    """Start the children and look at them until the recorder has exited (or not
    after the world by ``STOP_GRACE_S``)."""
    failures: list[str] = []
    fatal = False
    batch = children.batch
    world = launch.start("the world", children.world, batch)
    recorder = launch.start("the recorder", children.recorder, batch)
    if children.agents and kernels.AVAILABLE:
        # Compile (or load) the kernels once here, while the world starts: on a cold
        # cache 32 agents compiling them at once outlasted the world's join timeout.
        kernels.warm_up()
    watched = [world] + [launch.start(f"agent {k}", argv, batch)
                         for k, argv in children.agents.items()]
    world_done: float | None = None
    while recorder.proc.poll() is None:
        for c in [c for c in watched if c.proc.poll() is not None]:
            watched.remove(c)
            if c.proc.returncode != 0:
                failures.append(f"{c.name} exited with {_describe(c.proc.returncode)}")
                fatal = fatal or c is world
        if world.proc.poll() is not None:
            world_done = world_done or time.monotonic()
            if time.monotonic() > world_done + STOP_GRACE_S:
                failures.append("the recorder did not finish after the world left")
                return failures, True
        if watcher is None or launch.relay is None:
            time.sleep(POLL_S)
            continue
        watcher.watch(POLL_S)
        for line in launch.relay.drain():
            watcher.print(line)
    if recorder.proc.returncode != 0:
        failures.append(f"the recorder exited with {_describe(recorder.proc.returncode)}")
        fatal = True
    return failures, fatal


def read_summary(out: Path) -> dict[str, Any] | None:
    """The summary.json of a results folder, or None if there is none."""
    path = out / "summary.json"
    return json.loads(path.read_text()) if path.exists() else None
