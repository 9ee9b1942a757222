"""Watching a run and breaking its links, with real processes over Zenoh on 127.0.0.1:
`cslam run` under a pseudo-terminal, `cslam dashboard` attached to a run, live
`cslam drop` / `cslam restore`, bad control messages, and no run to talk to."""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest
import zenoh

from cslam.launcher import free_port
from cslam.sim import simulate
from protocol import encode
from protocol.bus import Bus
from protocol.keys import WORLD, control_key
from protocol.messages import Control
from protocol.session import SessionError, build_config
from tests.live_support import run_in_terminal, write_pair
from tests.runtime_support import (
    TWO,
    Processes,
    cslam,
    new_run_id,
    processes_of,
    rows,
    wait_until,
    write_scenario,
)
from world.scenario import load_scenario

ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]|\x1b[()][A-Z0-9]|\r")


@pytest.fixture(autouse=True)
def runtime_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Where runs started by the test are recorded (inherited by its processes)."""
    folder = tmp_path / "xdg"
    folder.mkdir()
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(folder))
    return folder


def test_run_in_a_terminal_shows_the_dashboard_and_exits_cleanly(
        tmp_path: Path, runtime_dir: Path) -> None:
    scenario = write_scenario(tmp_path / "two.toml", TWO, steps=30)
    run, out = new_run_id(), tmp_path / "out"
    try:
        code, screen = run_in_terminal("run", f"--scenario={scenario}", f"--out={out}",
                                       f"--run={run}")
    finally:
        left = processes_of(run)
    text = ANSI.sub("", screen)
    assert code == 0, text
    assert left == []
    assert f"cslam  run {run}  timestep 29" in text  # the last frame stays on screen
    for robot in (1, 2):
        assert re.search(rf"^\s*{robot} (multi|single)\s+29 ", text, re.M), text
    for part in ("links (truth)", "error trends", "t1 mutual detection", "─ events ─",
                 "world left", f"results in {out}"):
        assert part in text
    assert len(rows(out)) == 2 * 30
    assert json.loads((out / "summary.json").read_text())["totals"]["rows"] == 60
    assert not (runtime_dir / "cslam" / "current.json").exists()
    # watching does not change a lock-step run: the results are those of one process
    simulate(load_scenario(scenario), tmp_path / "sim", run_id=run)

    def table(folder: Path) -> list[dict[str, str]]:
        return sorted(({k: v for k, v in r.items() if k not in ("compute_ms", "wait_ms")}
                       for r in rows(folder)), key=lambda r: (int(r["timestep"]), r["robot"]))

    assert table(out) == table(tmp_path / "sim")


def bad_controls(run: str) -> list[tuple[bytes, str]]:
    """Payloads for control key 7 of ``run``, each with the world's reason to refuse."""
    def control(**fields: object) -> bytes:
        base: dict[str, object] = dict(run=run, sender=7, action="drop",
                                       robots=np.array([1, 2], np.int32), duration=0.0)
        return encode(Control(**{**base, **fields}))  # type: ignore[arg-type]

    return [(b"\x93garbage", "not a msgpack message"),
            (control(sender=8), r"sender id 8 does not match its key \(7\)"),
            (control(robots=np.array([1, 9], np.int32)), "no robot 9 in scenario 'pair'"),
            (control(run="other-run"), "message of run 'other-run'")]


def test_a_live_drop_makes_two_robots_single_until_it_ends(
        procs: Processes, tmp_path: Path, runtime_dir: Path) -> None:
    run, out = new_run_id(), tmp_path / "out"
    scenario = write_pair(tmp_path / "pair.toml", steps=120)
    proc = procs.start("run", f"--scenario={scenario}", f"--out={out}", f"--run={run}",
                       "--realtime", "--rate=4", "--no-dashboard", "--quiet", run=run)
    record = runtime_dir / "cslam" / "current.json"
    wait_until(lambda: record.exists(), 30, "the run's record")
    dashboard = procs.start("dashboard", run=run)  # finds the run the same way
    wait_until(lambda: {r["robot"] for r in rows(out) if r["mode"] == "multi"} == {"1", "2"},
               30, "both robots in multi mode")

    endpoint = json.loads(record.read_text())["endpoint"]
    with Bus.open(build_config([endpoint], []), run) as bus:
        assert bus.wait_for(WORLD, 10)
        bad = bad_controls(run)
        for payload, reason in bad:
            with pytest.raises(SessionError, match=f"^rejected: .*{reason}"):
                bus.fetch(control_key(run, 7), 10, payload)

    done = subprocess.run(cslam("drop", "1", "2", "--for", "2"), capture_output=True,
                          text=True, timeout=30)
    assert done.returncode == 0, done.stderr
    assert re.fullmatch(rf"run {run}: link 1-2 cut for 2 s, from timestep \d+\n", done.stdout)
    nothing = subprocess.run(cslam("restore", "2"), capture_output=True, text=True,
                             timeout=30)
    assert nothing.returncode == 2
    assert nothing.stderr == (f"cslam: error: the world of run {run}: no live drop of "
                              "robot 2 to restore\n")

    code, err = procs.finish(proc, timeout_s=60)
    assert code == 0, err
    seen = procs.stdout(dashboard, timeout_s=30)
    assert dashboard.returncode == 0
    assert processes_of(run) == []
    assert not record.exists()

    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    [(start, drop)] = [(e["timestep"], e) for e in events if e["kind"] == "drop"]
    [(end, restore)] = [(e["timestep"], e) for e in events if e["kind"] == "restore"]
    assert drop["robots"] == restore["robots"] == [1, 2]
    assert end - start == 10  # 2 s of simulated time, 0.2 s a timestep
    assert end <= 110, "the drop came too late to see the link come back"
    table = {(int(r["timestep"]), r["robot"]): r for r in rows(out)}
    assert len(table) == 2 * 120
    for k in ("1", "2"):
        assert {(table[t, k]["mode"], table[t, k]["neighbours"])
                for t in range(start, end)} == {("single", "")}
        assert "multi" in {table[t, k]["mode"] for t in range(end, end + 10)}
        # the frames agreed before the drop are kept through it and after
        assert {table[t, k]["frame"] for t in range(start - 1, 120)} == {"1"}

    rejected = [e for e in events if e["kind"] == "rejected"]
    assert [(e["role"], e["peer"]) for e in rejected] == [("world", 7)] * len(bad)
    for e, (_, reason) in zip(rejected, bad, strict=True):
        assert re.search(reason, e["reason"]) and e["reason"].startswith("control: ")
    traffic = json.loads((out / "summary.json").read_text())["traffic"]["world"]
    assert traffic["7"]["control"]["msgs_recv"] == len(bad)  # counted

    assert "drop: link 1–2 cut" in seen, seen
    assert "restore: 1–2 link back" in seen
    assert re.search(r"^t=119 23\.8s \| 1: \w+ map .* \| 2: \w+ map ", seen, re.M), seen


@pytest.mark.parametrize("command", [["drop", "1", "2", "--for", "5"], ["restore", "3"],
                                     ["dashboard"]])
def test_with_no_run_to_talk_to_a_command_fails_with_one_line(
        command: list[str], runtime_dir: Path) -> None:
    done = subprocess.run(cslam(*command), capture_output=True, text=True, timeout=30)
    assert done.returncode == 2
    assert done.stderr.startswith("cslam: error: no run found on this machine (")
    assert done.stderr.count("\n") == 1
    nobody = f"tcp/127.0.0.1:{free_port()}"
    done = subprocess.run(cslam(*command, f"--connect={nobody}", "--connect-timeout=1"),
                          capture_output=True, text=True, timeout=30)
    assert done.returncode == 2
    assert done.stderr == (f"cslam: error: cannot connect to {nobody}: no answer within 1 s "
                           "(is the world running and listening there?)\n")


@pytest.mark.parametrize("drop", [False, True])
def test_a_bus_opened_to_drop_publishes_without_blocking_on_a_full_link(drop: bool) -> None:
    # An agent's (drop): a put stuck on a cut link would stop it serving the others.
    config = build_config([], [f"tcp/127.0.0.1:{free_port()}"])
    with Bus.open(config, "probe", drop=drop) as bus:
        bus.put("cslam/probe/x", b"x")
        (publisher,) = bus._publishers.values()
        assert publisher.congestion_control == (
            zenoh.CongestionControl.DROP if drop else zenoh.CongestionControl.BLOCK)
