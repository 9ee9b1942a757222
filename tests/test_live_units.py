"""The pure pieces of watching a run and breaking links: the control, event and metrics
messages, their keys, where a run is recorded on this machine, and the dashboard fed
from a bus (played here by a list of events)."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rich.console import Console

from cslam.discovery import current_file, current_run, registered
from cslam.live import Dashboard
from protocol import ProtocolError, decode, encode
from protocol.bus import Incoming, Presence
from protocol.keys import control_key, parse_key, recorder_key
from protocol.messages import Control, Metrics, RunEvent
from protocol.session import SessionError
from tests.runtime_support import ScriptBus
from tests.test_dashboard import report

I32 = np.int32

# --- messages and keys ------------------------------------------------------------------


def control(**overrides: object) -> Control:
    fields: dict[str, object] = dict(run="r", sender=4242, action="drop",
                                     robots=np.array([1, 2], I32), duration=20.0)
    fields.update(overrides)
    return Control(**fields)  # type: ignore[arg-type]


def test_control_messages_name_one_robot_or_two_different_ones() -> None:
    msg = decode(encode(control()), expect=Control)
    assert isinstance(msg, Control)
    assert (msg.action, msg.robots.tolist(), msg.duration) == ("drop", [1, 2], 20.0)
    assert control(robots=np.array([3], I32), duration=0.0).robots.tolist() == [3]
    for robots in ([], [1, 1], [0, 2], [1, 2, 3]):
        with pytest.raises(ProtocolError, match="one robot id or two different ones"):
            control(robots=np.array(robots, I32))
    with pytest.raises(ProtocolError, match="a restore has no duration"):
        control(action="restore")
    with pytest.raises(ProtocolError, match="'action'"):
        control(action="cut")
    with pytest.raises(ProtocolError, match="'duration'"):
        control(duration=-1.0)


@pytest.mark.parametrize(("record", "reason"), [
    ("not json", "not JSON"),
    ('["drop"]', "a JSON object with a 'kind'"),
    ('{"kind": "drop", "time": 1.0, "timestep": 5, "robots": [2, 2]}', "two different"),
    ('{"kind": "restore", "time": 1.0, "timestep": 5}', "one robot id"),
    ('{"kind": "join", "time": "soon", "timestep": 5}', "time 'soon' is not a number"),
    ('{"kind": "join", "time": 1.0, "timestep": 1.5}', "timestep 1.5 is not an integer"),
])
def test_events_are_json_objects_with_a_kind_and_valid_robots(record: str, reason: str) -> None:
    with pytest.raises(ProtocolError, match=reason):
        RunEvent(run="r", sender=0, record=record)


def test_an_event_comes_back_as_it_was_sent() -> None:
    line = '{"time": null, "timestep": null, "kind": "drop", "robots": [3]}'
    msg = decode(encode(RunEvent(run="r", sender=0, record=line)), expect=RunEvent)
    assert isinstance(msg, RunEvent)
    assert msg.event() == {"time": None, "timestep": None, "kind": "drop", "robots": [3]}


def test_metrics_carry_nan_where_an_error_is_not_known_and_nothing_negative() -> None:
    def metrics(map_error: float) -> Metrics:
        return Metrics(run="r", sender=0, timesteps=np.array([4], I32),
                       robots=np.array([2], I32), map_error=np.array([map_error]),
                       pose_error=np.array([0.5]), coverage=np.array([9], I32))

    back = decode(encode(metrics(np.nan)), expect=Metrics)
    assert isinstance(back, Metrics) and np.isnan(back.map_error[0])
    for bad in (-0.1, np.inf):
        with pytest.raises(ProtocolError, match="'map_error'"):
            metrics(bad)


def test_control_and_recorder_keys_parse_back() -> None:
    k = parse_key(control_key("r1", 812))
    assert (k.run, k.area, k.robot, k.channel) == ("r1", "control", 812, "link")
    k = parse_key(recorder_key("r1", "metrics"))
    assert (k.area, k.robot, k.channel) == ("recorder", 0, "metrics")


# --- where a run is recorded ------------------------------------------------------------


@pytest.fixture
def runtime_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    return tmp_path


def test_a_run_is_recorded_while_it_goes_on(runtime_dir: Path) -> None:
    assert current_file() == runtime_dir / "cslam" / "current.json"
    with registered("abc", "tcp/127.0.0.1:7447", Path("/tmp/out")) as path:
        record = current_run()
        assert (record.run, record.endpoint, record.pid) == ("abc", "tcp/127.0.0.1:7447",
                                                             os.getpid())
        assert json.loads(path.read_text())["out"] == "/tmp/out"
    assert not path.exists()
    with pytest.raises(SessionError, match=r"^no run found on this machine \("):
        current_run()


def test_a_run_that_ends_leaves_the_record_of_a_later_run_alone(runtime_dir: Path) -> None:
    first = registered("first", "tcp/127.0.0.1:1", Path("a"))
    second = registered("second", "tcp/127.0.0.1:2", Path("b"))
    first.__enter__()
    second.__enter__()
    first.__exit__(None, None, None)
    assert current_run().run == "second"
    second.__exit__(None, None, None)
    assert not current_file().exists()


def test_a_record_whose_launcher_is_gone_is_stale_and_removed(runtime_dir: Path) -> None:
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    path = current_file()
    path.parent.mkdir()
    path.write_text(json.dumps({"run": "old", "endpoint": "tcp/127.0.0.1:1",
                                "pid": int(gone.stdout), "out": "x", "started": 0.0}))
    with pytest.raises(SessionError, match=r"^the run old recorded in .* is gone \(its "
                       r"launcher, process \d+, has ended\)"):
        current_run()
    assert not path.exists()
    path.write_text("{")
    with pytest.raises(SessionError, match="is not a run record"):
        current_run()


# --- the dashboard fed from a bus -------------------------------------------------------


def incoming(channel: str, key: str, payload: bytes) -> Incoming:
    return Incoming(channel, parse_key(key), payload)


def event(record: dict) -> Incoming:
    return incoming("events", recorder_key("dash", "events"),
                    encode(RunEvent(run="dash", sender=0, record=json.dumps(record))))


def test_plain_output_shows_progress_lines_and_events() -> None:
    bus = ScriptBus("dash", [
        Presence("world", 0, True),
        incoming("report", "cslam/dash/agent/1/report",
                 encode(report(1, 7, "multi", ((2, 1, 0.8),), rejections=("2: bad",)))),
        incoming("metrics", recorder_key("dash", "metrics"), encode(Metrics(
            run="dash", sender=0, timesteps=np.array([7], I32), robots=np.array([1], I32),
            map_error=np.array([0.5]), pose_error=np.array([np.nan]),
            coverage=np.array([12], I32)))),
        event({"time": 1.4, "timestep": 7, "kind": "drop", "robots": [2, 1]}),
        event({"time": 1.4, "timestep": 7, "kind": "rejected", "robot": 1, "peer": 2,
               "reason": "bad"}),  # the report's own: shown once only
        incoming("report", "cslam/dash/agent/2/report", encode(report(1, 7))),  # forged
    ])
    out = io.StringIO()
    with Dashboard(bus, Console(file=out, width=40)) as dashboard:  # type: ignore[arg-type]
        dashboard.watch(0.1)
    assert dashboard.feed.world is True and not dashboard.feed.over
    lines = out.getvalue().splitlines()
    assert lines[:3] == [
        "event t=7 1.4 s      drop: link 1–2 cut",
        "event t=7 1.4 s      robot 1 rejected a message from 2: bad",
        "event                dashboard rejected a message from 2: report: sender id 1 "
        "does not match its key (2)"]
    assert lines[3].startswith("t=7 1.4s | 1: multi map 0.50 pos - cov 12 | sent ")
    assert len(lines) == 4  # nothing wrapped, the state shown once
    assert dashboard.state.is_cut(1, 2) and dashboard.state.rejected == 2
    assert bus.keys == ["cslam/dash/agent/*/report", "cslam/dash/world/truth",
                        "cslam/dash/recorder/metrics", "cslam/dash/recorder/events"]
