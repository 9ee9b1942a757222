"""A real link cut: the world (with the recorder) and two agents, each in a network
namespace of its own, joined by veth links; the link between the agents goes down for
a few seconds and comes back. The agents go on alone (single-robot mode) while it is
down, and merge again (consensus) once it is up."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from cslam.launcher import free_port
from tests import netns
from tests.live_support import write_pair
from tests.runtime_support import Processes, new_run_id, rows, wait_until

CUT_S = 4.0
# A short link lease, so that a peer behind a cut link is known to be gone within 1 s;
# and connect endpoints tried again and again (they may not listen yet, or the link to
# them may be down): Zenoh then links up again as soon as it can.
ZENOH_CONFIG = """{
  transport: { link: { tx: { lease: 1000, keep_alive: 4 } } },
  connect: { exit_on_failure: false, timeout_ms: 30000,
             retry: { period_init_ms: 250, period_max_ms: 500, period_increase_factor: 2 } },
}
"""


@pytest.fixture
def network() -> Iterator[netns.Network]:
    reason = netns.unavailable()
    if reason is not None:
        pytest.skip(f"network namespaces unavailable: {reason}")
    with netns.Network(["w", "a1", "a2"], [("w", "a1"), ("w", "a2"), ("a1", "a2")]) as net:
        yield net


def start_in_namespaces(procs: Processes, net: netns.Network, run: str, scenario: Path,
                        out: Path, zenoh_config: Path, *world_options: str,
                        deadline_s: float) -> dict[str, object]:
    """World and recorder in namespace w, agent k in ak; every process listens only on
    its links' addresses. The agents connect to the world and to each other (peers
    found by gossip alone are not linked again after a cut), the recorder finds them
    by gossip."""
    port, rec_port = free_port(), free_port()
    agent_ports = {"a1": free_port(), "a2": free_port()}
    common = [f"--run={run}", "--log-level=warning", f"--zenoh-config={zenoh_config}",
              "--connect-timeout=30"]
    on_w = [net.address("w", a) for a in ("a1", "a2")]
    started = {"world": procs.start(
        "world", f"--scenario={scenario}", *world_options, *common, "--expect-recorder",
        f"--deadline={deadline_s:g}", *(f"--listen=tcp/{a}:{port}" for a in on_w),
        f"--listen=tcp/127.0.0.1:{port}", run=run, prefix=net.exec_prefix("w"))}
    started["record"] = procs.start(
        "record", *common, f"--connect=tcp/127.0.0.1:{port}", f"--out={out}", "--quiet",
        "--no-progress", *(f"--listen=tcp/{a}:{rec_port}" for a in on_w), run=run,
        prefix=net.exec_prefix("w"))
    for k, other in (("a1", "a2"), ("a2", "a1")):
        started[k] = procs.start(
            "agent", f"--id={k[1]}", *common, f"--deadline={deadline_s:g}",
            f"--connect=tcp/{net.address('w', k)}:{port}",
            f"--connect=tcp/{net.address(other, k)}:{agent_ports[other]}",
            f"--listen=tcp/{net.address(k, other)}:{agent_ports[k]}", run=run,
            prefix=net.exec_prefix(k))
    return started


def test_agents_go_on_alone_while_their_link_is_down_and_merge_again_after(
        network: netns.Network, tmp_path: Path) -> None:
    run, out = new_run_id(), tmp_path / "out"
    scenario = write_pair(tmp_path / "pair.toml", steps=360)
    config = tmp_path / "zenoh.json5"
    config.write_text(ZENOH_CONFIG)
    with Processes() as procs:
        started = start_in_namespaces(procs, network, run, scenario, out, config,
                                      "--realtime", "--rate=4", deadline_s=0.2)
        multi = lambda: [r for r in rows(out) if r["mode"] == "multi"]  # noqa: E731
        wait_until(lambda: len(multi()) >= 20, 90, "the agents to merge")
        network.set_link("a1", "a2", up=False)
        cut = max(int(r["timestep"]) for r in rows(out))
        time.sleep(CUT_S)
        network.set_link("a1", "a2", up=True)
        restored = max(int(r["timestep"]) for r in rows(out))
        for name, proc in started.items():
            code, err = procs.finish(proc, timeout_s=120)  # type: ignore[arg-type]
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
