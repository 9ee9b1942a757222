"""`cslam run` end to end: real processes over Zenoh on 127.0.0.1, against `cslam sim`.

Each scenario (1, 2 and 6 robots, 30 timesteps) is run once with `cslam run` and once
with the one-process driver; the tests read the two results folders.
"""

from __future__ import annotations

import json
import subprocess
from dataclasses import dataclass
from pathlib import Path

import pytest

from cslam.sim import simulate
from tests.runtime_support import (
    ONE,
    SIX,
    TWO,
    Robot,
    cslam,
    new_run_id,
    processes_of,
    rows,
    write_scenario,
)
from world.scenario import load_scenario

# name -> robots and the encoding of consensus messages
SCENARIOS: dict[str, tuple[list[Robot], str]] = {
    "one": (ONE, "full"), "two": (TWO, "full"), "six": (SIX, "full"),
    "two-compact": (TWO, "compact")}
TIMING = ("compute_ms", "wait_ms")


@dataclass(frozen=True)
class Pair:
    """One scenario's `cslam run` (exit code, stderr, folder) and `cslam sim` folder."""

    robots: int
    steps: int
    code: int
    stderr: str
    left: list[int]
    run: Path
    sim: Path


@pytest.fixture(scope="module", params=sorted(SCENARIOS))
def pair(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Pair:
    name = request.param
    base = tmp_path_factory.mktemp(name)
    robots, encoding = SCENARIOS[name]
    scenario = write_scenario(base / f"{name}.toml", robots, encoding=encoding)
    run_id = new_run_id()
    try:
        done = subprocess.run(
            cslam("run", f"--scenario={scenario}", f"--out={base / 'run'}", f"--run={run_id}",
                  "--quiet"), capture_output=True, text=True, timeout=120)
    finally:
        left = processes_of(run_id)
    simulate(load_scenario(scenario), base / "sim", run_id=run_id)  # same message sizes
    return Pair(len(robots), 30, done.returncode, done.stderr, left,
                base / "run", base / "sim")


def test_run_ends_with_exit_0_no_process_left_and_a_complete_folder(pair: Pair) -> None:
    assert pair.code == 0, pair.stderr
    assert pair.left == []
    out = pair.run
    assert len(rows(out)) == pair.robots * pair.steps
    for k in range(1, pair.robots + 1):
        for path in (f"trajectories/robot{k}.est.tum", f"trajectories/robot{k}.gt.tum"):
            assert len((out / path).read_text().splitlines()) == pair.steps
        assert (out / f"maps/robot{k}.csv").read_text().startswith("x,y,sxx,sxy,syy")
    assert (out / "maps/landmarks.csv").exists() and (out / "scenario.toml").exists()
    summary = json.loads((out / "summary.json").read_text())
    assert sorted(summary["robots"]) == [str(k) for k in range(1, pair.robots + 1)]
    assert set(summary["traffic"]) == {"world", "recorder"} | set(summary["robots"])
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    joined = {(e["role"], e["id"]) for e in events if e["kind"] == "process_join"}
    assert joined == {("world", 0)} | {("agent", k) for k in range(1, pair.robots + 1)}


def test_run_gives_the_estimates_and_metrics_of_sim(pair: Pair) -> None:
    def table(out: Path) -> list[dict[str, str]]:
        found = sorted(rows(out), key=lambda r: (int(r["timestep"]), int(r["robot"])))
        return [{k: v for k, v in r.items() if k not in TIMING} for r in found]

    assert table(pair.run) == table(pair.sim)
    for k in range(1, pair.robots + 1):
        for name in (f"maps/robot{k}.csv", f"trajectories/robot{k}.est.tum"):
            assert (pair.run / name).read_text() == (pair.sim / name).read_text()
    if pair.robots > 1:
        assert any(int(r["iterations"]) > 1 for r in rows(pair.run))  # consensus ran


def test_bytes_one_agent_sent_to_another_are_what_that_one_received(pair: Pair) -> None:
    traffic = json.loads((pair.run / "summary.json").read_text())["traffic"]
    links = 0
    for k in range(1, pair.robots + 1):
        for j, kinds in traffic[str(k)].items():
            for kind in ("consensus", "done"):
                sent = kinds.get(kind, {}).get("bytes_sent", 0)
                if sent:
                    links += 1
                    assert traffic[j][str(k)][kind]["bytes_recv"] == sent, (k, j, kind)
                    assert (traffic[j][str(k)][kind]["msgs_recv"]
                            == kinds[kind]["msgs_sent"])
    assert links > 0 or pair.robots == 1
    world = traffic["world"]
    for k in range(1, pair.robots + 1):  # and the world's sensor data, robot by robot
        assert world[str(k)]["sense"]["bytes_sent"] == traffic[str(k)]["0"]["sense"][
            "bytes_recv"]
