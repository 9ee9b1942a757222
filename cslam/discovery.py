"""How `cslam dashboard`, `cslam drop` and `cslam restore` find the run to talk to.

While `cslam run` goes on, it records the run in a small JSON file, ``current.json`` in
``$XDG_RUNTIME_DIR/cslam/`` (else ``~/.cache/cslam/``): the run id, the world's
endpoint, the launcher's process id and the results folder. It removes the file when
the run ends. The commands look there first; ``--connect ENDPOINT`` names any other
run (with ``--run ID`` when more than one world is there). A file whose launcher is no
longer running is stale: the command says so in one line and removes it.
"""

from __future__ import annotations

import contextlib
import json
import os
import threading
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import zenoh

from protocol.bus import Bus
from protocol.keys import WORLD, alive_key, parse_key
from protocol.session import SessionError, build_config, open_session

FILE_NAME = "current.json"
SETTLE_S = 0.3  # how long to look for more runs once one world is seen


def current_file() -> Path:
    """Where the run started on this machine is recorded."""
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    base = Path(runtime) if runtime else Path.home() / ".cache"
    return base / "cslam" / FILE_NAME


@dataclass(frozen=True)
class RunRecord:
    """What ``current.json`` holds."""

    run: str
    endpoint: str
    pid: int
    out: str
    started: float


@contextlib.contextmanager
def registered(run: str, endpoint: str, out: Path) -> Iterator[Path]:
    """Within the block, ``current.json`` names this run (replacing any other); on
    leaving it is removed, unless another run has replaced it since."""
    path = current_file()
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    record = RunRecord(run, endpoint, os.getpid(), str(out), time.time())
    partial = path.with_name(f".{FILE_NAME}.{os.getpid()}")
    partial.write_text(json.dumps(asdict(record)) + "\n")
    partial.replace(path)  # atomic: a reader sees the old file or the new one
    try:
        yield path
    finally:
        with contextlib.suppress(OSError, SessionError):
            if _read(path) == record:
                path.unlink()


def _read(path: Path) -> RunRecord:
    """The record in ``path``; ``SessionError`` if there is none or it is not one."""
    try:
        data = json.loads(path.read_text())
        return RunRecord(run=str(data["run"]), endpoint=str(data["endpoint"]),
                         pid=int(data["pid"]), out=str(data["out"]),
                         started=float(data["started"]))
    except FileNotFoundError:
        raise SessionError(f"no run found on this machine ({path} does not exist): start "
                           "one with `cslam run`, or name one with --connect ENDPOINT"
                           ) from None
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise SessionError(f"{path} is not a run record ({type(err).__name__}); remove it, "
                           "or name a run with --connect ENDPOINT") from None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's process
    return True


def current_run() -> RunRecord:
    """The run started on this machine; ``SessionError`` (one line) if there is none or
    its record is stale (which is then removed)."""
    path = current_file()
    record = _read(path)
    if not _alive(record.pid):
        with contextlib.suppress(OSError):
            path.unlink()
        raise SessionError(f"the run {record.run} recorded in {path} is gone (its launcher, "
                           f"process {record.pid}, has ended): start one with `cslam run`, "
                           "or name one with --connect ENDPOINT")
    return record


def runs_at(session: zenoh.Session, timeout_s: float) -> list[str]:
    """The ids of the runs whose world the session sees within ``timeout_s`` (and
    ``SETTLE_S`` after the first one), sorted."""
    runs: set[str] = set()
    seen = threading.Event()

    def on_token(sample: zenoh.Sample) -> None:
        with contextlib.suppress(ValueError):
            runs.add(parse_key(str(sample.key_expr)).run)
            seen.set()

    sub = session.liveliness().declare_subscriber(
        alive_key("*", WORLD, "*"), zenoh.handlers.Callback(on_token, indirect=False),
        history=True)
    if seen.wait(timeout_s):
        time.sleep(SETTLE_S)
    sub.undeclare()
    return sorted(runs)


def open_run(connect: list[str], run: str | None, listen: list[str],
             zenoh_config: Path | None, timeout_s: float) -> Bus:
    """A bus on the run named by ``connect`` and ``run`` (either may be empty: see the
    module docstring); ``SessionError`` (one line) if there is no such run."""
    if not connect:
        record = current_run()
        if run is not None and run != record.run:
            raise SessionError(f"run {run} is not the run on this machine ({record.run}): "
                               "name its endpoint with --connect ENDPOINT")
        connect, run = [record.endpoint], record.run
    session = open_session(build_config(connect, listen, zenoh_config, timeout_s))
    if run is None:
        found = runs_at(session, timeout_s)
        if len(found) != 1:
            session.close()
            where = ", ".join(connect)
            if found:
                raise SessionError(f"several runs at {where} ({', '.join(found)}): choose "
                                   "one with --run ID")
            raise SessionError(f"no run at {where}: no world there within {timeout_s:g} s")
        run = found[0]
    return Bus(session, run)
