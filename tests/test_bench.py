"""The cheap parts of `cslam bench` (the measurements themselves are not tests)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cslam.bench import scaling_figure
from cslam.measure import (
    Exchange,
    bytes_per_iteration,
    codec_ms,
    consensus_local_ms,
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
    assert set(codec_ms(25, rounds=3)) == {"full_encode", "full_decode", "compact_send",
                                            "compact_receive"}


def test_scaling_figure_is_a_png(tmp_path: Path) -> None:
    spread = {"median": 1.0, "min": 0.9, "max": 1.1}
    detail = {str(k): {"wall_s_per_timestep": spread, "realtime_factor": spread}
              for k in (4, 8)}
    apart = {"8": spread}
    for result in ({"scaling_detail": detail},
                   {"scaling_detail": detail, "scaling_one_team_detail": detail,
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
    s = simultaneous(2, "paper", steps=20, repeats=1)
    assert 0.0 < s["min"] <= s["median"] <= s["max"] < 0.1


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
