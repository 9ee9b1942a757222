"""Linux network namespaces joined by veth links, made for one test and always removed:
real link cuts (`ip link set DEV down`) between processes of a run.

``Network(["w", "a1", "a2"], [("w", "a1"), ("w", "a2"), ("a1", "a2")])`` makes one
namespace per name and one veth pair per link, each link its own /24 of 10.231.0.0/16;
``address("a1", "a2")`` is a1's address on its link to a2, ``exec_prefix("a1")`` the
command prefix that runs a process inside a1, ``set_link("a1", "a2", up=False)`` cuts
the link and ``cut_for("a1", ["a2"], 4.0)`` cuts it for 4 s. ``mesh`` and
``start_in_namespaces`` lay out a whole run. Needs root (CAP_NET_ADMIN) and the ``ip``
command: ``unavailable()`` says why not, for a skip."""

from __future__ import annotations

import shutil
import subprocess
import time
import uuid
from pathlib import Path
from types import TracebackType
from typing import Self

from tests.runtime_support import Processes

_SUBNET = "10.231"


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=10)


def unavailable() -> str | None:
    """Why namespaces cannot be made here, or None if they can."""
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    name = f"cscheck{uuid.uuid4().hex[:6]}"
    try:
        _ip("netns", "add", name)
    except (subprocess.CalledProcessError, OSError) as err:
        detail = getattr(err, "stderr", "") or str(err)
        return f"cannot create a network namespace ({detail.strip()}): needs root"
    _ip("netns", "del", name)
    return None


class Network:
    """Namespaces and veth links; a context manager that removes them all."""

    def __init__(self, names: list[str], links: list[tuple[str, str]]) -> None:
        tag = uuid.uuid4().hex[:6]
        self.ns = {n: f"cs{tag}{n}" for n in names}
        self.links = links
        self._dev: dict[tuple[str, str], str] = {}
        self._addr: dict[tuple[str, str], str] = {}
        for i, (a, b) in enumerate(links):
            for end, (me, other) in enumerate(((a, b), (b, a))):
                self._dev[(me, other)] = f"v{tag}{i}{'ab'[end]}"  # at most 15 characters
                self._addr[(me, other)] = f"{_SUBNET}.{i + 1}.{end + 1}"

    def __enter__(self) -> Self:
        try:
            for ns in self.ns.values():
                _ip("netns", "add", ns)
                _ip("-n", ns, "link", "set", "lo", "up")
            for a, b in self.links:
                dev_a, dev_b = self._dev[(a, b)], self._dev[(b, a)]
                _ip("link", "add", dev_a, "type", "veth", "peer", "name", dev_b)
                for me, other, dev in ((a, b, dev_a), (b, a, dev_b)):
                    _ip("link", "set", dev, "netns", self.ns[me])
                    _ip("-n", self.ns[me], "addr", "add", f"{self._addr[(me, other)]}/24",
                        "dev", dev)
                    _ip("-n", self.ns[me], "link", "set", dev, "up")
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        """Delete the namespaces (their veth ends go with them)."""
        for ns in self.ns.values():
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)

    def address(self, me: str, other: str) -> str:
        """``me``'s address on its link to ``other``."""
        return self._addr[(me, other)]

    def exec_prefix(self, name: str) -> list[str]:
        """The prefix of a command line that runs it in namespace ``name``."""
        return ["ip", "netns", "exec", self.ns[name]]

    def set_link(self, a: str, b: str, up: bool) -> None:
        """Take the link between ``a`` and ``b`` down or up (both ends)."""
        for me, other in ((a, b), (b, a)):
            _ip("-n", self.ns[me], "link", "set", self._dev[(me, other)],
                "up" if up else "down")

    def cut_for(self, a: str, others: list[str], seconds: float) -> None:
        """Take the links between ``a`` and each of ``others`` down for ``seconds``, then
        up again."""
        for b in others:
            self.set_link(a, b, up=False)
        time.sleep(seconds)
        for b in others:
            self.set_link(a, b, up=True)


def mesh(robots: list[int]) -> Network:
    """Namespace ``w`` (for the world and the recorder) and ``a<k>`` per robot; each
    agent linked to ``w`` and to every other agent."""
    agents = [f"a{k}" for k in robots]
    links = [("w", a) for a in agents]
    links += [(a, b) for i, a in enumerate(agents) for b in agents[i + 1:]]
    return Network(["w", *agents], links)


def start_in_namespaces(procs: Processes, net: Network, run: str, scenario: Path,
                        out: Path, zenoh_config: Path, robots: list[int],
                        *world_options: str, deadline_s: float
                        ) -> tuple[dict[str, subprocess.Popen[str]], list[str]]:
    """A run in the namespaces of ``mesh(robots)``: world and recorder in ``w``, agent k
    in ``a<k>``, every process listening only on its links' addresses. The agents
    connect to the world and to each other (peers found by gossip alone are not linked
    again after a cut); the recorder finds them by gossip. Returns the processes (by
    name: ``world``, ``record``, ``1``, ...) and the world's endpoints."""
    from cslam.launcher import free_port

    port, rec_port = free_port(), free_port()
    agent_port = {k: free_port() for k in robots}
    common = [f"--run={run}", "--log-level=warning", f"--zenoh-config={zenoh_config}",
              "--connect-timeout=30"]
    on_w = [net.address("w", f"a{k}") for k in robots]
    world = [f"tcp/{a}:{port}" for a in on_w]
    started = {"world": procs.start(
        "world", f"--scenario={scenario}", *world_options, *common, "--expect-recorder",
        f"--deadline={deadline_s:g}", *(f"--listen={e}" for e in world),
        f"--listen=tcp/127.0.0.1:{port}", run=run, prefix=net.exec_prefix("w"))}
    started["record"] = procs.start(
        "record", *common, f"--connect=tcp/127.0.0.1:{port}", f"--out={out}", "--quiet",
        "--no-progress", *(f"--listen=tcp/{a}:{rec_port}" for a in on_w), run=run,
        prefix=net.exec_prefix("w"))
    for k in robots:
        me = f"a{k}"
        peers = [f"--connect=tcp/{net.address(f'a{j}', me)}:{agent_port[j]}"
                 for j in robots if j != k]
        listen = [f"--listen=tcp/{net.address(me, f'a{j}')}:{agent_port[k]}"
                  for j in robots if j != k]
        started[str(k)] = procs.start(
            "agent", f"--id={k}", *common, f"--deadline={deadline_s:g}",
            f"--connect=tcp/{net.address('w', me)}:{port}", *peers, *listen, run=run,
            prefix=net.exec_prefix(me))
    return started, world


# A short link lease, so that a peer behind a cut link is known to be gone within 1 s;
# and connect endpoints tried again and again (they may not listen yet, or the link to
# them may be down): Zenoh then links up again as soon as it can.
ZENOH_CONFIG = """{
  transport: { link: { tx: { lease: 1000, keep_alive: 4 } } },
  connect: { exit_on_failure: false, timeout_ms: 30000,
             retry: { period_init_ms: 250, period_max_ms: 500, period_increase_factor: 2 } },
}
"""
# The same without shared memory, as between hosts: namespaces of one machine share it,
# and a consensus set in shared memory is a few bytes on the link, so a cut does not
# fill the link's queue as it does between hosts.
ZENOH_CONFIG_BETWEEN_HOSTS = ZENOH_CONFIG.replace(
    "keep_alive: 4 } } },", "keep_alive: 4 } }, shared_memory: { enabled: false } },")
assert "shared_memory" in ZENOH_CONFIG_BETWEEN_HOSTS  # the replacement above took
