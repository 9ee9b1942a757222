"""What a user can break: an endpoint nobody listens on, a process killed mid-run (and
started again), Ctrl-C to `cslam run`, agents that never come."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest

from cslam.launcher import free_port
from protocol.messages import frame_id
from tests.live_support import write_pair
from tests.runtime_support import (
    THREE,
    TWO,
    Processes,
    new_run_id,
    option_of,
    pid_of,
    processes_of,
    rows,
    start_by_hand,
    wait_until,
    write_scenario,
)


@pytest.mark.parametrize("command", [["agent", "--id=1"], ["record"]])
def test_an_unreachable_endpoint_is_a_clear_error_within_seconds(
        procs: Processes, command: list[str]) -> None:
    run = new_run_id()
    started = time.monotonic()
    proc = procs.start(*command, f"--run={run}", f"--connect=tcp/127.0.0.1:{free_port()}",
                       "--listen=tcp/127.0.0.1:0", "--connect-timeout=1", run=run)
    code, err = procs.finish(proc, timeout_s=30)
    assert code == 2
    assert time.monotonic() - started < 10
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "cannot connect to tcp/127.0.0.1:" in lines[0], err


def test_a_world_whose_agents_never_come_gives_up_with_their_names(
        procs: Processes, tmp_path: Path) -> None:
    run = new_run_id()
    scenario = write_scenario(tmp_path / "two.toml", TWO)
    proc = procs.start("world", f"--scenario={scenario}", f"--run={run}",
                       f"--listen=tcp/127.0.0.1:{free_port()}", "--join-timeout=1",
                       "--log-level=warning", run=run)
    code, err = procs.finish(proc, timeout_s=30)
    assert code == 2
    assert "the agents of robots 1, 2 did not join within 1 s" in err


def test_killing_an_agent_mid_run_lets_the_others_finish_without_waiting(
        procs: Processes, tmp_path: Path) -> None:
    run, out = new_run_id(), tmp_path / "out"
    scenario = write_scenario(tmp_path / "three.toml", THREE, steps=150)
    deadline_s = 30.0
    proc = procs.start("run", f"--scenario={scenario}", f"--out={out}", f"--run={run}",
                       f"--deadline={deadline_s:g}", "--quiet", run=run)
    wait_until(lambda: sum(r["robot"] == "2" for r in rows(out)) >= 10, 60,
               "ten rows of robot 2")

    [pid] = [pid for pid in processes_of(run)
             if b"--id=2" in Path(f"/proc/{pid}/cmdline").read_bytes()]
    killed = time.monotonic()
    os.kill(pid, signal.SIGKILL)  # as a crash would
    code, err = procs.finish(proc, timeout_s=120)
    assert code == 0, err
    assert "agent 2 exited with signal 9" in err
    assert time.monotonic() - killed < deadline_s  # nobody waited for the dead agent
    assert processes_of(run) == []
    last = {k: max(int(r["timestep"]) for r in rows(out) if r["robot"] == k) for k in "123"}
    assert last["1"] == last["3"] == 149
    assert last["2"] < 149
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    assert any(e["kind"] == "process_leave" and (e["role"], e["id"]) == ("agent", 2)
               for e in events)


def test_ctrl_c_to_run_stops_every_child_and_writes_the_summary(
        procs: Processes, tmp_path: Path) -> None:
    run, out = new_run_id(), tmp_path / "out"
    proc = procs.start("run", "--scenario=paper", "--steps=300", f"--out={out}",
                       f"--run={run}", "--quiet", run=run)  # some 10 s, if not stopped
    wait_until(lambda: len(rows(out)) >= 20, 60, "twenty rows")
    proc.send_signal(signal.SIGINT)
    code, err = procs.finish(proc, timeout_s=60)
    assert code == 130, err
    assert processes_of(run) == []
    summary = json.loads((out / "summary.json").read_text())
    assert summary["totals"]["rows"] >= 20
    assert summary["totals"]["rows"] == len(rows(out))


def test_an_agent_killed_and_started_again_rejoins_in_a_fresh_frame_and_merges_back(
        procs: Processes, tmp_path: Path) -> None:
    """SIGKILL robot 2 (most likely inside a consensus iteration: they run all the
    time), start `cslam agent --id 2` again: robot 1 does not wait for the dead one,
    and the new robot 2 starts in a frame of its own, then merges into robot 1's."""
    run, out = new_run_id(), tmp_path / "out"
    scenario = write_pair(tmp_path / "pair.toml", steps=300)
    deadline_s = 0.5
    proc = procs.start("run", f"--scenario={scenario}", f"--out={out}", f"--run={run}",
                       "--realtime", "--rate=4", f"--deadline={deadline_s:g}", "--quiet",
                       run=run)  # 20 timesteps a second: 15 s
    merged = lambda: [r for r in rows(out) if r["robot"] == "2" and r["frame"] == "1"]  # noqa: E731
    wait_until(lambda: len(merged()) >= 10, 60, "robot 2 in robot 1's frame")
    world = pid_of(run, "world")
    endpoint = option_of(world, "listen")
    os.kill(pid_of(run, "--id=2"), signal.SIGKILL)
    killed_at = max(int(r["timestep"]) for r in rows(out))
    again = procs.start("agent", "--id=2", f"--run={run}", f"--connect={endpoint}",
                        "--listen=tcp/127.0.0.1:0", f"--deadline={deadline_s:g}",
                        "--log-level=warning", run=run)
    code, err = procs.finish(proc, timeout_s=120)
    assert code == 0, err
    assert "agent 2 exited with signal 9" in err
    assert procs.finish(again, timeout_s=30)[0] == 0
    table = rows(out)
    one = [r for r in table if r["robot"] == "1"]
    assert [int(r["timestep"]) for r in one] == list(range(len(one)))  # nothing lost
    assert len(one) > killed_at + 100
    # robot 1 never waited more than a deadline for the dead robot (and the time its
    # wake-up at the deadline may come late on a loaded machine: 507 ms was seen)
    assert max(float(r["wait_ms"]) for r in one if int(r["timestep"]) >= killed_at) \
        < 1000 * deadline_s * 1.2
    back = [r for r in table if r["robot"] == "2" and int(r["timestep"]) > killed_at + 1]
    first = int(back[0]["timestep"])
    assert int(back[0]["frame"]) == frame_id(2, first)  # a fresh frame of its own
    later = [r for r in back if r["frame"] == "1" and r["mode"] == "multi"]
    assert later, "the restarted robot 2 never merged back into robot 1's frame"
    assert float(later[-1]["pose_error"]) < 5.0  # and the merge is right
    assert processes_of(run) == []


def test_when_the_world_dies_the_agents_stop_after_the_deadline_with_one_line(
        procs: Processes, tmp_path: Path) -> None:
    run, out = new_run_id(), tmp_path / "out"
    scenario = write_pair(tmp_path / "pair.toml", steps=400)
    deadline_s = 1.0
    started = start_by_hand(procs, run, scenario, out, [1, 2], "--realtime", "--rate=4",
                            deadline_s=deadline_s)
    wait_until(lambda: len(rows(out)) >= 20, 60, "twenty rows")
    started["world"].kill()
    killed = time.monotonic()
    for k in "12":
        code, err = procs.finish(started[k], timeout_s=30)
        assert code == 0, err
        lines = err.strip().splitlines()
        assert len(lines) == 1, err
        assert f"robot {k}: the world of run {run} is gone before the end" in lines[0]
    # not held up by the recorder, which waits 3 s for the world's traffic
    assert time.monotonic() - killed < deadline_s + 1.5
    code, err = procs.finish(started["record"], timeout_s=30)
    assert code == 0, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["totals"]["rows"] == len(rows(out)) >= 20


def test_a_recorder_started_again_fills_in_what_it_missed_and_writes_nothing_twice(
        procs: Processes, tmp_path: Path) -> None:
    run, out = new_run_id(), tmp_path / "out"
    scenario = write_pair(tmp_path / "pair.toml", steps=160)
    started = start_by_hand(procs, run, scenario, out, [1, 2], "--realtime", "--rate=4")
    wait_until(lambda: len(rows(out)) >= 40, 60, "forty rows")
    started["record"].kill()  # SIGKILL: maybe in the middle of a row
    before = len(rows(out))
    time.sleep(1.0)  # the run goes on without it: rows it must get back
    again = procs.start("record", f"--run={run}", "--log-level=warning",
                        f"--connect={option_of(started['world'].pid, 'listen')}",
                        "--listen=tcp/127.0.0.1:0", f"--out={out}", "--resume", "--quiet",
                        "--no-progress", run=run)
    for name in ("world", "1", "2"):
        assert procs.finish(started[name], timeout_s=60)[0] == 0
    code, err = procs.finish(again, timeout_s=30)
    assert code == 0, err
    table = rows(out)
    keys = [(int(r["timestep"]), int(r["robot"])) for r in table]
    last = max(t for t, _ in keys)
    assert last > before // 2 + 10  # the run went well past the restart
    assert sorted(keys) == [(t, k) for t in range(last + 1) for k in (1, 2)]  # all, once
    summary = json.loads((out / "summary.json").read_text())
    assert summary["totals"]["rows"] == len(table)
    assert summary["totals"]["duplicate_reports"] == 0
    for k in (1, 2):
        tum = (out / "trajectories" / f"robot{k}.est.tum").read_text().splitlines()
        times = [float(line.split()[0]) for line in tum]
        assert times == sorted(set(times)) and len(times) == last + 1
