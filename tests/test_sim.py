"""Whole runs with the one-process driver: filter accuracy, determinism, the results
folder, and the `cslam sim` command line."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from cslam.sim import simulate
from tests.factories import scenario_text
from world.scenario import parse_scenario

LOW_NOISE = "[sensor]\nsigma_range = 0.3\nsigma_bearing_deg = 2.0"
TIMING = {"compute_ms", "wait_ms"}


def run(tmp: Path, name: str, **kw: object) -> tuple[dict, Path]:
    sc = parse_scenario(scenario_text(**kw), f"{name}.toml")  # type: ignore[arg-type]
    out = tmp / name
    return simulate(sc, out), out


@pytest.mark.parametrize("association", ["known", "unknown"])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_single_robot_fastslam_maps_and_localises(tmp_path: Path, association: str,
                                                 seed: int) -> None:
    summary, _ = run(tmp_path, "one", robots=1, steps=250, seed=seed, method="single",
                     association=association, extra=LOW_NOISE)
    r = summary["robots"]["1"]
    assert r["map_error_m"] < 0.8 and r["ate_rmse_m"] < 0.8
    assert r["coverage"] >= 38 and r["spurious"] <= 10
    assert r["bytes_sent"] == 0


def _rows(out: Path) -> list[dict]:
    with (out / "metrics.csv").open() as f:
        return [{k: v for k, v in row.items() if k not in TIMING} for row in csv.DictReader(f)]


def test_same_seed_same_results_and_different_seeds_differ(tmp_path: Path) -> None:
    _, a = run(tmp_path, "a", robots=2, steps=30, seed=4)
    _, b = run(tmp_path, "b", robots=2, steps=30, seed=4)
    _, c = run(tmp_path, "c", robots=2, steps=30, seed=5)
    assert _rows(a) == _rows(b)
    assert (a / "trajectories/robot2.est.tum").read_text() == \
        (b / "trajectories/robot2.est.tum").read_text()
    assert _rows(a) != _rows(c)


@pytest.mark.parametrize("method", ["no-consensus", "weight", "posterior"])
def test_every_method_merges_two_robots(tmp_path: Path, method: str) -> None:
    summary, out = run(tmp_path, method, robots=2, steps=40, method=method, iterations=5)
    rows = _rows(out)
    assert {r["mode"] for r in rows if r["robot"] == "2"} == {"single", "multi"}
    assert rows[-1]["frame"] == "1"  # robot 2 ended in robot 1's frame
    r2 = summary["robots"]["2"]
    assert r2["bytes_sent"] > 0 and r2["map_error_m"] < 3.0
    iters = {int(r["iterations"]) for r in rows if r["mode"] == "multi"}
    assert iters <= ({1} if method == "no-consensus" else set(range(1, 6)))


def test_results_folder_has_every_file(tmp_path: Path) -> None:
    summary, out = run(tmp_path, "files", robots=2, steps=15)
    for name in ("scenario.toml", "metrics.csv", "events.jsonl", "summary.json",
                 "maps/landmarks.csv", "maps/robot1.csv", "maps/robot2.csv",
                 "trajectories/robot1.est.tum", "trajectories/robot2.gt.tum"):
        assert (out / name).is_file(), name
    assert json.loads((out / "summary.json").read_text()) == summary
    assert len(_rows(out)) == 2 * summary["totals"]["steps"] == 30
    assert parse_scenario((out / "scenario.toml").read_text(), "resolved").steps == 15


def cslam(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "cslam", *args], cwd=cwd, text=True,
                          capture_output=True, timeout=300)


def test_cli_sim_writes_results_and_prints_the_table(tmp_path: Path) -> None:
    (tmp_path / "s.toml").write_text(scenario_text(robots=2, steps=12))
    res = cslam("sim", "--scenario", "s.toml", "--method", "weight", "--iterations", "3",
                "--out", "r", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert "map err" in res.stdout.lower() and "results in r" in res.stdout
    summary = json.loads((tmp_path / "r/summary.json").read_text())
    assert (summary["method"], summary["iterations"]) == ("weight", 3)
    # The same folder again: refused, nothing overwritten.
    before = (tmp_path / "r/metrics.csv").read_text()
    res = cslam("sim", "--scenario", "s.toml", "--out", "r", "--quiet", cwd=tmp_path)
    assert res.returncode == 2 and "already holds results" in res.stderr
    assert (tmp_path / "r/metrics.csv").read_text() == before


@pytest.mark.parametrize("text,needle", [
    ("[motion]\nwheelbase = -1\n", "[motion] wheelbase"),
    ("[sensor]\nrange = 3\n", "[sensor] range"),
    ("[filter]\nresample_ess = 2\n", "[filter] resample_ess"),
])
def test_cli_bad_scenario_is_one_line_and_exit_2(tmp_path: Path, text: str,
                                                 needle: str) -> None:
    (tmp_path / "bad.toml").write_text(scenario_text(robots=1, extra=text))
    res = cslam("sim", "--scenario", "bad.toml", "--quiet", cwd=tmp_path)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "bad.toml" in lines[0]
    assert "Traceback" not in res.stderr


def test_cli_missing_scenario(tmp_path: Path) -> None:
    res = cslam("sim", "--scenario", "nowhere", "--quiet", cwd=tmp_path)
    assert res.returncode == 2 and "nowhere" in res.stderr
    assert "Traceback" not in res.stderr
