"""`cslam sim`: the world and every agent in one process, in lock-step."""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable
from pathlib import Path

from cslam.driver import LocalNetwork
from cslam.recorder import Recorder
from protocol import WorldInfo
from world.radio import Cut, drop_changes
from world.replay import load_world
from world.scenario import Scenario


def simulate(scenario: Scenario, out_dir: Path, *, run_id: str | None = None,
             on_start: Callable[[WorldInfo], None] | None = None,
             on_step: Callable[[int], None] | None = None) -> dict:
    """Run a scenario (simulated, or a dataset replayed) to the end, writing the results
    folder; return the summary.

    Link drops of the scenario are logged in events.jsonl as they begin and end, as
    the world process does. ``on_start`` gets the world's description (its ``steps``
    is the run's length) and ``on_step`` each finished timestep (for progress
    display). If the run is interrupted, every finished timestep is already on disk
    and the summary is still written.
    """
    run = run_id or uuid.uuid4().hex[:8]
    world = load_world(scenario, run)
    network = LocalNetwork([world.agent_config(k) for k in world.robot_ids])
    started = time.perf_counter()
    with Recorder(out_dir) as recorder:
        info = world.info()
        recorder.on_world(info)
        if on_start is not None:
            on_start(info)
        cut: frozenset[Cut] = frozenset()
        try:
            while (ws := world.step()) is not None:
                recorder.on_truth(ws.truth)
                for kind, c in drop_changes(cut, ws.cut):
                    recorder.event(kind, time=ws.time, timestep=ws.t, robots=list(c))
                cut = ws.cut
                for rep in network.step(ws.sensor):
                    recorder.on_report(rep)
                if on_step is not None:
                    on_step(ws.t)
        finally:
            summary = recorder.close(wall_s=time.perf_counter() - started)
    return summary
