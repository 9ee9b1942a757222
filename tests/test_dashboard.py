"""The live dashboard's state and rendering, from hand-made reports, truth and events."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from rich.console import Console

from cslam.dashboard import DashboardState, event_text, plain_line, render, sparkline
from protocol import GroundTruth, Report

I32 = np.int32


def report(sender: int, t: int, mode: str = "single",
           nbrs: tuple[tuple[int, int, float], ...] = (), sent: int = 0, recv: int = 0,
           rejections: tuple[str, ...] = ()) -> Report:
    """A valid report; ``nbrs`` are (id, communication type, signal strength)."""
    return Report(
        run="dash", sender=sender, t=t, time=0.2 * t, mode=mode, frame=sender,
        transform=np.zeros(3), pose=np.array([t * 0.5, 0.0, 0.0]),
        map_means=np.zeros((0, 2)), map_covs=np.zeros((0, 3)),
        map_labels=np.zeros(0, np.int64), nbr_ids=np.array([n[0] for n in nbrs], I32),
        nbr_types=np.array([n[1] for n in nbrs], np.int8),
        nbr_strength=np.array([n[2] for n in nbrs], float), iterations=3 if nbrs else 0,
        compute_ms=12.5, wait_ms=4.0, bytes_sent=sent, bytes_recv=recv,
        msgs_sent=len(nbrs), msgs_recv=len(nbrs), peer_ids=np.zeros(0, I32),
        peer_bytes_sent=np.zeros(0, np.int64), peer_bytes_recv=np.zeros(0, np.int64),
        rejected=len(rejections), rejections=rejections)


def truth(t: int, links: list[list[float]], detects: list[list[bool]]) -> GroundTruth:
    return GroundTruth(run="dash", sender=0, t=t, time=0.2 * t,
                       robot_ids=np.array([1, 2, 3], I32), poses=np.zeros((3, 3)),
                       links=np.array(links, float), detects=np.array(detects, bool),
                       valid=np.ones(3, bool), final=False)


def fed() -> DashboardState:
    """Three robots over six timesteps, one report a second of wall time: 1 and 2 meet
    at t=2 (mutual detection), 3 hears 2 by radio only from t=3, link 1-2 is dropped at
    t=4; robot 2 rejects a message at t=5."""
    state = DashboardState([1, 2, 3], window_s=2.0)
    wall = 0.0
    for t in range(6):
        linked = 2 <= t < 4
        one = ((2, 1, 0.8),) if linked else ()
        two = (((1, 1, 0.8),) if linked else ()) + (((3, 3, 0.3),) if t >= 3 else ())
        three = ((2, 3, 0.3),) if t >= 3 else ()
        bytes_ = 1000 if linked else 0
        for rep in (report(1, t, "multi" if one else "single", one, bytes_, bytes_),
                    report(2, t, "multi" if two else "single", two, bytes_, bytes_,
                           rejections=("3: field 'log_w': not finite",) if t == 5 else ()),
                    report(3, t, "multi" if three else "single", three)):
            state.on_report(rep, wall)
        wall += 1.0
        for k in (1, 2, 3):
            state.on_metrics(k, t, 1.0 + 0.1 * k - 0.05 * t, 0.2 * k + 0.01 * t, 5 * t + k)
        if t == 4:
            state.on_event({"time": 0.8, "timestep": 4, "kind": "drop", "robots": [2, 1]})
    return state


def text_of(state: DashboardState, width: int = 120) -> str:
    console = Console(record=True, width=width)
    console.print(render(state, width=width))
    return console.export_text()


def row(text: str, robot: int) -> str:
    """The robots table's line of ``robot``."""
    lines = [line for line in text.splitlines() if re.match(rf"\s*{robot} (multi|single)", line)]
    assert len(lines) == 1, text
    return lines[0]


def test_render_shows_every_robot_its_neighbours_and_a_drop() -> None:
    text = text_of(fed())
    assert "timestep 5" in text and "rejected 1" in text.splitlines()[0]
    r1, r2, r3 = row(text, 1), row(text, 2), row(text, 3)
    assert re.match(r"\s*1 single\s+5 -", r1)  # the link 1-2 went at t=4
    assert re.match(r"\s*2 multi\s+5 3 0\.30 t3", r2)
    assert re.match(r"\s*3 multi\s+5 2 0\.30 t3", r3)
    # map error, position error, coverage, iterations, compute and wait ms of robot 2 at t=5
    assert re.search(r"0\.95\s+0\.45\s+27\s+3\s+12\.5\s+4\.0", r2)
    assert "t=4 0.8 s" in text and "drop: link 1–2 cut" in text
    assert "robot 2 rejected a message from 3: field 'log_w': not finite" in text
    assert "t1 mutual detection · t2 one-way detection · t3 radio only" in text


def test_neighbours_are_listed_with_strength_and_type_strongest_first() -> None:
    state = DashboardState()
    state.on_report(report(1, 0, "multi", ((3, 3, 0.2), (2, 1, 0.9), (4, 2, 0.5))), 0.0)
    lines = text_of(state).splitlines()
    i = next(i for i, line in enumerate(lines) if re.match(r"\s*1 multi", line))
    cells = [re.search(r"\d \d\.\d\d t\d", line).group(0) for line in lines[i:i + 3]]
    assert cells == ["2 0.90 t1", "4 0.50 t2", "3 0.20 t3"]


def test_byte_rates_use_the_sliding_window_of_wall_time_and_totals_everything() -> None:
    state = fed()
    # robots 1 and 2 exchanged 1000 B each way at walls 2 and 3; the window is (3, 5]
    assert state.rate(1) == (0.0, 0.0)
    assert state.robots[1].bytes_sent == 2000 and state.robots[1].bytes_recv == 2000
    state = DashboardState(window_s=2.0)
    for t, wall in enumerate((0.0, 1.0, 2.0, 3.0)):
        state.on_report(report(1, t, sent=1000, recv=500), wall)
    assert state.rate(1) == (1000.0, 500.0)  # walls 2 and 3 are within (1, 3]
    assert "1.0 kB" in row(text_of(state), 1)
    state.tick(10.0)
    assert state.rate(1) == (0.0, 0.0)
    assert state.robots[1].bytes_sent == 4000


def test_a_repeated_report_is_counted_once() -> None:
    state = DashboardState()
    rep = report(1, 0, sent=700)
    state.on_report(rep, 0.0)
    state.on_report(rep, 0.5)
    assert state.robots[1].bytes_sent == 700
    assert state.rate(1) == (350.0, 0.0)


def test_link_matrix_from_truth_shows_strength_type_and_cut_links() -> None:
    state = fed()
    state.on_truth(truth(5, [[0, 0.8, 0], [0.8, 0, 0.3], [0, 0.3, 0]],
                         [[False, True, False], [True, False, False], [False, False, False]]))
    text = text_of(state)
    assert "links (truth)" in text
    line2 = next(line for line in text.splitlines() if re.match(r"\s*2 +cut +· +0\.30 t3", line))
    assert line2
    state.on_event({"time": 1.0, "timestep": 5, "kind": "restore", "robots": [1, 2]})
    text = text_of(state)
    assert re.search(r"^\s*1\s+·\s+0\.80 t1\s+-", text, re.M)
    assert "restore: 1–2 link back" in text


def test_link_matrix_without_truth_comes_from_the_reports() -> None:
    text = text_of(fed())
    assert "links (reports)" in text
    assert re.search(r"^\s*3\s+-\s+0\.30 t3\s+·", text, re.M)


def test_trend_lines_follow_the_errors() -> None:
    state = DashboardState()
    for t, err in enumerate([1.0, 2.0, 3.0]):
        state.on_metrics(1, t, err, 0.5, t)
    state.on_metrics(1, 2, 1.5, 0.5, 2)  # a timestep evaluated again replaces its value
    state.on_metrics(1, 1, 9.0, 9.0, 1)  # an older one is ignored
    assert list(state.robots[1].map_trend) == [1.0, 2.0, 1.5]
    text = text_of(state)
    assert "map error 1.00–2.00 m" in text
    assert "▁█▅" in text


def test_sparkline_scales_clips_and_leaves_gaps() -> None:
    assert sparkline([0.0, 1.0, math.nan, 2.0, 5.0], 5, 0.0, 2.0) == "▁▅ ██"
    assert sparkline([1.0, 2.0, 3.0], 2, 0.0, 3.0) == "▆█"
    assert sparkline([4.0, 4.0], 4, 4.0, 4.0) == "▅▅"


@pytest.mark.parametrize(("event", "text"), [
    ({"timestep": 3, "time": 0.6, "kind": "join", "robots": [2, 1], "strength": 0.25},
     "t=3 0.6 s      link 1–2 up (0.25)"),
    ({"timestep": 9, "time": 1.8, "kind": "leave", "robots": [1, 2]}, "link 1–2 down"),
    ({"timestep": 9, "time": 1.8, "kind": "drop", "robots": [3]}, "drop: robot 3 isolated"),
    ({"timestep": 9, "time": 1.8, "kind": "restore", "robots": [3]},
     "restore: robot 3 reconnected"),
    ({"timestep": None, "time": None, "kind": "process_join", "role": "agent", "id": 2},
     "agent 2 joined"),
    ({"timestep": 1, "time": 0.2, "kind": "duplicate", "robot": 4}, "duplicate robot=4"),
    ({"timestep": 4, "time": 0.8, "kind": "rejected", "robot": 2, "peer": 3, "reason": "x"},
     "robot 2 rejected a message from 3: x"),
    ({"timestep": 4, "time": 0.8, "kind": "rejected", "role": "world", "robot": 0,
      "peer": 812, "reason": "control: no robot 9"},
     "world rejected a message from 812: control: no robot 9"),
])
def test_event_lines(event: dict, text: str) -> None:
    assert event_text(event).endswith(text)


def test_event_log_keeps_the_last_events() -> None:
    state = DashboardState(log=3)
    for t in range(5):
        state.on_event({"timestep": t, "time": 0.2 * t, "kind": "leave", "robots": [1, 2]})
    assert [e["timestep"] for e in state.events] == [2, 3, 4]


def test_narrow_console_uses_the_compact_table() -> None:
    text = text_of(fed(), width=80)
    assert max(len(line) for line in text.splitlines()) <= 80
    for k in (1, 2, 3):
        row(text, k)
    assert "drop: link 1–2 cut" in text
    assert "2.0k/2.0k" in row(text, 1)  # byte totals sent/received, compact


def test_robots_without_reports_wait() -> None:
    state = DashboardState([1, 2])
    state.on_report(report(1, 0), 0.0)
    text = text_of(state)
    assert re.search(r"^\s*2 waiting", text, re.M)
    assert plain_line(state) == ("t=0 0.0s | 1: single map - pos - cov - | 2: waiting | "
                                 "sent 0 B/s recv 0 B/s")


def test_plain_line_is_one_line_of_progress() -> None:
    line = plain_line(fed())
    assert "\n" not in line
    assert line.startswith("t=5 1.0s | 1: single map 0.85 pos 0.25 cov 26 | 2: multi map 0.95")
    assert line.endswith("sent 0 B/s recv 0 B/s")
