"""benchmarks/cooperation.py: its figures are the runs' summaries, its ratios single's;
bad arguments are one line and exit 2."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.factories import scenario_text

SCRIPT = Path(__file__).parents[1] / "benchmarks" / "cooperation.py"


def bench(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, str(SCRIPT), *args], cwd=cwd, text=True,
                          capture_output=True, timeout=600)


def robot_mean(folder: Path, key: str) -> float:
    robots = json.loads((folder / "summary.json").read_text())["robots"].values()
    return float(np.mean([r[key] for r in robots]))


def test_figures_and_ratios_come_from_the_runs(tmp_path: Path) -> None:
    (tmp_path / "s.toml").write_text(scenario_text(robots=2, steps=30))
    done = bench("--scenario", "s.toml", "--seeds", "1-2", "--methods", "single,posterior",
                 "--iterations", "3", "--out", "runs", "--json", "out.json", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    got = json.loads((tmp_path / "out.json").read_text())
    assert (got["iterations"], got["seeds"], got["association"]) == (3, [1, 2], "unknown")
    runs = tmp_path / "runs"
    for method, folder in (("single", "single"), ("posterior", "posterior-3")):
        for name in ("spurious", "map_error_aligned_m", "ate_aligned_m", "ate_rmse_m",
                     "map_error_m"):
            f = got["methods"][method][name]
            want = [robot_mean(runs / f"{folder}/seed{s}", name) for s in (1, 2)]
            assert f["per_seed"] == pytest.approx(want)
            assert f["mean"] == pytest.approx(np.mean(want)) and f["n"] == 2
    ratio = got["ratio_to_single"]["posterior"]
    want = [robot_mean(runs / f"posterior-3/seed{s}", "ate_aligned_m")
            / robot_mean(runs / f"single/seed{s}", "ate_aligned_m") for s in (1, 2)]
    assert ratio["per_seed"] == pytest.approx(want)
    assert ratio["worse_than_single_10pct"] == sum(r > 1.1 for r in want)
    assert "seeds more than 10% worse than single" in done.stdout.splitlines()[-1]
    # Finished runs are reused: the second time runs nothing and gives the same figures.
    again = bench("--scenario", "s.toml", "--seeds", "1-2", "--methods", "single,posterior",
                  "--iterations", "3", "--out", "runs", "--json", "again.json", cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    assert json.loads((tmp_path / "again.json").read_text()) == got


@pytest.mark.parametrize("args, says", [
    (["--methods", "single,alone"], "unknown method 'alone'"),
    (["--seeds", "3-1"], "runs backwards"),
    (["--iterations", "0"], "at least 1"),
    (["--duration", "10"], "--duration goes with --dataset"),
    (["--dataset", "nowhere"], "nowhere"),
    (["--json", "no/such/file.json"], "no folder no/such"),
    (["--association", "guess"], "invalid choice"),
])
def test_bad_arguments_are_one_line_and_exit_2(tmp_path: Path, args: list[str],
                                              says: str) -> None:
    done = bench(*args, cwd=tmp_path)
    assert (done.returncode, done.stdout) == (2, "")
    lines = done.stderr.splitlines()
    assert len(lines) == 1 and says in lines[0], done.stderr
