"""A real link cut: the world (with the recorder) and the agents, each in a network
namespace of its own, joined by veth links; robot 1's links to every other agent go
down for a few seconds and come back (its link to the world stays). Robot 1 goes on
alone (single-robot mode) while they are down, the others together; all merge again
(consensus) once they are up, and robot 1 keeps pace with the others throughout.

Zenoh takes up to 10 s to close each lost link, on one of its receive threads: a
process has enough of them to go on hearing its other links meanwhile."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from protocol.session import RX_THREADS, ZENOH_RUNTIME_ENV
from tests import netns
from tests.live_support import write_row
from tests.runtime_support import Processes, new_run_id, rows, wait_until

CUT_S = 4.0
RATE = 4  # timesteps of 0.2 s simulated time, run 4 times as fast: 0.05 s each
# How soon robot 1 must merge again once its links are back (timesteps): TCP resends
# what a cut link lost with exponential backoff, so its next try can come up to about
# as long after the link is back as the cut lasted; then a second for the agents.
MERGE_WITHIN = round((CUT_S + 1.0) / (0.2 / RATE))
# Runs of a case, at most, for one that holds throughout (README, "A real link cut"):
# beside two busy loops, 76 of 77 held; the other had robot 1 stalled for seconds in the
# cut. A change that breaks the behaviour fails both.
ATTEMPTS = 2


@pytest.fixture(params=[2, 3, 4], ids=lambda n: f"{n}-robots")
def network(request: pytest.FixtureRequest) -> Iterator[netns.Network]:
    reason = netns.unavailable()
    if reason is not None:
        pytest.skip(f"network namespaces unavailable: {reason}")
    with netns.mesh(list(range(1, request.param + 1))) as net:
        yield net


def test_a_robot_cut_off_from_the_others_goes_on_alone_and_merges_again_after(
        network: netns.Network, tmp_path: Path) -> None:
    failures = []
    for attempt in range(ATTEMPTS):
        try:
            _cut_and_check(network, tmp_path / f"attempt-{attempt}")
            return
        except AssertionError as err:
            failures.append(str(err).splitlines()[0])
    pytest.fail(f"failed in all {ATTEMPTS} runs: " + "; ".join(failures))


def _cut_and_check(network: netns.Network, tmp_path: Path) -> None:
    tmp_path.mkdir()
    robots = [int(n[1:]) for n in network.ns if n != "w"]
    others = [f"a{k}" for k in robots if k != 1]
    run, out = new_run_id(), tmp_path / "out"
    scenario = write_row(tmp_path / "row.toml", len(robots), steps=360)
    config = tmp_path / "zenoh.json5"
    config.write_text(netns.ZENOH_CONFIG)
    with Processes() as procs:
        started, _ = netns.start_in_namespaces(procs, network, run, scenario, out, config,
                                               robots, "--realtime", f"--rate={RATE}",
                                               deadline_s=0.2)
        multi = lambda: {r["robot"] for r in rows(out) if r["mode"] == "multi"}  # noqa: E731
        wait_until(lambda: len(multi()) == len(robots), 90, "the agents to merge")
        cut = max(int(r["timestep"]) for r in rows(out))
        network.cut_for("a1", others, CUT_S)
        now = rows(out)
        restored = max(int(r["timestep"]) for r in now)
        lag = restored - max(int(r["timestep"]) for r in now if r["robot"] == "1")
        for name, proc in started.items():
            code, err = procs.finish(proc, timeout_s=120)
            assert code == 0, f"{name}: {err}"
    assert lag <= 10, f"robot 1 stalled: {lag} timesteps behind when the links came back"
    table = rows(out)
    mine = {k: [r for r in table if r["robot"] == str(k)] for k in robots}
    for k, own in mine.items():
        assert [int(r["timestep"]) for r in own] == list(range(len(own))), k  # none lost
    last = {k: len(own) - 1 for k, own in mine.items()}
    assert last[1] >= max(last.values()) - 3, f"robot 1 fell behind: last timesteps {last}"
    modes = {k: {int(r["timestep"]): r["mode"] for r in own} for k, own in mine.items()}
    during = [modes[1][t] for t in range(cut + 25, restored)]  # a lease after the cut
    assert during and set(during) == {"single"}, f"robot 1 during the cut: {during}"
    if len(robots) > 2:  # the others stay together
        assert {modes[2][t] for t in range(cut + 25, restored)} == {"multi"}
    for k in robots:
        back = [t for t in range(restored, last[k] + 1) if modes[k][t] == "multi"]
        assert back, f"robot {k} never merged again after the links came back"
        assert back[0] - restored <= MERGE_WITHIN, \
            f"robot {k} merged {back[0] - restored} steps late"
    heard = [int(r["msgs_recv"]) for r in mine[1][restored:] if r["mode"] == "multi"]
    assert heard and min(heard) > 0, "robot 1 merged without messages"


# Two linked sessions opened as every process opens one; prints Zenoh's receive threads.
_COUNT_RX_THREADS = """
import os, time
from cslam.launcher import free_port
from protocol.session import build_config, open_session
port = free_port()
server = open_session(build_config([], [f"tcp/127.0.0.1:{port}"]))
client = open_session(build_config([f"tcp/127.0.0.1:{port}"], ["tcp/127.0.0.1:0"]))
names = lambda: [open(f"/proc/self/task/{t}/comm").read() for t in os.listdir("/proc/self/task")]
count = lambda: sum(n.startswith("rx-") for n in names())
# Zenoh starts its threads one by one: wait until none has come for half a second.
until, seen, since = time.monotonic() + 20, count(), time.monotonic()
while time.monotonic() < until and (seen == 0 or time.monotonic() < since + 0.5):
    time.sleep(0.05)
    if count() != seen:
        seen, since = count(), time.monotonic()
print(seen)
"""


@pytest.mark.parametrize(("runtime", "threads"),
                         [(None, RX_THREADS), ("(rx: (worker_threads: 3))", 3)])
def test_a_process_has_the_receive_threads_to_lose_many_links_at_once(
        runtime: str | None, threads: int) -> None:
    env = {k: v for k, v in os.environ.items() if k != ZENOH_RUNTIME_ENV}
    if runtime is not None:  # the user's own setting wins
        env[ZENOH_RUNTIME_ENV] = runtime
    done = subprocess.run([sys.executable, "-c", _COUNT_RX_THREADS], env=env, text=True,
                          capture_output=True, timeout=60, check=True)
    assert int(done.stdout) == threads
