"""A real link cut: the world (with the recorder) and two agents, each in a network
namespace of its own, joined by veth links; the link between the agents goes down for
a few seconds and comes back. The agents go on alone (single-robot mode) while it is
down, and merge again (consensus) once it is up."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests import netns
from tests.live_support import write_pair
from tests.runtime_support import Processes, new_run_id, rows, wait_until

CUT_S = 4.0


@pytest.fixture
def network() -> Iterator[netns.Network]:
    reason = netns.unavailable()
    if reason is not None:
        pytest.skip(f"network namespaces unavailable: {reason}")
    with netns.mesh([1, 2]) as net:
        yield net


def test_agents_go_on_alone_while_their_link_is_down_and_merge_again_after(
        network: netns.Network, tmp_path: Path) -> None:
    run, out = new_run_id(), tmp_path / "out"
    scenario = write_pair(tmp_path / "pair.toml", steps=360)
    config = tmp_path / "zenoh.json5"
    config.write_text(netns.ZENOH_CONFIG)
    with Processes() as procs:
        started, _ = netns.start_in_namespaces(procs, network, run, scenario, out, config,
                                               [1, 2], "--realtime", "--rate=4",
                                               deadline_s=0.2)
        multi = lambda: [r for r in rows(out) if r["mode"] == "multi"]  # noqa: E731
        wait_until(lambda: len(multi()) >= 20, 90, "the agents to merge")
        network.set_link("a1", "a2", up=False)
        cut = max(int(r["timestep"]) for r in rows(out))
        time.sleep(CUT_S)
        network.set_link("a1", "a2", up=True)
        restored = max(int(r["timestep"]) for r in rows(out))
        for name, proc in started.items():
            code, err = procs.finish(proc, timeout_s=120)
            assert code == 0, f"{name}: {err}"
    table = rows(out)
    for k in "12":
        mine = [r for r in table if r["robot"] == k]
        assert [int(r["timestep"]) for r in mine] == list(range(len(mine)))  # none lost
        modes = {int(r["timestep"]): r["mode"] for r in mine}
        during = [modes[t] for t in range(cut + 25, restored)]  # a lease after the cut
        assert during and set(during) == {"single"}, f"robot {k} during the cut: {during}"
        after = [t for t in range(restored, len(mine)) if modes[t] == "multi"]
        assert after, f"robot {k} never merged again after the link came back"
