"""Graceful stop: SIGINT or SIGTERM to any process of a run finishes what it is doing,
writes what it owns and exits; `cslam run` leaves no process behind, whatever dies."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import pytest

from tests.live_support import write_pair
from tests.runtime_support import (
    Processes,
    new_run_id,
    pid_of,
    processes_of,
    rows,
    start_by_hand,
    wait_until,
)


def _contiguous(out: Path, robot: str) -> list[int]:
    steps = [int(r["timestep"]) for r in rows(out) if r["robot"] == robot]
    assert steps == list(range(len(steps))), f"robot {robot}: rows missing or repeated"
    return steps


@pytest.mark.parametrize(("name", "sig"), [("world", signal.SIGTERM), ("1", signal.SIGTERM),
                                           ("1", signal.SIGINT), ("record", signal.SIGTERM)])
def test_a_signal_to_one_process_stops_it_cleanly_and_the_rest_carry_on_or_end(
        procs: Processes, tmp_path: Path, name: str, sig: int) -> None:
    run, out = new_run_id(), tmp_path / "out"
    scenario = write_pair(tmp_path / "pair.toml", steps=100)
    started = start_by_hand(procs, run, scenario, out, [1, 2], "--realtime", "--rate=4")
    wait_until(lambda: len(rows(out)) >= 20, 60, "twenty rows")
    started[name].send_signal(sig)
    code, err = procs.finish(started[name], timeout_s=30)
    assert code == 130, err
    assert "Traceback" not in err
    others = [n for n in started if n != name]
    for other in others:  # they end by themselves: the run goes on, or the world left
        code, err = procs.finish(started[other], timeout_s=60)
        assert code == 0, f"{other}: {err}"
        assert "Traceback" not in err
    assert processes_of(run) == []
    summary = json.loads((out / "summary.json").read_text())  # the recorder's, always
    assert summary["totals"]["rows"] == len(rows(out))
    steps = {k: _contiguous(out, k) for k in "12"}
    if name == "1":  # robot 1 finished the row it was working on, and the run went on
        assert len(steps["2"]) > len(steps["1"])
        stats = summary["traffic"]
        assert "1" in stats  # it published its traffic as it left


@pytest.mark.parametrize("child", ["world", "record"])
def test_when_a_child_of_run_dies_every_other_child_is_stopped(
        procs: Processes, tmp_path: Path, child: str) -> None:
    run, out = new_run_id(), tmp_path / "out"
    scenario = write_pair(tmp_path / "pair.toml", steps=400)
    proc = procs.start("run", f"--scenario={scenario}", f"--out={out}", f"--run={run}",
                       "--realtime", "--rate=4", "--quiet", run=run)
    wait_until(lambda: len(rows(out)) >= 20, 60, "twenty rows")
    os.kill(pid_of(run, child), signal.SIGKILL)
    code, err = procs.finish(proc, timeout_s=60)
    assert code != 0, err
    assert "exited with signal 9" in err
    assert "Traceback" not in err
    assert processes_of(run) == []


def test_killing_run_itself_leaves_no_child_behind(procs: Processes, tmp_path: Path) -> None:
    run, out = new_run_id(), tmp_path / "out"
    scenario = write_pair(tmp_path / "pair.toml", steps=400)
    proc = procs.start("run", f"--scenario={scenario}", f"--out={out}", f"--run={run}",
                       "--realtime", "--rate=4", "--quiet", run=run)
    wait_until(lambda: len(rows(out)) >= 20, 60, "twenty rows")
    proc.kill()  # SIGKILL: no chance to clean up; the kernel tells the children
    wait_until(lambda: processes_of(run) == [], 20, "every child of the run to end")
    assert json.loads((out / "summary.json").read_text())["totals"]["rows"] >= 20
