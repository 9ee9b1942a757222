"""The pure pieces of the runtime: keys, Zenoh configuration, header peeking, byte
accounting, the inbox's delivery rules, the sensor-data gate and the order of the
world's puts (no network)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import msgpack
import numpy as np
import pytest

from agents import process
from agents.agent import Phase
from agents.gate import SenseGate
from agents.inbox import Envelope, Inbox
from agents.process import Recent
from cslam import launcher
from protocol import ConsensusDone, Header, ProtocolError, decode, encode, peek
from protocol.accounting import ANY, COLUMNS, Ledger, traffic_table
from protocol.bus import Incoming, Presence
from protocol.keys import (
    AGENT,
    CONSENSUS,
    RECORDER,
    REPORT,
    SENSE,
    TRUTH,
    WORLD,
    agent_key,
    alive_key,
    check_run,
    parse_key,
    robot_world_key,
    world_key,
)
from protocol.session import RUST_LOG_ENV, SessionError, _get, build_config
from tests.factories import (
    agent_config,
    consensus_msg,
    random_particles,
    report_msg,
    sensor_data,
)
from tests.runtime_support import ScriptBus
from world.process import Stepping, WorldProcess
from world.scenario import load_scenario
from world.simulation import World

# --- keys ------------------------------------------------------------------------------


def _bindable(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((launcher.HOST, port))
        except OSError:
            return False
    return True


def test_a_free_port_lies_below_the_ports_the_kernel_hands_out() -> None:
    """The world's port is picked a second before the world binds it: a port of the
    kernel's ephemeral range can meanwhile go to any other socket."""
    span = launcher.ephemeral_ports()
    if span is None or span[0] <= launcher.PORT_FLOOR:
        pytest.skip("no room below this kernel's ephemeral ports")
    ports = {launcher.free_port() for _ in range(30)}
    assert all(launcher.PORT_FLOOR <= p < span[0] for p in ports) and len(ports) > 20
    assert all(_bindable(p) for p in ports)


def test_a_port_in_use_is_not_offered(monkeypatch: pytest.MonkeyPatch) -> None:
    span = launcher.ephemeral_ports()
    if span is None or span[0] <= launcher.PORT_FLOOR:
        pytest.skip("no room below this kernel's ephemeral ports")
    taken, other = launcher.free_port(), launcher.free_port()
    picks = iter([taken, other])
    monkeypatch.setattr(launcher.random, "Random",
                        lambda: SimpleNamespace(randrange=lambda lo, hi: next(picks)))
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as held:
        held.bind((launcher.HOST, taken))
        held.listen()
        assert launcher.free_port() == other


@pytest.mark.parametrize("span", [None, (1024, 65535)])
def test_without_room_below_them_a_free_port_comes_from_the_kernel(
        monkeypatch: pytest.MonkeyPatch, span: tuple[int, int] | None) -> None:
    monkeypatch.setattr(launcher, "ephemeral_ports", lambda: span)
    port = launcher.free_port()
    assert port > 0 and _bindable(port)


@pytest.mark.skipif(not hasattr(os, "SCHED_BATCH"), reason="Linux scheduling policies")
def test_a_child_started_for_a_lockstep_run_is_under_batch_scheduling() -> None:
    # An agent that waits for a world nobody started: alive long enough to look at.
    argv = ["agent", "--id=1", "--run=sched", "--log-level=error", "--connect-timeout=30",
            f"--connect=tcp/{launcher.HOST}:{launcher.free_port()}"]
    with launcher.Launch() as launch:
        batch, normal = launch.start("batch", argv, batch=True), launch.start("normal", argv)
        assert os.sched_getscheduler(batch.proc.pid) == os.SCHED_BATCH
        assert os.sched_getscheduler(normal.proc.pid) == os.SCHED_OTHER


@pytest.mark.parametrize("batch", [True, False])
def test_a_run_starts_every_child_as_its_plan_says(batch: bool,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """The kernels are loaded (compiled, on a cold cache) once, before any agent starts:
    32 agents compiling them at once outlasted the world's join timeout."""
    started: list[tuple[str, bool]] = []
    monkeypatch.setattr(launcher.kernels, "AVAILABLE", True)
    monkeypatch.setattr(launcher.kernels, "warm_up", lambda: started.append(("kernels", False)))

    class Launch:
        relay = None

        def start(self, name: str, argv: list[str], batch: bool = False) -> launcher.Child:
            started.append((argv[0], batch))
            done = SimpleNamespace(poll=lambda: 0, returncode=0)
            return launcher.Child(name, done)  # type: ignore[arg-type]

    children = launcher.plan([1, 2], ["--scenario=x"], "r", Path("out"), 1.0, None,
                             progress=False, batch=batch)
    assert launcher._supervise(Launch(), children, None) == ([], False)  # type: ignore[arg-type]
    assert started == [("world", batch), ("record", batch), ("kernels", False),
                       ("agent", batch), ("agent", batch)]


def test_keys_are_built_under_the_run_and_parsed_back() -> None:
    assert robot_world_key("r1", 3, "sense") == "cslam/r1/world/3/sense"
    assert world_key("r1", "truth") == "cslam/r1/world/truth"
    assert agent_key("r1", "*", "report") == "cslam/r1/agent/*/report"
    assert alive_key("r1", "agent", 4) == "cslam/r1/alive/agent/4"
    k = parse_key(agent_key("r1", 12, "consensus"))
    assert (k.run, k.area, k.robot, k.channel) == ("r1", "agent", 12, "consensus")
    assert parse_key(world_key("r1", "info")).robot == 0
    k = parse_key(alive_key("r1", "recorder", 0))
    assert (k.area, k.channel, k.robot) == ("alive", "recorder", 0)


@pytest.mark.parametrize("key", ["other/r/agent/1/report", "cslam/r/agent/x/report",
                                 "cslam/r/agent/1", "cslam/r/alive/ghost/1", "cslam/r/p/q/1/2"])
def test_foreign_keys_are_refused(key: str) -> None:
    with pytest.raises(ValueError, match="key"):
        parse_key(key)


@pytest.mark.parametrize("run", ["", "a/b", "a*", "x" * 65, "a b"])
def test_run_ids_must_be_one_key_chunk(run: str) -> None:
    with pytest.raises(ValueError, match="run id"):
        check_run(run)


# --- zenoh configuration ----------------------------------------------------------------


@pytest.mark.parametrize("rust_log", [None, "info"])
def test_zenoh_logs_only_when_rust_log_says_so(rust_log: str | None) -> None:
    opens = ("from protocol.session import build_config, open_session\n"
             "open_session(build_config([], ['tcp/127.0.0.1:0'])).close()")
    env = {k: v for k, v in os.environ.items() if k != RUST_LOG_ENV}
    if rust_log is not None:
        env[RUST_LOG_ENV] = rust_log
    done = subprocess.run([sys.executable, "-c", opens], env=env, capture_output=True,
                          text=True, timeout=60, check=True)
    assert ("Using ZID" in done.stdout) == (rust_log is not None), done.stdout  # Zenoh's choice


def test_config_is_a_peer_without_multicast_that_gives_up_on_a_dead_endpoint() -> None:
    cfg = build_config(["tcp/127.0.0.1:7447"], ["tcp/127.0.0.1:0"], connect_timeout_s=2.5)
    assert _get(cfg, "mode") == "peer"
    assert _get(cfg, "scouting/multicast/enabled") is False
    assert _get(cfg, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert _get(cfg, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    assert _get(cfg, "connect/exit_on_failure") is True
    assert _get(cfg, "connect/timeout_ms") == 2500


def test_config_file_settings_win_over_the_defaults(tmp_path: Path) -> None:
    f = tmp_path / "z.json5"
    f.write_text('{ scouting: { multicast: { enabled: true } }, '
                 'connect: { endpoints: ["tcp/127.0.0.1:1"], exit_on_failure: false } }')
    cfg = build_config([], [], f)
    assert _get(cfg, "scouting/multicast/enabled") is True
    assert _get(cfg, "connect/exit_on_failure") is False
    assert _get(build_config(["tcp/127.0.0.1:2"], [], f), "connect/endpoints") == [
        "tcp/127.0.0.1:2"]


@pytest.mark.parametrize("text", ["{ mode: 3 ", '{ modee: "peer" }'])
def test_bad_config_files_and_endpoints_give_one_line(tmp_path: Path, text: str) -> None:
    f = tmp_path / "bad.json5"
    f.write_text(text)
    with pytest.raises(SessionError) as err:
        build_config([], [], f)
    assert "\n" not in str(err.value) and ".rs:" not in str(err.value)
    with pytest.raises(SessionError, match="connect/endpoints"):
        build_config(["nonsense"], [])


# --- peek ------------------------------------------------------------------------------


def test_peek_reads_the_routing_header_only() -> None:
    h = peek(encode(consensus_msg(random_particles(3, 2), sender=4, t=9, iteration=7)))
    assert (h.kind, h.sender, h.t, h.iteration) == ("consensus", 4, 9, 7)
    h = peek(encode(sensor_data(robot=2, t=5)))
    assert (h.kind, h.sender, h.t, h.iteration) == ("sense", 0, 5, 0)
    for bad in (b"", b"\x80", b"\x81\xa4kind\x01", bytes(64)):
        with pytest.raises(ProtocolError):
            peek(bad)
    head = {"v": 1, "kind": "consensus", "sender": 4, "t": 9, "iteration": 7}
    for field, value in (("sender", "4"), ("t", True), ("iteration", 7.0), ("kind", 1)):
        with pytest.raises(ProtocolError, match="no readable"):
            peek(msgpack.packb({**head, field: value}, use_bin_type=True))


def test_peek_finds_header_fields_beyond_the_first_bytes() -> None:
    # A long run id pushes sender, t and iteration past the bytes read first.
    msg = consensus_msg(random_particles(25, 40), sender=4, t=9, iteration=7, run="r" * 2000)
    assert peek(encode(msg)) == Header("consensus", 4, 9, 7)
    # The fields in another order than encode's (a foreign writer), arrays first.
    body = {"v": 1, "kind": "consensus", "means": b"\0" * 5000, "sender": 4, "t": 9,
            "iteration": 7}
    assert peek(msgpack.packb(body, use_bin_type=True)) == Header("consensus", 4, 9, 7)
    with pytest.raises(ProtocolError):  # cut inside the fields
        peek(msgpack.packb(body, use_bin_type=True)[:3000])


def test_peek_of_a_kind_without_iteration_stops_at_its_own_header() -> None:
    # A report has no iteration: its header is complete once kind, sender and t are
    # read, so the bytes after them (its map) need not be there.
    payload = encode(report_msg(sender=3, t=12))
    assert peek(payload[:200]) == Header("report", 3, 12, 0)


# --- accounting ------------------------------------------------------------------------


def test_ledger_counts_per_peer_and_kind_and_travels_as_a_message() -> None:
    ledger = Ledger()
    ledger.sent([2, 3], "consensus", 100)
    ledger.sent([ANY], "report", 40)
    ledger.replayed(2, "consensus", 100)
    ledger.received(2, "consensus", 90)
    ledger.received(2, "consensus", 10)
    ledger.dropped(3, "done", 7)
    stats = decode(encode(ledger.stats("r", "agent", 1, ["2: bad"])))
    table = traffic_table(stats)
    assert table["2"]["consensus"] == dict(zip(COLUMNS, [100, 1, 100, 1, 100, 2, 0, 0],
                                               strict=True))
    assert table["3"]["consensus"]["bytes_sent"] == 100
    assert table["3"]["done"]["msgs_dropped"] == 1
    assert table["*"]["report"]["bytes_sent"] == 40
    assert stats.rejections == ("2: bad",)


# --- inbox -----------------------------------------------------------------------------


def _agent(t: int, iteration: int = 0) -> SimpleNamespace:
    """What the inbox reads of an agent: at ``t``, iterating if ``iteration`` > 0."""
    return SimpleNamespace(timestep=t, iteration=iteration,
                           phase=Phase.ITERATING if iteration else Phase.IDLE)


def _env(sender: int, t: int, iteration: int, kind: str = "consensus") -> Envelope:
    return Envelope(sender, kind, t, iteration, f"{sender}/{t}/{iteration}/{kind}".encode())


def _ready(inbox: Inbox, agent: SimpleNamespace) -> list[bytes]:
    out = []
    while (env := inbox.pop_ready(agent)) is not None:  # type: ignore[arg-type]
        out.append(env.payload)
    return out


def test_inbox_delivers_only_a_neighbours_messages_of_that_timestep() -> None:
    dropped: list[str] = []
    inbox = Inbox(on_drop=lambda env, reason: dropped.append(reason))
    inbox.on_sense(5, [2])
    inbox.offer(_env(3, 5, 1))  # not a neighbour at 5
    inbox.offer(_env(2, 5, 1))
    inbox.offer(_env(2, 5, 1))  # a second copy
    assert _ready(inbox, _agent(5, 1)) == [b"2/5/1/consensus"]
    assert dropped == ["duplicate", "robot 3 is not a neighbour at timestep 5"]


def test_a_message_with_another_ones_header_does_not_shadow_it() -> None:
    dropped: list[str] = []
    inbox = Inbox(on_drop=lambda env, reason: dropped.append(reason))
    inbox.on_sense(5, [2])
    forged = Envelope(2, "consensus", 5, 1, b"forged")
    inbox.offer(forged)
    inbox.offer(_env(2, 5, 1))
    inbox.offer(Envelope(2, "consensus", 5, 1, b"forged"))  # equal bytes, a copy
    assert _ready(inbox, _agent(5, 1)) == [b"forged", b"2/5/1/consensus"]
    assert dropped == ["duplicate"]


def test_inbox_holds_what_the_agent_does_not_need_yet() -> None:
    inbox = Inbox()
    inbox.on_sense(5, [2])
    done = ConsensusDone.KIND
    inbox.offer(_env(2, 5, 2))  # the state of iteration 2, while we are at 1
    inbox.offer(_env(2, 5, 1, done))  # "done after 1" matters from iteration 2
    inbox.offer(_env(2, 6, 1))  # the next timestep: its sensor data is not in
    assert _ready(inbox, _agent(5, 1)) == []
    assert _ready(inbox, _agent(5, 2)) == [b"2/5/2/consensus", b"2/5/1/done"]
    inbox.on_sense(6, [2])
    assert _ready(inbox, _agent(5)) == []  # finished 5, not started 6
    assert _ready(inbox, _agent(6, 1)) == [b"2/6/1/consensus"]


def test_inbox_hands_over_what_is_left_once_the_agent_finished_the_timestep() -> None:
    dropped: list[str] = []
    inbox = Inbox(on_drop=lambda env, reason: dropped.append(reason))
    inbox.on_sense(5, [2, 3])
    inbox.offer(_env(3, 5, 4, ConsensusDone.KIND))
    assert _ready(inbox, _agent(5, 4)) == []
    assert _ready(inbox, _agent(5)) == [b"3/5/4/done"]  # finished at 4
    inbox.on_sense(6, [])
    inbox.on_sense(7, [])
    inbox.offer(_env(2, 5, 5))  # timestep 5 is closed once the agent works on 7
    assert _ready(inbox, _agent(7, 0)) == []
    assert dropped == ["timestep 5 is over"]


def test_inbox_lists_the_neighbours_of_open_timesteps_with_the_first_one() -> None:
    inbox = Inbox()
    inbox.on_sense(4, [1, 2])
    inbox.on_sense(5, [2, 3])
    assert inbox.neighbours() == {1: 4, 2: 4, 3: 5}
    assert inbox.neighbours_at(5) == {2, 3}
    inbox.pop_ready(_agent(6, 1))  # type: ignore[arg-type]  # closes 4
    assert inbox.neighbours() == {2: 5, 3: 5}


# --- sensor gate and recent messages ---------------------------------------------------


def test_sense_gate_waits_for_the_neighbours_reports_of_the_timestep_before() -> None:
    gate = SenseGate(wait_s=1.0)
    nbrs = {4: [2, 3]}
    gate.add(5, b"s5", now=0.0)
    gate.add(None, b"junk", now=0.0)
    assert gate.pop_ready(0.1, lambda t: nbrs.get(t, []), {2, 3}) is None
    gate.reported(2, 4)
    assert gate.unreported(4, [2, 3, 9], {2, 3}) == [3]  # 9 is not there
    assert gate.pop_ready(0.1, lambda t: nbrs.get(t, []), {2, 3}) is None
    assert gate.pop_ready(0.1, lambda t: nbrs.get(t, []), {2}) == b"s5"  # 3 left
    assert gate.pop_ready(0.1, lambda t: nbrs.get(t, []), {2}) == b"junk"
    gate.add(6, b"s6", now=1.0)
    assert gate.deadline() == 2.0
    assert gate.pop_ready(2.0, lambda t: [7], {7}) == b"s6"  # waited long enough
    assert gate.pop_ready(2.0, lambda t: [], set()) is None


def test_recent_keeps_two_timesteps_of_the_messages_meant_for_a_robot() -> None:
    recent = Recent(keep=2)
    recent.add(3, "consensus", (2,), b"a")
    recent.add(4, "consensus", (2, 5), b"b")
    recent.add(4, "done", (5,), b"c")
    assert recent.since(3, 2) == [("consensus", b"a"), ("consensus", b"b")]
    recent.add(5, "consensus", (2,), b"d")
    assert recent.since(0, 2) == [("consensus", b"b"), ("consensus", b"d")]
    assert recent.since(4, 5) == [("consensus", b"b"), ("done", b"c")]


def test_an_empty_ledger_is_a_valid_stats_message() -> None:
    stats = decode(encode(Ledger().stats("r", "world", 0)))
    assert np.asarray(stats.counts).shape == (0, len(COLUMNS))
    assert json.dumps(traffic_table(stats)) == "{}"


LEFT, THERE = Presence(RECORDER, 0, False), Presence(RECORDER, 0, True)


@pytest.mark.parametrize(("recorder", "events", "low", "high"), [
    (False, [], 0.0, 0.1),  # no recorder: the agent leaves at once
    (True, [0.3, LEFT], 0.3, 0.9),  # until the recorder has left
    (True, [0.3, THERE], 1.0, 1.5),  # at most LINGER_S
])
def test_an_agent_at_the_end_waits_for_the_recorder_to_leave(
        monkeypatch: pytest.MonkeyPatch, recorder: bool, events: list[Presence | float],
        low: float, high: float) -> None:
    """A recorder may still ask for a report lost on the way: the agent stays until it
    has left, at most ``LINGER_S``."""
    monkeypatch.setattr(process, "LINGER_S", 1.0)
    shell = process.AgentProcess(ScriptBus("linger", events), agent_config(),  # type: ignore[arg-type]
                                 deadline_s=1.0)
    if recorder:
        shell._on_presence(THERE)
    started = time.monotonic()
    shell._linger()
    assert low <= time.monotonic() - started < high


def test_an_agent_opens_its_bus_to_drop_rather_than_block(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # Blocking on a cut link's full queue stopped every agent for the whole cut.
    opened: list[bool] = []

    def open_bus(config: object, run: str, drop: bool = False) -> None:
        opened.append(drop)
        raise SessionError("stop here")

    monkeypatch.setattr(process.Bus, "open", open_bus)
    with pytest.raises(SessionError, match="stop here"):
        process.serve(1, "r", build_config([], []), deadline_s=1.0, join_timeout_s=1.0)
    assert opened == [True]


# --- the world's publication ------------------------------------------------------------


class _PutLog(ScriptBus):
    def __init__(self, run: str) -> None:
        super().__init__(run, [])
        self.puts: list[tuple[str, bytes]] = []

    def put(self, key: str, payload: bytes) -> None:
        self.puts.append((key, payload))


def test_the_world_puts_each_robots_sensor_data_before_the_ground_truth() -> None:
    """The agents wait for their sensor data, the recorder does not wait for the truth:
    in a lock-step run these puts are on the critical path, and come first."""
    world = World(load_scenario("paper"), "order")
    shell = WorldProcess(world, Stepping(realtime=False, rate=1.0, deadline_s=1.0,
                                         join_timeout_s=1.0, expect_recorder=False))
    shell.bus = bus = _PutLog("order")  # type: ignore[assignment]
    ahead = shell._compute()
    assert ahead is not None and not bus.puts  # computed and encoded, not yet published
    shell._publish(ahead)
    keys = [key for key, _ in bus.puts]
    robots = world.robot_ids
    assert keys == [robot_world_key("order", k, SENSE) for k in robots] + [
        world_key("order", TRUTH)]
    sensed = [decode(payload) for _, payload in bus.puts[:-1]]
    assert [(m.robot, m.t) for m in sensed] == [(k, 0) for k in robots]
    assert decode(bus.puts[-1][1]).t == 0


# --- an agent behind or ahead of its neighbours (real-time mode) -----------------------


def _arrival(channel: str, robot: int, msg: object) -> Incoming:
    key = robot_world_key("test", robot, SENSE) if channel == SENSE else \
        agent_key("test", robot, channel)
    return Incoming(channel, parse_key(key), encode(msg))  # type: ignore[arg-type]


def _agent_shell() -> tuple[process.AgentProcess, _PutLog]:
    bus = _PutLog("test")
    shell = process.AgentProcess(bus, agent_config(robot=1, iterations=3),  # type: ignore[arg-type]
                                 deadline_s=10.0)
    return shell, bus


def _reports(bus: _PutLog) -> list[tuple[int, int]]:
    """(timestep, iterations) of the reports the agent published."""
    key = agent_key("test", 1, REPORT)
    return [(r.t, r.iterations) for r in (decode(p) for k, p in bus.puts if k == key)]


def test_an_agent_does_not_wait_for_a_neighbour_that_has_reported_the_timestep() -> None:
    """Its report came after every message it sent of the timestep: none is to come."""
    shell, bus = _agent_shell()
    shell._on_incoming(_arrival(SENSE, 1, sensor_data(robot=1, t=5, nbrs=(2,))))
    shell._release_senses()
    assert shell.agent.waiting_for == [2]
    shell._on_incoming(_arrival(REPORT, 2, report_msg(sender=2, t=4)))
    assert shell.agent.waiting_for == [2] and _reports(bus) == []
    shell._on_incoming(_arrival(REPORT, 2, report_msg(sender=2, t=5)))  # done without us
    assert _reports(bus) == [(5, 3)] and shell.agent.phase is Phase.IDLE


def test_an_agent_behind_the_world_cuts_its_consensus_short() -> None:
    shell, bus = _agent_shell()
    shell._on_presence(Presence(AGENT, 2, True))
    shell._on_incoming(_arrival(SENSE, 1, sensor_data(robot=1, t=0, nbrs=(2,))))
    shell._release_senses()
    shell._on_incoming(_arrival(SENSE, 1, sensor_data(robot=1, t=1, nbrs=(2,))))
    shell._release_senses()  # held: robot 2 has not reported timestep 0
    assert shell.agent.timestep == 0 and shell.agent.iteration == 1
    state = consensus_msg(random_particles(25, 3), sender=2, t=0, iteration=1)
    shell._on_incoming(_arrival(CONSENSUS, 2, state))
    assert _reports(bus) == [(0, 1)]  # one iteration of three
    sent = [decode(p) for k, p in bus.puts if k == agent_key("test", 1, CONSENSUS)]
    assert [(m.KIND, m.t, m.iteration) for m in sent] == [("consensus", 0, 1), ("done", 0, 1)]


# --- a neighbour's report lost on the way ----------------------------------------------


class _QueryLog(_PutLog):
    def __init__(self, run: str) -> None:
        super().__init__(run)
        self.queries: list[tuple[str, str, dict[str, str]]] = []

    def query(self, key: str, channel: str, params: dict[str, str]) -> None:
        self.queries.append((key, channel, params))


def _asking_shell() -> tuple[process.AgentProcess, _QueryLog]:
    """Robot 1 with neighbour 2 in sight, asking again after 0.05 s."""
    bus = _QueryLog("test")
    shell = process.AgentProcess(bus, agent_config(robot=1, iterations=3),  # type: ignore[arg-type]
                                 deadline_s=10.0)
    shell.retry_s = 0.05
    shell._on_presence(Presence(AGENT, 2, True))
    return shell, bus


def _asked_for_reports(bus: _QueryLog) -> list[tuple[str, dict[str, str]]]:
    return [(key, params) for key, channel, params in bus.queries if channel == REPORT]


def _serve_for(shell: process.AgentProcess, seconds: float) -> None:
    until = time.monotonic() + seconds
    while time.monotonic() < until:
        shell._serve_one()


def test_an_agent_asks_again_for_the_report_its_next_sensor_data_waits_for() -> None:
    """Such a loss held the robot's next timestep for the whole deadline (10 s in
    lock-step), and its neighbour, waiting for its messages, with it."""
    shell, bus = _asking_shell()
    shell._on_incoming(_arrival(SENSE, 1, sensor_data(robot=1, t=0, nbrs=(2,))))
    shell._release_senses()
    shell._on_incoming(_arrival(SENSE, 1, sensor_data(robot=1, t=1, nbrs=(2,))))
    state = consensus_msg(random_particles(25, 3), sender=2, t=0, iteration=1)
    shell._on_incoming(_arrival(CONSENSUS, 2, state))
    assert _reports(bus) == [(0, 1)]  # done with timestep 0; 1 waits for robot 2's report
    held = shell.gate.held()
    assert held is not None and held[0] == 1
    started = time.monotonic()
    shell._serve_one()  # it wakes up to ask
    asked = (agent_key("test", 2, REPORT), {"from": "0"})
    assert _asked_for_reports(bus) == [asked]
    assert time.monotonic() - started < 0.15 and time.monotonic() - held[1] >= 0.05
    shell._serve_one()
    assert _asked_for_reports(bus) == [asked, asked]  # and again, 0.05 s later
    assert time.monotonic() - held[1] >= 0.1
    shell._on_incoming(_arrival(REPORT, 2, report_msg(sender=2, t=0)))  # the reply
    shell._release_senses()
    assert shell.agent.timestep == 1 and shell._late_reports() is None


def test_an_agent_whose_world_has_left_asks_again_for_its_neighbours_last_reports() -> None:
    shell, bus = _asking_shell()
    shell._on_incoming(_arrival(SENSE, 1, sensor_data(robot=1, t=0, nbrs=(2,))))
    shell._release_senses()
    _serve_for(shell, 0.08)
    assert _asked_for_reports(bus) == []  # the world is still there: nothing is late
    shell._on_presence(Presence(WORLD, 0, False))
    _serve_for(shell, 0.08)
    asked = _asked_for_reports(bus)
    assert asked and all(a == (agent_key("test", 2, REPORT), {"from": "0"}) for a in asked)
    assert not shell._done()
    shell._on_incoming(_arrival(REPORT, 2, report_msg(sender=2, t=0)))
    assert shell._done()
