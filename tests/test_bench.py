"""The cheap parts of `cslam bench` (the measurements themselves are not tests)."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agents.agent import CONSENSUS
from cslam import bench, measure
from cslam.bench import scaling_figure
from cslam.measure import (
    Exchange,
    bytes_per_iteration,
    codec_ms,
    consensus_local_ms,
    scaling,
    simultaneous,
    zenoh_iteration_ms,
)


def test_compact_particle_sets_are_smaller_and_deltas_smaller_still() -> None:
    sizes = bytes_per_iteration(25)
    assert sizes["compact_full_set"] < 0.45 * sizes["full"]
    assert sizes["compact_delta_10pct"] < 0.2 * sizes["compact_full_set"]


def test_the_codec_timings_time_deltas_that_the_receiver_rebuilds() -> None:
    ex = Exchange.of(25)
    for _ in range(3):  # what codec_ms repeats stays a delta on the acknowledged state
        delta = ex.delta()
        assert delta.base_iteration == 1 and delta.ent_label.size == 25 * 10
        back = ex.peer.incoming(delta)
        np.testing.assert_allclose(back.means, ex.moved.means, atol=1e-4)
    assert set(codec_ms(25, rounds=3)) == {"full_encode", "full_decode", "peek", "compact_send",
                                            "compact_receive"}


def test_scaling_figure_is_a_png(tmp_path: Path) -> None:
    spread = {"median": 1.0, "min": 0.9, "max": 1.1}
    detail = {str(k): {"wall_s_per_timestep": spread, "realtime_factor": spread}
              for k in (4, 8)}
    apart = {"8": spread}
    one_team = {"4": detail["4"]}  # its 8-robot runs all failed
    for result in ({"scaling_detail": detail},
                   {"scaling_detail": detail, "scaling_one_team_detail": one_team,
                    "scaling_apart_detail": apart}):
        path = scaling_figure(result, tmp_path / "s.png")
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        path.unlink()


def test_the_zenoh_iteration_runs_between_two_processes() -> None:
    ms = zenoh_iteration_ms(25, 20)
    assert 0.0 < ms["min"] <= ms["median"] <= ms["max"] < 1000.0


def test_the_local_consensus_iteration_times_real_iterations() -> None:
    # Robots that stopped iterating would be timed at nothing: the measure says so.
    for method in ("posterior", "weight"):
        assert consensus_local_ms(25, method, 2, rounds=4) > 0.05


def test_separate_runs_at_once_are_timed_per_timestep() -> None:
    # A timestep of two paper runs at once takes some 0.015 s here, 20 of them 0.3 s.
    failures: list[str] = []
    s = simultaneous(2, "paper", steps=20, repeats=1, failures=failures)
    assert s is not None and 0.0 < s["min"] <= s["median"] <= s["max"] < 0.1
    assert failures == []


def _fake_runs(monkeypatch: pytest.MonkeyPatch, failing: str,
               walls: dict[str, list[float]] | None = None) -> list[str]:
    """`cslam run` stand-ins: a run of scenario ``failing`` exits 3, any other writes
    a summary of 5 timesteps in 0.05 s, or in the next of ``walls[scenario]``. Returns
    the list of their arguments, filled as they start."""
    started: list[str] = []

    def start(args: list[str], out: Path) -> subprocess.Popen[bytes]:
        started.append(" ".join(args))
        scenario = args[0].removeprefix("--scenario=")
        wall = walls[scenario].pop(0) if walls and scenario in walls else 0.05
        code = ("import sys; sys.exit(3)" if f"--scenario={failing}" in args else
                "import json, pathlib, sys; p = pathlib.Path(sys.argv[1]); p.mkdir(); "
                "(p / 'summary.json').write_text(json.dumps("
                "{'totals': {'steps': 5, 'wall_s': float(sys.argv[2])}}))")
        return subprocess.Popen([sys.executable, "-c", code, str(out), str(wall), "run",
                                 *args])

    monkeypatch.setattr(measure, "_start_run", start)
    return started


def test_the_scaling_runs_take_turns_so_that_drift_spares_the_ratios(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # The machine twice as slow in the second round: each round's ratio is what counts.
    started = _fake_runs(monkeypatch, failing="none",
                         walls={"paper": [0.05, 0.10], "teams32": [0.45, 0.80]})
    out = scaling({4: "paper", 32: "teams32"}, steps=5, repeats=2, failures=[])
    assert started == ["--scenario=paper --steps=5", "--scenario=teams32 --steps=5"] * 2
    assert sorted(out) == ["32", "4"]
    assert out["32"]["growth"] == {"median": pytest.approx(8.5), "min": pytest.approx(8.0),
                                   "max": pytest.approx(9.0), "linear": 8.0}
    assert "growth" not in out["4"]


def test_the_smallest_team_runs_several_times_a_round_and_its_median_counts(
        monkeypatch: pytest.MonkeyPatch) -> None:
    started = _fake_runs(monkeypatch, failing="none",
                         walls={"paper": [0.05, 0.06, 0.50], "teams32": [0.45]})
    out = scaling({4: "paper", 32: "teams32"}, steps=5, repeats=1, failures=[],
                  base_runs=3)
    assert started == ["--scenario=paper --steps=5"] * 3 + ["--scenario=teams32 --steps=5"]
    assert out["4"]["wall_s_per_timestep"] == {"median": pytest.approx(0.012),
                                               "min": pytest.approx(0.01),
                                               "max": pytest.approx(0.1)}
    assert out["32"]["growth"]["median"] == pytest.approx(7.5)  # 0.45 / 0.06


def test_a_failed_run_is_left_out_listed_and_the_bench_goes_on(
        monkeypatch: pytest.MonkeyPatch) -> None:
    _fake_runs(monkeypatch, failing="teams8")
    failures: list[str] = []
    out = scaling({4: "paper", 8: "teams8", 16: "teams16"}, steps=5, repeats=2,
                  failures=failures)
    assert sorted(out) == ["16", "4"]
    assert out["4"]["wall_s_per_timestep"]["median"] == pytest.approx(0.01)
    assert out["16"]["growth"]["median"] == pytest.approx(1.0)  # the rounds it ran in
    assert len(failures) == 2
    assert all("--scenario=teams8" in f and "exited with code 3" in f for f in failures)
    assert simultaneous(2, "teams8", steps=5, repeats=1, failures=failures) is None
    assert len(failures) == 4
    apart = simultaneous(2, "paper", steps=5, repeats=1, failures=failures)
    assert apart is not None and apart["median"] == pytest.approx(0.01)


def _bench(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, fill: Any) -> tuple[int, Path]:
    monkeypatch.setattr(measure, "run_bench", fill)
    path = tmp_path / "b.json"
    code = bench.bench(argparse.Namespace(json=path, png=None, quick=True))
    return code, path


def test_a_bench_with_a_failed_run_writes_the_rest_and_says_so(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    def fill(quick: bool, result: dict[str, Any]) -> None:
        result.update(quick=quick, failed=["`cslam run --scenario=teams8` exited with code 3"],
                      realtime_factor=10.5, scaling_detail={})

    code, path = _bench(tmp_path, monkeypatch, fill)
    assert code == 1
    assert json.loads(path.read_text())["realtime_factor"] == 10.5
    assert not path.with_suffix(".png").exists()  # no scaling curve to draw
    assert "1 run(s) failed and are left out" in capsys.readouterr().err


def test_an_interrupted_bench_writes_the_figures_measured_so_far(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def fill(quick: bool, result: dict[str, Any]) -> None:
        result.update(quick=quick, failed=[], filter_us_per_control_step=15.0)
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _bench(tmp_path, monkeypatch, fill)
    written = json.loads((tmp_path / "b.json").read_text())
    assert written["filter_us_per_control_step"] == 15.0 and written["interrupted"]


@pytest.mark.parametrize(("args", "line"), [
    (["--json", "{tmp}/no/b.json"], "--json {tmp}/no/b.json: no folder {tmp}/no; create it "
                                     "or choose another"),
    (["--json", "{tmp}"], "--json {tmp}: is a folder; name a file"),
    (["--json", "{tmp}/b.json", "--png", "{tmp}/no/b.png"],
     "--png {tmp}/no/b.png: no folder {tmp}/no; create it or choose another"),
])
def test_a_bench_that_could_not_write_its_figures_stops_before_measuring(
        tmp_path: Path, args: list[str], line: str) -> None:
    done = subprocess.run([sys.executable, "-m", "cslam", "bench", "--quick",
                           *(a.format(tmp=tmp_path) for a in args)],
                          capture_output=True, text=True, timeout=60)
    assert (done.returncode, done.stdout) == (2, "")  # nothing measured, nothing printed
    assert done.stderr == f"cslam: error: {line.format(tmp=tmp_path)}\n"


SHARING = Path(__file__).parents[1] / "benchmarks" / "sharing.py"


def test_the_sharing_benchmark_times_each_ring_process_per_round(tmp_path: Path) -> None:
    out = tmp_path / "sharing.json"
    done = subprocess.run([sys.executable, str(SHARING), "--counts", "1,3", "--rounds", "10",
                           "--repeats", "1", "--cores", "1", "--json", str(out)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    result = json.loads(out.read_text())
    assert result["cores"] == 1 and result["rounds"] == 10
    assert set(result["counts"]) == {"1", "3"}
    assert result["counts"]["1"]["ratio"]["median"] == 1.0
    assert result["counts"]["1"]["us_per_round"]["median"] > 50  # a round is some 0.3 ms
    # Three processes take turns on the one core: each timed its own CPU only, not the
    # others' rounds between its own (which would make it three times the figure).
    assert result["counts"]["3"]["ratio"]["median"] < 2.4
    lines = done.stdout.strip().splitlines()
    assert lines[-1].startswith("  3 processes:") and "the 1-process figure" in lines[-1]


@pytest.mark.parametrize("args, says", [
    (["--counts", "2,x"], "expected counts like 2,4,8"),
    (["--counts", "0,2"], "must be >= 1"),
    (["--rounds", "0"], "must be >= 1"),
    (["--cores", "99"], "--cores 99: this process may run on"),
    (["--json", "/nonexistent-folder/s.json"], "no folder /nonexistent-folder"),
])
def test_the_sharing_benchmark_refuses_bad_arguments_in_one_line(
        args: list[str], says: str) -> None:
    done = subprocess.run([sys.executable, str(SHARING), *args], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 2
    assert says in done.stderr.strip().splitlines()[-1] and "Traceback" not in done.stderr


def _sharing_module() -> Any:
    import importlib.util

    spec = importlib.util.spec_from_file_location("sharing", SHARING)
    assert spec is not None and spec.loader is not None
    sharing = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(sharing)
    return sharing


def test_the_sharing_benchmark_stops_when_a_ring_process_fails() -> None:
    import multiprocessing as mp

    sharing = _sharing_module()
    ctx = mp.get_context("spawn")
    dead = ctx.Process(target=sys.exit, args=(3,))
    dead.start()
    raised: list[Exception] = []

    def wait() -> None:
        try:
            sharing.collect(ctx.Queue(), [dead], poll_s=0.05)
        except RuntimeError as err:
            raised.append(err)

    waiter = threading.Thread(target=wait, daemon=True)  # a broken one would wait for ever
    waiter.start()
    waiter.join(30)
    dead.join()
    assert raised and "a ring process failed" in str(raised[0])


def test_a_failed_ring_ends_the_sharing_benchmark_in_one_line(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    sharing = _sharing_module()

    def failing(count: int, cores: list[int], rounds: int) -> float:
        raise RuntimeError("a ring process failed (its error is above)")

    monkeypatch.setattr(sharing, "cpu_per_round", failing)
    assert sharing.main(["--counts", "2", "--repeats", "1"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["benchmarks/sharing.py: 2 processes: a ring process failed (its error is "
                   "above)"]


def test_a_group_whose_agent_sent_no_set_fails_its_check() -> None:
    group = measure.Group(25, "posterior", 1)
    for _ in range(3):  # nudged apart before each round, the agents go on
        group.nudge()
        group.round()
        group.check_going()
    # An agent whose last round sent no particle set (it stopped iterating) would leave
    # the next rounds timing nothing.
    group.outs[1] = [s for s in group.outs[1] if s.channel != CONSENSUS]
    with pytest.raises(RuntimeError, match="the consensus stopped"):
        group.check_going()
