"""Zenoh alone across a real link cut: how soon peers hear each other again.

    python benchmarks/relink.py [--robots 4] [--cut 4] [--runs 3] [--rx-threads 16] [--hub]
                                [--direct] [--hold-ms MS]

No cslam process takes part: each peer is a bare Zenoh session in a network namespace
of its own, linked to every other by veth (``tests/netns.py``), with that file's
``ZENOH_CONFIG`` (1 s lease, connect endpoints retried). Each connects to every other
(as the agents of ``tests/test_netns.py`` do) and publishes a 150 kB payload 20 times a
second on its own key, which every other subscribes to with a callback. Robot 1's
links go down for ``--cut`` seconds and come back. For each run the table gives, per
sender and receiver, how long after the links came back the first payload published
after that arrived, or "never" within the run. ``--hub`` adds a peer linked to every
robot by links that stay up, as the world of the netns test.
The callbacks run on a Python thread of the binding's unless ``--direct``, which runs
them as cslam's processes do (``protocol.bus``: on Zenoh's own thread, its Python
thread state kept); ``--hold-ms`` has each peer run Python code (the GIL held) for
that long after each put, as an agent's main thread does while it computes.

``--rx-threads`` sets Zenoh's receive threads (``ZENOH_RUNTIME``); 0 leaves Zenoh's
default (2). cslam's processes run ``protocol.session.RX_THREADS`` (16): with two, a
peer cut off from two others at once waits on both lost links (Zenoh closes each on a
receive thread, up to the socket's 10 s linger) and hears nothing else meanwhile.
Needs root for the namespaces.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from protocol.bus import _direct  # noqa: E402
from protocol.session import RX_THREADS, ZENOH_RUNTIME_ENV, build_config  # noqa: E402
from tests import netns  # noqa: E402

PAYLOAD_BYTES = 150_000  # about a consensus set of the paper scenario
PERIOD_S = 0.05
SETTLE_S = 5.0  # linked up and publishing before the cut
AFTER_S = 8.0  # watched after the links are back


def peer(me: int, robots: int, listen: list[str], connect: list[str], config: Path,
         until: float, log: Path, direct: bool, hold_s: float) -> None:
    """Publish on ``relink/<me>`` and record (arrival, sender, sent) of every payload of
    the others until the wall clock passes ``until``; then write them to ``log``. The
    session is configured as cslam's are (``build_config``), but opened directly: the
    receive threads are what the parent put in the environment."""
    import zenoh

    session = zenoh.open(build_config(connect, listen, config))
    got: list[tuple[float, int, float]] = []

    def on_sample(sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        got.append((time.time(), int(str(sample.key_expr).rsplit("/", 1)[1]),
                    struct.unpack("d", data[:8])[0]))

    handler = _direct(on_sample) if direct else on_sample
    subscribers = [session.declare_subscriber(f"relink/{k}", handler)
                   for k in range(1, robots + 1) if k != me]
    publisher = session.declare_publisher(f"relink/{me}",
                                          congestion_control=zenoh.CongestionControl.DROP)
    pad = bytes(PAYLOAD_BYTES)
    while time.time() < until:
        publisher.put(struct.pack("d", time.time()) + pad)
        busy_until = time.perf_counter() + hold_s
        while time.perf_counter() < busy_until:  # Python code: holds the GIL
            pass
        time.sleep(max(0.0, PERIOD_S - hold_s))
    log.write_text(json.dumps(got))
    del subscribers
    os._exit(0)  # closing a session whose links were cut can take the linger's 10 s


def one_run(robots: int, cut_s: float, rx_threads: int, hub: bool, tmp: Path,
            direct: bool = False, hold_s: float = 0.0) -> dict[tuple[int, int], float | None]:
    """(sender, receiver) -> seconds from the links' return to the first payload sent
    after it, or None if none came, for every pair with robot 1 in it. ``hub``: one more
    peer, in namespace ``w``, linked to every robot by a link that stays up (as the
    world of the netns test); it publishes on a key no one subscribes to."""
    from cslam.launcher import free_port

    ids = list(range(1, robots + 1))
    names = [f"a{k}" for k in ids]
    env = dict(os.environ)
    env.pop(ZENOH_RUNTIME_ENV, None)
    if rx_threads:
        env[ZENOH_RUNTIME_ENV] = f"(rx: (worker_threads: {rx_threads}))"
    until = time.time() + SETTLE_S + cut_s + AFTER_S
    config = tmp / "zenoh.json5"
    common = {"config": str(config), "until": until, "direct": direct, "hold_s": hold_s}
    config.write_text(netns.ZENOH_CONFIG)
    links = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
    with netns.Network(["w", *names] if hub else names,
                       links + [("w", a) for a in names] if hub else links) as net:
        port = {k: free_port() for k in ids}
        hub_port = free_port()
        specs = {}
        if hub:
            specs["w"] = {**common, "me": 0, "robots": 0, "log": str(tmp / "w.json"),
                          "listen": [f"tcp/{net.address('w', a)}:{hub_port}" for a in names],
                          "connect": []}
        for k in ids:
            me = f"a{k}"
            specs[me] = {**common, "me": k, "robots": robots, "log": str(tmp / f"{k}.json"),
                         "listen": [f"tcp/{net.address(me, f'a{j}')}:{port[k]}"
                                    for j in ids if j != k],
                         "connect": [f"tcp/{net.address(f'a{j}', me)}:{port[j]}"
                                     for j in ids if j != k]
                         + ([f"tcp/{net.address('w', me)}:{hub_port}"] if hub else [])}
        procs = []
        try:
            for name, spec in specs.items():
                procs.append(subprocess.Popen(
                    [*net.exec_prefix(name), sys.executable, __file__, "--peer",
                     json.dumps(spec)], env=env))
            time.sleep(SETTLE_S)
            net.cut_for("a1", names[1:], cut_s)
            back = time.time()
            for p in procs:
                p.wait(timeout=AFTER_S + 30)
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
                    p.wait()
    logs = {k: json.loads((tmp / f"{k}.json").read_text()) for k in ids}
    out: dict[tuple[int, int], float | None] = {}
    for k in ids:
        for j in ids:
            if j != k and 1 in (j, k):
                after = [at for at, sender, sent in logs[k] if sender == j and sent > back]
                out[(j, k)] = min(after) - back if after else None
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--robots", type=int, default=4)
    parser.add_argument("--cut", type=float, default=4.0, help="seconds the links are down")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--rx-threads", type=int, default=RX_THREADS,
                        help=f"Zenoh's receive threads (default {RX_THREADS}, as cslam's "
                             "processes; 0: Zenoh's default)")
    parser.add_argument("--hub", action="store_true",
                        help="one more peer linked to every robot by links that stay up, "
                             "as the world of tests/test_netns.py")
    parser.add_argument("--direct", action="store_true",
                        help="run the callbacks as cslam's processes do: on Zenoh's own "
                             "thread, its Python thread state kept (protocol.bus)")
    parser.add_argument("--hold-ms", type=float, default=0.0,
                        help="after each put, run Python code for this long (the GIL held, "
                             "as an agent's main thread computing)")
    parser.add_argument("--peer", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.peer:
        s = json.loads(args.peer)
        peer(s["me"], s["robots"], s["listen"], s["connect"], Path(s["config"]), s["until"],
             Path(s["log"]), s["direct"], s["hold_s"])
        return
    reason = netns.unavailable()
    if reason is not None:
        sys.exit(f"relink: network namespaces unavailable: {reason}")
    if args.robots < 2 or args.runs < 1 or args.cut <= 0 or args.hold_ms < 0:
        sys.exit("relink: needs --robots >= 2, --runs >= 1, --cut > 0 and --hold-ms >= 0")
    threads = args.rx_threads or "Zenoh's default"
    hub = ", and a hub linked to all" if args.hub else ""
    how = "on Zenoh's threads" if args.direct else "on a Python thread"
    print(f"{args.robots} peers{hub}, robot 1 cut off for {args.cut:g} s, receive threads: "
          f"{threads}, callbacks {how}, the GIL held {args.hold_ms:g} ms after each put; "
          "seconds from the links' return to the first new payload "
          "(sender->receiver)", flush=True)
    worst = []
    for run in range(1, args.runs + 1):
        with tempfile.TemporaryDirectory(prefix="cslam-relink-") as tmp:
            times = one_run(args.robots, args.cut, args.rx_threads, args.hub, Path(tmp),
                            args.direct, args.hold_ms / 1e3)
        cells = [f"{j}->{k} {'never' if t is None else f'{t:.2f}'}"
                 for (j, k), t in sorted(times.items())]
        worst.append(None if None in times.values() else max(times.values()))
        print(f"  run {run}: " + ", ".join(cells), flush=True)
    never = sum(w is None for w in worst)
    came = [w for w in worst if w is not None]
    print(f"worst pair per run: {', '.join('never' if w is None else f'{w:.2f}' for w in worst)}"
          f"; runs with a pair that never heard the other again: {never} of {len(worst)}"
          + (f"; median of the others {statistics.median(came):.2f} s" if came else ""))


if __name__ == "__main__":
    main()
