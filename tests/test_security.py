"""The shipped deployment configs (deploy/zenoh/): a router with user/password
authentication and an access-control policy, and the clients that connect to it. The
router is a Python session in router mode, as `zenohd` would be with the same file."""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from cslam.launcher import free_port
from protocol import ConsensusMsg, ProtocolError, encode
from protocol.bus import Bus, Incoming, decode_incoming
from protocol.keys import AGENT, CONSENSUS, agent_key, alive_key
from protocol.session import PASSWORD_ENV, USER_ENV, SessionError, build_config, open_session
from tests.factories import consensus_msg, random_particles
from tests.live_support import write_pair
from tests.runtime_support import Processes, new_run_id, rows

DEPLOY = Path(__file__).parents[1] / "deploy" / "zenoh"
CLIENT = DEPLOY / "client-auth.json5"


def credentials() -> dict[str, str]:
    """user -> password, from the shipped example dictionary."""
    lines = (DEPLOY / "credentials.txt").read_text().split()
    return dict(line.split(":", 1) for line in lines)


@contextlib.contextmanager
def router(acl: bool = True) -> Iterator[str]:
    """The shipped router config on a free port of 127.0.0.1 (its access control off,
    if not ``acl``); yields its endpoint."""
    config = zenoh.Config.from_file(str(DEPLOY / "router-auth.json5"))
    config.insert_json5("access_control/enabled", json.dumps(acl))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    config.insert_json5("transport/auth/usrpwd/dictionary_file",
                        json.dumps(str(DEPLOY / "credentials.txt")))
    session = zenoh.open(config)
    try:
        yield endpoint
    finally:
        session.close()


def as_user(user: str | None, password: str | None = None) -> dict[str, str]:
    """The environment of a process logging in as ``user``."""
    if user is None:
        return {}
    return {USER_ENV: user, PASSWORD_ENV: password or credentials()[user]}


def client(monkeypatch: pytest.MonkeyPatch, endpoint: str, user: str | None,
           password: str | None = None) -> zenoh.Session:
    """A session of the shipped client config, logged in as ``user``."""
    for name in (USER_ENV, PASSWORD_ENV):
        monkeypatch.delenv(name, raising=False)
    for name, value in as_user(user, password).items():
        monkeypatch.setenv(name, value)
    return open_session(build_config([endpoint], [], CLIENT, connect_timeout_s=2.0))


@pytest.mark.parametrize(("user", "password"), [(None, None), ("robot1", "wrong")])
def test_a_session_without_valid_credentials_cannot_join(
        monkeypatch: pytest.MonkeyPatch, user: str | None, password: str | None) -> None:
    with router() as endpoint:
        with pytest.raises(SessionError, match="cannot connect"):
            client(monkeypatch, endpoint, user, password)
        client(monkeypatch, endpoint, "robot1").close()  # with them, it can


def test_a_process_without_credentials_fails_in_one_line() -> None:
    with router() as endpoint, Processes() as procs:
        run = new_run_id()
        proc = procs.start("agent", "--id=1", f"--run={run}", f"--zenoh-config={CLIENT}",
                           f"--connect={endpoint}", "--connect-timeout=2", run=run)
        code, err = procs.finish(proc, timeout_s=30)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("cslam: error: cannot connect"), err


def test_a_robot_cannot_publish_or_claim_liveliness_under_another_robots_keys(
        monkeypatch: pytest.MonkeyPatch) -> None:
    with router() as endpoint:
        world, robot1 = client(monkeypatch, endpoint, "world"), client(monkeypatch, endpoint,
                                                                         "robot1")
        got: list[str] = []
        alive: list[str] = []
        world.declare_subscriber(agent_key("r", "*", CONSENSUS),
                                 lambda s: got.append(str(s.key_expr)))
        world.liveliness().declare_subscriber(alive_key("r", AGENT, "*"),
                                              lambda s: alive.append(str(s.key_expr)))
        time.sleep(0.5)  # the declarations reach the router
        robot1.put(agent_key("r", 2, CONSENSUS), b"as robot 2")
        robot1.liveliness().declare_token(alive_key("r", AGENT, 2))
        robot1.put(agent_key("r", 1, CONSENSUS), b"as itself")
        robot1.liveliness().declare_token(alive_key("r", AGENT, 1))
        deadline = time.monotonic() + 5
        while (not got or not alive) and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)  # anything denied would have come by now
        assert got == [agent_key("r", 1, CONSENSUS)]
        assert set(alive) == {alive_key("r", AGENT, 1)}
        robot1.close()
        world.close()


def test_a_run_goes_through_the_router_with_authentication_and_access_control(
        tmp_path: Path) -> None:
    """Each process logs in as itself; consensus, reports, queries and liveliness all
    pass the policy."""
    run, out = new_run_id(), tmp_path / "out"
    scenario = write_pair(tmp_path / "pair.toml", steps=40)
    common = [f"--run={run}", f"--zenoh-config={CLIENT}", "--log-level=warning"]
    with router() as endpoint, Processes() as procs:
        common.append(f"--connect={endpoint}")
        started = [procs.start("world", f"--scenario={scenario}", "--expect-recorder",
                               *common, run=run, env=as_user("world")),
                   procs.start("record", f"--out={out}", "--quiet", "--no-progress", *common,
                               run=run, env=as_user("recorder"))]
        started += [procs.start("agent", f"--id={k}", *common, run=run,
                                env=as_user(f"robot{k}")) for k in (1, 2)]
        for proc in started:
            code, err = procs.finish(proc, timeout_s=120)
            assert code == 0, err
    table = rows(out)
    assert len(table) == 80
    assert any(r["mode"] == "multi" and r["frame"] == "1" for r in table if r["robot"] == "2")


def test_without_the_policy_a_forged_message_is_dropped_by_the_receivers_sender_check(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Should the router's policy be missing, robot 1's message on robot 2's key reaches
    the receiver, whose check refuses it (as the agent does: test_runtime_agent)."""
    with router(acl=False) as endpoint:
        receiver = Bus(client(monkeypatch, endpoint, "world"), "r")
        robot1 = client(monkeypatch, endpoint, "robot1")
        with receiver:
            receiver.subscribe(agent_key("r", 2, CONSENSUS), CONSENSUS)
            time.sleep(0.5)
            robot1.put(agent_key("r", 2, CONSENSUS),
                       encode(consensus_msg(random_particles(5, 3), sender=1, run="r")))
            ev = receiver.next(5.0)
            assert isinstance(ev, Incoming)
            with pytest.raises(ProtocolError, match=r"sender id 1 does not match its key \(2\)"):
                decode_incoming(ev, ConsensusMsg, "r")
        robot1.close()
