"""Helpers of the dashboard and link-drop tests: a scenario of two robots linked the
whole time, and `cslam` under a pseudo-terminal."""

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

from tests.runtime_support import Robot, cslam, write_scenario

PAIR: list[Robot] = [  # side by side, 8 m apart: linked and detecting each other throughout
    (1, (10.0, 10.0, 0.0), [(50.0, 10.0), (50.0, 50.0), (10.0, 50.0)]),
    (2, (10.0, 18.0, 0.0), [(42.0, 18.0), (42.0, 42.0), (18.0, 42.0)]),
]


def write_pair(path: Path, steps: int) -> Path:
    """The PAIR scenario, with all-round detection (their frames merge within 3 s)."""
    write_scenario(path, PAIR, steps=steps)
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
