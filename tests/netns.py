"""Linux network namespaces joined by veth links, made for one test and always removed:
real link cuts (`ip link set DEV down`) between processes of a run.

``Network(["w", "a1", "a2"], [("w", "a1"), ("w", "a2"), ("a1", "a2")])`` makes one
namespace per name and one veth pair per link, each link its own /24 of 10.231.0.0/16;
``address("a1", "a2")`` is a1's address on its link to a2, ``exec_prefix("a1")`` the
command prefix that runs a process inside a1, and ``set_link("a1", "a2", up=False)``
cuts the link. Needs root (CAP_NET_ADMIN) and the ``ip`` command: ``unavailable()``
says why not, for a skip.
"""

from __future__ import annotations

import shutil
import subprocess
import uuid
from types import TracebackType
from typing import Self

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
