"""Helpers of the live tests: a scenario of two robots linked the whole time, `cslam`
under a pseudo-terminal, and a world played by the test for one real agent."""

from __future__ import annotations

import fcntl
import os
import pty
import select
import struct
import subprocess
import termios
import time
from pathlib import Path

import zenoh

from cslam.launcher import free_port
from protocol import Report, decode, encode
from protocol.bus import Bus, Incoming, Presence
from protocol.keys import AGENT, CONFIG, CONSENSUS, REPORT, SENSE, WORLD, agent_key, robot_world_key
from protocol.session import build_config
from tests.factories import agent_config, sensor_data
from tests.runtime_support import Processes, Robot, cslam, write_scenario

PAIR: list[Robot] = [  # side by side, 8 m apart: linked and detecting each other throughout
    (1, (10.0, 10.0, 0.0), [(50.0, 10.0), (50.0, 50.0), (10.0, 50.0)]),
    (2, (10.0, 18.0, 0.0), [(42.0, 18.0), (42.0, 42.0), (18.0, 42.0)]),
]


def write_pair(path: Path, steps: int) -> Path:
    """The PAIR scenario, with all-round detection (their frames merge within 3 s)."""
    return _all_round(write_scenario(path, PAIR, steps=steps))


def write_row(path: Path, robots: int, steps: int) -> Path:
    """Robots side by side, 6 m apart, on the same route shifted: linked to and
    detecting each other throughout (all-round detection), like PAIR for any number."""
    route = [(1 + k, (10.0, 10.0 + 6 * k, 0.0),
              [(50.0, 10.0 + 6 * k), (50.0, 30.0 + 6 * k), (10.0, 30.0 + 6 * k)])
             for k in range(robots)]
    return _all_round(write_scenario(path, route, steps=steps))


def _all_round(path: Path) -> Path:
    """The scenario file at ``path`` with all-round detection."""
    with path.open("a") as f:
        f.write("\n[detect]\nfov_deg = 360.0\n")
    return path


def run_in_terminal(*args: str, columns: int = 120, lines: int = 50,
                    timeout_s: float = 60.0) -> tuple[int, str]:
    """Run ``cslam <args>`` with a pseudo-terminal of that size as its stdin, stdout
    and stderr; return its exit code and everything it wrote (escape codes and all).
    The process is killed if it runs longer than ``timeout_s``."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", lines, columns, 0, 0))
    proc = subprocess.Popen(cslam(*args), stdin=slave, stdout=slave, stderr=slave,
                            start_new_session=True, env={**os.environ, "TERM": "xterm"})
    os.close(slave)
    out = bytearray()
    until = time.monotonic() + timeout_s
    try:
        while time.monotonic() < until:
            ready, _, _ = select.select([master], [], [], 0.2)
            try:
                data = os.read(master, 1 << 16) if ready else b""
            except OSError:  # the terminal closed: every writer has exited
                break
            if ready and not data:
                break
            out += data
            if not ready and proc.poll() is not None:
                break
        return proc.wait(timeout=max(until - time.monotonic(), 0.1)), out.decode(
            errors="replace")
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, 9)
            proc.wait()
        os.close(master)


class FakeWorld:
    """The test as the world of a run with robot 1 only: it serves robot 1's
    configuration, sends its sensor data and reads its reports."""

    def __init__(self, run: str, procs: Processes, deadline_s: float) -> None:
        self.run, port = run, free_port()
        self.bus = Bus.open(build_config([], [f"tcp/127.0.0.1:{port}"]), run)
        config = encode(agent_config(run=run, robot=1, iterations=2))
        self.bus.answer(robot_world_key(run, "*", CONFIG),
                        lambda q: q.reply(robot_world_key(run, 1, CONFIG), config))
        self.bus.subscribe(agent_key(run, 1, REPORT), REPORT)
        self.bus.watch(AGENT)
        self.bus.announce(WORLD, 0)
        self.agent = procs.start("agent", "--id=1", f"--run={run}", f"--deadline={deadline_s}",
                                 f"--connect=tcp/127.0.0.1:{port}",
                                 "--listen=tcp/127.0.0.1:0", "--log-level=warning", run=run)
        ev = self.bus.next(30.0)
        assert isinstance(ev, Presence) and (ev.role, ev.ident, ev.alive) == (AGENT, 1, True)
        self._publishers: dict[int, zenoh.Publisher] = {}

    def send(self, t: int, nbrs: tuple[int, ...]) -> None:
        """Send robot 1's data of timestep t."""
        self.bus.put(robot_world_key(self.run, 1, SENSE),
                     encode(sensor_data(robot=1, t=t, nbrs=nbrs, run=self.run)))

    def report(self, t: int) -> Report:
        """Robot 1's report of timestep t (earlier ones are skipped)."""
        while True:
            ev = self.bus.next(30.0)
            assert ev is not None, f"no report of timestep {t}"
            if isinstance(ev, Incoming):
                rep = decode(ev.payload, expect=Report)
                assert isinstance(rep, Report)
                if rep.t == t:
                    return rep

    def step(self, t: int, nbrs: tuple[int, ...]) -> Report:
        """Send robot 1's data of timestep t; return its report of t."""
        self.send(t, nbrs)
        return self.report(t)

    def publisher(self, robot: int) -> zenoh.Publisher:
        """A publisher on robot ``robot``'s consensus key."""
        if robot not in self._publishers:
            self._publishers[robot] = self.bus.session.declare_publisher(
                agent_key(self.run, robot, CONSENSUS))
        return self._publishers[robot]

    def heard_by_agent(self, robot: int) -> bool:
        """Whether anyone (the agent) subscribes to robot ``robot``'s consensus key."""
        return self.publisher(robot).matching_status.matching

    def close(self) -> None:
        """Undeclare the publishers and close the session (the agent then stops)."""
        for pub in self._publishers.values():
            pub.undeclare()
        self.bus.close()
