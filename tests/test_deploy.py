"""The container deployment, checked without a Docker engine: docker-compose.yml parses,
every cslam service runs a valid `cslam` command, and the endpoints, run ids, config
files, users and the router's policy agree with one another."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path
from typing import Any

import pytest
import yaml
import zenoh

from cslam.cli import build_parser
from cslam.launcher import plan
from protocol.session import PASSWORD_ENV, USER_ENV, ZENOH_RUNTIME, ZENOH_RUNTIME_ENV

ROOT = Path(__file__).parents[1]
ROUTER = "zenoh-router"


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def json_get(config: zenoh.Config, key: str) -> Any:
    return json.loads(config.get_json(key))


def _cslam_services(compose: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {name: s for name, s in compose["services"].items() if name != ROUTER}


def _mounts(service: dict[str, Any]) -> dict[str, Path]:
    """Container path -> host path of the service's bind mounts."""
    found = {}
    for volume in service.get("volumes", []):
        host, container, *_ = volume.split(":")
        if host.startswith("."):
            found[container] = ROOT / host
    return found


def _default(value: str) -> str:
    """A compose value with ``${VAR:-default}`` replaced by its default."""
    return re.sub(r"\$\{[A-Z0-9_]+:-([^}]*)\}", r"\1", value)


def _router_config(compose: dict[str, Any]) -> zenoh.Config:
    router = compose["services"][ROUTER]
    args = router["command"]
    path = _mounts(router)[args[args.index("-c") + 1]]
    return zenoh.Config.from_file(str(path))


def test_the_services_are_a_router_a_world_four_agents_a_recorder_and_a_dashboard(
        compose: dict[str, Any]) -> None:
    services = compose["services"]
    assert services[ROUTER]["image"].startswith("eclipse/zenoh")
    commands = {name: s["command"][0] for name, s in _cslam_services(compose).items()}
    assert sorted(commands.values()) == ["agent"] * 4 + ["dashboard", "record", "world"]
    for name, service in _cslam_services(compose).items():
        assert service["build"] == "." and ROUTER in service["depends_on"], name


def test_the_router_has_the_receive_threads_of_every_cslam_process(
        compose: dict[str, Any]) -> None:
    assert compose["services"][ROUTER]["environment"][ZENOH_RUNTIME_ENV] == ZENOH_RUNTIME


def test_every_command_is_a_valid_cslam_invocation_and_they_agree(
        compose: dict[str, Any]) -> None:
    parser = build_parser()
    router_listen = json_get(_router_config(compose), "listen/endpoints")
    port = router_listen[0].rsplit(":", 1)[1]
    assert f"{port}:{port}" in compose["services"][ROUTER]["ports"]
    runs, ids = set(), []
    for name, service in _cslam_services(compose).items():
        args = parser.parse_args(service["command"])  # exits (fails the test) if invalid
        assert args.connect == [f"tcp/{ROUTER}:{port}"], name
        runs.add(args.run)
        mounts = _mounts(service)
        assert args.zenoh_config is not None and str(args.zenoh_config) in mounts, name
        config = zenoh.Config.from_file(str(mounts[str(args.zenoh_config)]))
        assert json_get(config, "mode") == "client", name  # all through the router
        if args.command == "agent":
            ids.append(args.id)
        if args.command == "record":
            volume = next(v for v in service["volumes"] if not v.startswith("."))
            assert args.out.is_relative_to(volume.split(":")[1])  # on a named volume
            assert volume.split(":")[0] in compose["volumes"]
    assert runs == {"demo"}
    assert sorted(ids) == [1, 2, 3, 4]


def test_each_process_logs_in_as_itself_with_a_user_the_router_knows(
        compose: dict[str, Any]) -> None:
    router = compose["services"][ROUTER]
    config = _router_config(compose)
    dictionary = json_get(config, "transport/auth/usrpwd/dictionary_file")
    known = dict(line.split(":", 1) for line in _mounts(router)[dictionary].read_text().split())
    subjects = {u for s in json_get(config, "access_control/subjects") for u in s["usernames"]}
    expected = {"world": "world", "record": "recorder", "dashboard": "operator"}
    for name, service in _cslam_services(compose).items():
        args = build_parser().parse_args(service["command"])
        user = service["environment"][USER_ENV]
        assert user == (f"robot{args.id}" if args.command == "agent"
                        else expected[args.command]), name
        assert known[user] == _default(service["environment"][PASSWORD_ENV]), name
        assert user in subjects, name


def test_the_dockerfile_installs_the_package_with_cslam_as_entry_point() -> None:
    text = (ROOT / "Dockerfile").read_text()
    assert re.search(r"^RUN pip install \.", text, re.M)
    for package in ("protocol", "world", "agents", "cslam"):
        assert f"COPY {package}/ {package}/" in text
    assert 'ENTRYPOINT ["cslam"]' in text


@pytest.mark.parametrize("command", ["run", "world", "agent --id=1", "record", "dashboard",
                                     "drop 1 2", "restore 1"])
def test_every_command_on_zenoh_takes_a_zenoh_config(command: str) -> None:
    args = build_parser().parse_args([*shlex.split(command), "--zenoh-config=z.json5"])
    assert args.zenoh_config == Path("z.json5")


def test_run_passes_its_zenoh_config_to_every_child(tmp_path: Path) -> None:
    children = plan([1, 2], [], "r", tmp_path, 1.0, Path("z.json5"), progress=False)
    for argv in [children.world, children.recorder, *children.agents.values()]:
        assert "--zenoh-config=z.json5" in argv
