"""Helpers of the runtime tests: small scenario files, `cslam` processes that are always
cleaned up, and a look at which processes of a run are still there.

Everything talks on 127.0.0.1, on ports chosen at run time, with multicast scouting
off (the runtime's default).
"""

from __future__ import annotations

import contextlib
import csv
import os
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from types import TracebackType
from typing import IO, Self

from protocol.bus import BusEvent

Robot = tuple[int, tuple[float, float, float], list[tuple[float, float]]]

ONE: list[Robot] = [(1, (10.0, 10.0, 0.0), [(40.0, 10.0), (40.0, 40.0)])]
TWO: list[Robot] = [*ONE, (2, (20.0, 12.0, 3.14), [(10.0, 40.0), (40.0, 40.0)])]
THREE: list[Robot] = [*TWO, (3, (30.0, 20.0, 1.57), [(30.0, 50.0), (10.0, 10.0)])]
SIX: list[Robot] = [  # two triangles of neighbours that pass each other
    (1, (15.0, 15.0, 0.0), [(45.0, 15.0), (45.0, 45.0)]),
    (2, (30.0, 10.0, 1.57), [(30.0, 50.0), (10.0, 30.0)]),
    (3, (45.0, 15.0, 3.14), [(15.0, 15.0), (15.0, 45.0)]),
    (4, (15.0, 45.0, 0.0), [(45.0, 45.0), (45.0, 15.0)]),
    (5, (30.0, 50.0, -1.57), [(30.0, 10.0), (50.0, 30.0)]),
    (6, (45.0, 45.0, 3.14), [(15.0, 45.0), (15.0, 15.0)]),
]


def write_scenario(path: Path, robots: list[Robot], steps: int = 30, seed: int = 5,
                   particles: int = 15, method: str = "posterior",
                   encoding: str = "full") -> Path:
    """A scenario in a 60 m x 60 m world with 30 landmarks drawn from the seed."""
    lines = [f'name = "{path.stem}"', f"seed = {seed}", f"steps = {steps}", "",
             "[world]", "size = [60.0, 60.0]", "landmark_count = 30", "",
             "[filter]", f"particles = {particles}", "",
             "[consensus]", f'method = "{method}"', f'encoding = "{encoding}"', ""]
    for rid, start, waypoints in robots:
        lines += ["[[robots]]", f"id = {rid}", f"start = {list(start)}",
                  f"waypoints = {[list(w) for w in waypoints]}", ""]
    path.write_text("\n".join(lines))
    return path


class ScriptBus:
    """A bus of run ``run`` for a process shell under test, without a network: ``next``
    hands out ``events`` one per call (a number: nothing, for that many seconds), then
    nothing; ``fetch`` answers ``fetched``; what is subscribed is kept in ``keys``, what
    is published is dropped."""

    def __init__(self, run: str, events: Sequence[BusEvent | float],
                 fetched: bytes = b"") -> None:
        self.run = run
        self._events = deque(events)
        self._fetched = fetched
        self.keys: list[str] = []

    def subscribe(self, key: str, channel: str) -> None:
        self.keys.append(key)

    def watch(self, role: str) -> None:
        pass

    def announce(self, role: str, ident: int) -> None:
        pass

    def fetch(self, key: str, timeout_s: float) -> bytes:
        return self._fetched

    def query(self, key: str, channel: str, params: dict[str, str]) -> None:
        pass

    def put(self, key: str, payload: bytes) -> None:
        pass

    def next(self, timeout_s: float | None) -> BusEvent | None:
        ev = self._events.popleft() if self._events else timeout_s or 0.0
        if isinstance(ev, float):
            time.sleep(ev)
            return None
        return ev


def new_run_id() -> str:
    """A run id no other test uses (it also names the run's processes)."""
    return f"test-{uuid.uuid4().hex[:12]}"


def cslam(*args: str) -> list[str]:
    """The command line of ``cslam <args>`` in this interpreter."""
    return [sys.executable, "-m", "cslam", *args]


def processes_of(run: str) -> list[int]:
    """The ids of the processes whose command line names run ``run``."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if any(run.encode() in arg for arg in argv):
            found.append(int(entry.name))
    return found


def wait_until(check: Callable[[], bool], timeout_s: float, what: str) -> None:
    """Poll ``check`` until it holds; fail the test after ``timeout_s``."""
    until = time.monotonic() + timeout_s
    while not check():
        if time.monotonic() > until:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(0.02)


def rows(out: Path) -> list[dict[str, str]]:
    """The rows of a results folder's metrics.csv (none if there is none yet)."""
    path = out / "metrics.csv"
    if not path.exists():
        return []
    with path.open() as f:
        return list(csv.DictReader(f))


class Processes:
    """`cslam` processes started by a test, each in its own process group; on leaving
    the ``with`` block every one still running, and every process of the runs they
    named, is killed."""

    def __init__(self) -> None:
        self.started: list[subprocess.Popen[str]] = []
        self.runs: list[str] = []
        self._output: dict[int, tuple[IO[str], IO[str]]] = {}  # pid -> stdout, stderr
        self._files = contextlib.ExitStack()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        for proc in self.started:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        self._files.close()
        for run in self.runs:
            for pid in processes_of(run):
                os.kill(pid, signal.SIGKILL)

    def start(self, *args: str, run: str, env: dict[str, str] | None = None,
              prefix: Sequence[str] = ()) -> subprocess.Popen[str]:
        """Start ``cslam <args>`` of run ``run``, its output captured, with ``env``
        added to the environment and the command after ``prefix`` (e.g. ``ip netns
        exec NAME``)."""
        self.runs.append(run)
        # Output to files, not pipes: a process that writes much (a flood of warnings)
        # must not block on a pipe nobody reads yet.
        out, err = (self._files.enter_context(tempfile.TemporaryFile("w+"))  # noqa: SIM115
                    for _ in "12")
        proc = subprocess.Popen([*prefix, *cslam(*args)], stdin=subprocess.DEVNULL,
                                stdout=out, stderr=err, text=True, start_new_session=True,
                                env={**os.environ, **(env or {})})
        self.started.append(proc)
        self._output[proc.pid] = (out, err)
        return proc

    def finish(self, proc: subprocess.Popen[str], timeout_s: float) -> tuple[int, str]:
        """Wait for ``proc``; return its exit code and its stderr."""
        proc.wait(timeout=timeout_s)
        return proc.returncode, self._read(proc, 1)

    def stdout(self, proc: subprocess.Popen[str], timeout_s: float) -> str:
        """Wait for ``proc``; return what it wrote on stdout."""
        proc.wait(timeout=timeout_s)
        return self._read(proc, 0)

    def _read(self, proc: subprocess.Popen[str], stream: int) -> str:
        f = self._output[proc.pid][stream]
        f.seek(0)
        return f.read()


def pid_of(run: str, marker: str) -> int:
    """The one process of run ``run`` whose command line has an argument ``marker``
    (e.g. ``--id=2``, ``world``)."""
    found = [pid for pid in processes_of(run)
             if marker.encode() in Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")]
    assert len(found) == 1, f"{len(found)} processes with {marker} in run {run}"
    return found[0]


def option_of(pid: int, name: str) -> str:
    """The value of option ``--name=VALUE`` on process ``pid``'s command line."""
    prefix = f"--{name}=".encode()
    for arg in Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0"):
        if arg.startswith(prefix):
            return arg[len(prefix):].decode()
    raise AssertionError(f"process {pid} has no --{name}=")


def start_by_hand(procs: Processes, run: str, scenario: Path, out: Path, robots: list[int],
                  *world_options: str, deadline_s: float = 2.0
                  ) -> dict[str, subprocess.Popen[str]]:
    """The processes of a run started one by one, as on several hosts: the world
    (listening on a free port of 127.0.0.1, waiting for a recorder), the recorder
    writing to ``out`` and one agent per robot; by name (``world``, ``record``, ``1``)."""
    from cslam.launcher import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    common = [f"--run={run}", "--log-level=warning"]
    joiner = [*common, f"--connect={endpoint}", "--listen=tcp/127.0.0.1:0",
              "--connect-timeout=30"]
    started = {"world": procs.start("world", f"--scenario={scenario}", *world_options,
                                    *common, f"--listen={endpoint}", "--expect-recorder",
                                    f"--deadline={deadline_s:g}", run=run)}
    started["record"] = procs.start("record", *joiner, f"--out={out}", "--quiet",
                                    "--no-progress", run=run)
    for k in robots:
        started[str(k)] = procs.start("agent", f"--id={k}", *joiner,
                                      f"--deadline={deadline_s:g}", run=run)
    return started
