"""Zenoh key expressions of a run, and the parser that reads a sender id back from a key.

Every key lives under ``cslam/<run>/``::

    world/<k>/sense        robot k's data of one timestep (SensorData), for agent k only
    world/<k>/config       queryable: robot k's AgentConfig
    world/info             queryable: the run as resolved (WorldInfo), for the recorder
    world/truth            ground truth of one timestep (GroundTruth), for the recorder
    world/stats            the world's traffic, when it leaves
    world/events           drops and restores of links, and messages the world rejected
    agent/<k>/consensus    robot k's consensus messages; also a queryable of its recent ones
    agent/<k>/report       robot k's per-timestep Report
    agent/<k>/stats        robot k's traffic and rejections, when it leaves
    recorder/metrics       the recorder's evaluation of each metrics row (Metrics)
    recorder/events        every event the recorder writes to events.jsonl (RunEvent)
    control/<id>/link      queryable of the world: link drops and restores (Control) sent
                           by process ``id``
    alive/<role>/<id>      liveliness token of each process (world/0, agent/<k>, recorder/0)

A run id is one key chunk: letters, digits, ``_``, ``.`` and ``-``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from protocol.messages import ROLES

ROOT = "cslam"
WORLD, AGENT, RECORDER = ROLES
CONTROL = "control"
SENSE, CONFIG, CONSENSUS, REPORT, STATS = "sense", "config", "consensus", "report", "stats"
INFO, TRUTH, EVENTS, METRICS, LINK = "info", "truth", "events", "metrics", "link"
_RUN = re.compile(r"[A-Za-z0-9_.-]{1,64}")


def check_run(run: str) -> str:
    """Return ``run`` if it can be a run id, else raise ``ValueError`` saying why."""
    if not _RUN.fullmatch(run):
        raise ValueError(f"run id {run!r}: use 1 to 64 letters, digits, '_', '.' or '-'")
    return run


def world_key(run: str, channel: str) -> str:
    """A key of the world itself: ``info``, ``truth``, ``stats`` or ``events``."""
    return f"{ROOT}/{run}/{WORLD}/{channel}"


def recorder_key(run: str, channel: str) -> str:
    """A key of the recorder: ``metrics`` or ``events``."""
    return f"{ROOT}/{run}/{RECORDER}/{channel}"


def control_key(run: str, sender: int | str) -> str:
    """The key on which process ``sender`` (``*`` for any) asks the world to drop or
    restore links."""
    return f"{ROOT}/{run}/{CONTROL}/{sender}/{LINK}"


def robot_world_key(run: str, robot: int | str, channel: str) -> str:
    """The world's key for one robot (``*`` for all): ``sense`` or ``config``."""
    return f"{ROOT}/{run}/{WORLD}/{robot}/{channel}"


def agent_key(run: str, robot: int | str, channel: str) -> str:
    """Robot ``robot``'s key (``*`` for all): ``consensus``, ``report`` or ``stats``."""
    return f"{ROOT}/{run}/{AGENT}/{robot}/{channel}"


def alive_key(run: str, role: str, ident: int | str) -> str:
    """The liveliness token of a process (``*`` for every one of a role)."""
    return f"{ROOT}/{run}/alive/{role}/{ident}"


@dataclass(frozen=True, slots=True)
class Key:
    """A parsed key: ``robot`` is the sender id in it: a robot's, a control process's,
    0 for keys of the world or the recorder itself."""

    run: str
    area: str  # world, agent, recorder, control or alive
    robot: int
    channel: str  # the last chunk (for alive keys: the role)


def parse_key(key: str) -> Key:
    """Split a key of any run into its parts; raise ``ValueError`` if it is none of ours.

    ``cslam/r/agent/3/report`` -> Key("r", "agent", 3, "report");
    ``cslam/r/world/truth`` -> Key("r", "world", 0, "truth");
    ``cslam/r/alive/agent/3`` -> Key("r", "alive", 3, "agent");
    ``cslam/r/control/812/link`` -> Key("r", "control", 812, "link").
    """
    parts = str(key).split("/")
    if len(parts) < 4 or parts[0] != ROOT or not _RUN.fullmatch(parts[1]):
        raise ValueError(f"not a cslam key: {key!r}")
    run, area = parts[1], parts[2]
    if area in (WORLD, RECORDER) and len(parts) == 4:
        return Key(run, area, 0, parts[3])
    if area == "alive" and len(parts) == 5 and parts[3] in ROLES:
        return Key(run, area, _robot(parts[4], key), parts[3])
    if area in (WORLD, AGENT, CONTROL) and len(parts) == 5:
        return Key(run, area, _robot(parts[3], key), parts[4])
    raise ValueError(f"not a cslam key: {key!r}")


def _robot(text: str, key: str) -> int:
    if not text.isdigit() or len(text) > 9:
        raise ValueError(f"no robot id in key {key!r}")
    return int(text)
