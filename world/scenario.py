"""Scenario files (DESIGN.md section 7): TOML in, frozen dataclasses out, and back.

Every key is optional but ``robots``; defaults are the paper's. The field defaults of
the dataclasses below are the single source of those defaults, and each field's
metadata says which values it accepts.

A dataset scenario has a ``[dataset]`` table instead of ``[[robots]]``: it replays a
recording (``world.replay``), whose robots and landmarks it takes, and the keys its file
does not give take the dataset kind's defaults (``DATASET_DEFAULTS``), not the paper's.

Any problem raises ``ScenarioError`` whose text is one line naming the file and the
key, e.g.
``my.toml: [motion] wheelbase: expected a number > 0, got -1`` (``robots[0]`` is the
first ``[[robots]]`` table).

Landmarks given as ``[world] landmark_count`` are drawn uniformly in the world from the
scenario seed when the file is read; from then on they are part of the scenario (a
later seed override changes the noise, not the map), and ``dump_scenario`` lists them.
"""

from __future__ import annotations

import difflib
import json
import math
import re
import tomllib
from dataclasses import MISSING, Field, asdict, dataclass, field, fields, replace
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any

import numpy as np

from protocol.messages import (
    ASSOCIATIONS,
    ENCODINGS,
    METHODS,
    MOTION_MODELS,
    PROPOSALS,
    RESAMPLERS,
)

MAX_ROBOT_ID = 1 << 20
MAX_LANDMARKS = 100_000
DEFAULT_LANDMARKS = 100  # drawn from the seed when [world] lists none
DATASET_KINDS = ("mrclam",)
# MRCLAM noise defaults (see DATASET_DEFAULTS)
MRCLAM_SIGMA_V = 0.03  # m/s, per control step
MRCLAM_SIGMA_TURN_DEG = 10.0  # deg/s, per control step
MRCLAM_SIGMA_RANGE = 0.15  # m
MRCLAM_SIGMA_BEARING_DEG = 2.0
# Dataset 6, first 300 s: of the landmarks within 0.9 of the range and 0.45 of the
# field of view from a robot's true pose, 19 % are measured at a timestep (8-32 % by robot)
MRCLAM_DETECT_PROB = 0.2
# Dataset 6's landmarks stand in clusters, 0.18-0.25 m apart (see ConsensusSpec)
MRCLAM_FRAME_MARGIN = 1.0
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


class ScenarioError(ValueError):
    """A scenario that cannot be used; ``str(err)`` is one line naming file and key."""


class _Invalid(Exception):
    """A bad value; the message says what was expected. The caller adds where, plus
    ``suffix`` (e.g. ``[3]``) when the fault is in one element of a list."""

    def __init__(self, message: str = "", suffix: str = "") -> None:
        super().__init__(message)
        self.suffix = suffix


def landmark_rng(seed: int) -> np.random.Generator:
    """The random stream that draws landmarks (spawn key 0; robots use their ids)."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(0,)))


# --- value rules ---------------------------------------------------------------------


def _show(value: Any) -> str:
    """A value as the user wrote it, shortened for an error message."""
    if isinstance(value, dict):
        return "a table"
    try:
        text = _toml_value(value)
    except TypeError:
        text = str(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _is_number(value: Any) -> bool:
    """Ints and finite floats are numbers; bools never are."""
    return (isinstance(value, int | float) and not isinstance(value, bool)
            and math.isfinite(value))


@dataclass(frozen=True)
class _Real:
    """A finite number (an int is accepted), at least ``low`` and at most ``high`` if
    given (exclusive when ``*_open``); ``high`` is only used together with ``low``."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False

    def expected(self) -> str:
        if self.low is None:
            return "a number"
        if self.high is None:
            return f"a number {'>' if self.low_open else '>='} {self.low:g}"
        return (f"a number in {'(' if self.low_open else '['}{self.low:g}, "
                f"{self.high:g}{')' if self.high_open else ']'}")

    def ok(self, x: float) -> bool:
        above = self.low is None or (x > self.low if self.low_open else x >= self.low)
        below = self.high is None or (x < self.high if self.high_open else x <= self.high)
        return above and below

    def __call__(self, value: Any) -> float:
        if not (_is_number(value) and self.ok(value)):
            raise _Invalid(f"expected {self.expected()}, got {_show(value)}")
        return float(value)


@dataclass(frozen=True)
class _Int:
    """An integer (not a bool, not a float) of at least ``low`` and at most ``high``."""

    low: int
    high: int | None = None

    def __call__(self, value: Any) -> int:
        ok = (isinstance(value, int) and not isinstance(value, bool) and value >= self.low
              and (self.high is None or value <= self.high))
        if not ok:
            if self.high is None:
                want = f"an integer >= {self.low}"
            else:
                want = f"an integer in [{self.low}, {self.high}]"
            raise _Invalid(f"expected {want}, got {_show(value)}")
        return value


@dataclass(frozen=True)
class _Choice:
    """One of a few strings."""

    options: tuple[str, ...]

    def __call__(self, value: Any) -> str:
        if not isinstance(value, str) or value not in self.options:
            names = ", ".join(f'"{o}"' for o in self.options)
            raise _Invalid(f"expected one of {names}, got {_show(value)}")
        return value


def _text(value: Any) -> str:
    if not (isinstance(value, str) and value.strip()):
        raise _Invalid(f"expected a non-empty string, got {_show(value)}")
    return value


def _name(value: Any) -> str:
    if not (isinstance(value, str) and _NAME.fullmatch(value)):
        raise _Invalid("expected a name of at most 64 letters, digits, '_', '-' or '.', "
                       f"got {_show(value)}")
    return value


@dataclass(frozen=True)
class _Vector:
    """A list of exactly ``n`` numbers, each accepted by ``element``."""

    n: int
    what: str
    element: _Real = _Real()

    def __call__(self, value: Any) -> tuple[float, ...]:
        try:
            if not isinstance(value, list | tuple) or len(value) != self.n:
                raise _Invalid
            return tuple(self.element(v) for v in value)
        except _Invalid:
            raise _Invalid(f"expected {self.what}, got {_show(value)}") from None


_POINT = _Vector(2, "[x, y] (2 numbers)")


def _points(value: Any) -> tuple[tuple[float, ...], ...]:
    """A list of [x, y] points (checked against the world later)."""
    if not isinstance(value, list | tuple):
        raise _Invalid(f"expected a list of [x, y] points, got {_show(value)}")
    out = []
    for i, p in enumerate(value):
        try:
            out.append(_POINT(p))
        except _Invalid as err:
            raise _Invalid(str(err), f"[{i}]") from None
    return tuple(out)


def _link(value: Any) -> tuple[int, ...]:
    """One or two robot ids (checked against the robots later)."""
    if not (isinstance(value, list | tuple) and len(value) in (1, 2)
            and all(isinstance(a, int) and not isinstance(a, bool) for a in value)):
        raise _Invalid(f"expected [a, b] or [a] (robot ids), got {_show(value)}")
    return tuple(value)


def _rule(default: Any, check: Any) -> Any:
    """A dataclass field with a default and the rule its file value must pass."""
    return field(default=default, metadata={"check": check})


def _required(check: Any) -> Any:
    return field(metadata={"check": check})


# --- the sections -----------------------------------------------------------------------


@dataclass(frozen=True)
class WorldSpec:
    """The area ``[0, W] x [0, H]`` and its point landmarks, shape (L, 2) as tuples."""

    size: tuple[float, float] = _rule(
        (100.0, 100.0), _Vector(2, "[width, height] (2 numbers > 0)", _Real(0, low_open=True)))
    landmarks: tuple[tuple[float, float], ...] = _rule((), _points)


@dataclass(frozen=True)
class MotionSpec:
    """Robot motion and its waypoint controller; angles in degrees.

    ``bicycle`` (eq. 37, the simulation): controls (v, steering angle), noise ``sigma_v``
    and ``sigma_steer_deg``. ``unicycle`` (recorded data): controls (v, angular velocity),
    noise ``sigma_v`` and ``sigma_turn_deg`` (deg/s). The noise sigmas are what each
    agent's filter adds to every control step."""

    model: str = _rule("bicycle", _Choice(MOTION_MODELS))
    wheelbase: float = _rule(4.0, _Real(0, low_open=True))
    dt: float = _rule(0.025, _Real(0, low_open=True))
    speed: float = _rule(3.0, _Real(0, low_open=True))
    max_steer_deg: float = _rule(30.0, _Real(0, 90, low_open=True, high_open=True))
    steer_rate_deg: float = _rule(20.0, _Real(0, low_open=True))  # per second
    sigma_v: float = _rule(1.0, _Real(0))
    sigma_steer_deg: float = _rule(10.0, _Real(0))  # bicycle: steering angle noise
    sigma_turn_deg: float = _rule(10.0, _Real(0))  # unicycle: angular velocity noise, per s


@dataclass(frozen=True)
class SensorSpec:
    """Range-bearing landmark sensor (eq. 38); one observation every ``period`` s."""

    max_range: float = _rule(30.0, _Real(0, low_open=True))
    period: float = _rule(0.2, _Real(0, low_open=True))
    fov_deg: float = _rule(360.0, _Real(0, 360, low_open=True))
    sigma_range: float = _rule(1.0, _Real(0))
    sigma_bearing_deg: float = _rule(10.0, _Real(0))
    # chance that a landmark in range and view is measured at a timestep
    detect_prob: float = _rule(1.0, _Real(0, 1, low_open=True))


@dataclass(frozen=True)
class DetectSpec:
    """Robot-to-robot detection: range, bearing and relative heading of another robot."""

    max_range: float = _rule(30.0, _Real(0, low_open=True))
    fov_deg: float = _rule(180.0, _Real(0, 360, low_open=True))
    sigma_range: float = _rule(0.5, _Real(0))
    sigma_bearing_deg: float = _rule(2.0, _Real(0))
    sigma_heading_deg: float = _rule(5.0, _Real(0))


@dataclass(frozen=True)
class RadioSpec:
    """Radio links: strength ``max(0, 1 - d / range)``."""

    range: float = _rule(30.0, _Real(0, low_open=True))


@dataclass(frozen=True)
class FilterSpec:
    """Each agent's particle filter; gates are chi-square values with 2 dof."""

    particles: int = _rule(25, _Int(1, 100_000))
    resample_ess: float = _rule(0.5, _Real(0, 1))
    resampler: str = _rule("systematic", _Choice(RESAMPLERS))
    gate_known: float = _rule(9.21, _Real(0, low_open=True))
    gate_new: float = _rule(13.82, _Real(0, low_open=True))
    proposal: str = _rule("fastslam1", _Choice(PROPOSALS))


@dataclass(frozen=True)
class EvaluationSpec:
    """Evaluation: estimated landmarks match true ones within ``match_gate`` metres."""

    match_gate: float = _rule(5.0, _Real(0, low_open=True))


@dataclass(frozen=True)
class ConsensusSpec:
    """The multi-robot method; ``map_gate`` is the chi-square gate between robots."""

    method: str = _rule("posterior", _Choice(METHODS))
    iterations: int = _rule(20, _Int(1, 1000))
    tolerance: float = _rule(1e-3, _Real(0))
    map_gate: float = _rule(9.21, _Real(0, low_open=True))
    encoding: str = _rule("full", _Choice(ENCODINGS))
    # unknown association, adopting a neighbour's frame: the d2 margin by which a pair of
    # landmarks must beat every other pair of either to help fix the transform (0: the
    # pairs of the one-to-one assignment, ambiguous or not)
    frame_margin: float = _rule(0.0, _Real(0))


@dataclass(frozen=True)
class RobotSpec:
    """One robot: its true start ``(x, y, heading rad)`` and its route.

    One loop visits ``waypoints`` in order and returns to the start; after ``loops``
    loops (0: never moves) the robot stops and stays, still sensing."""

    id: int = _required(_Int(1, MAX_ROBOT_ID))
    start: tuple[float, float, float] = _required(
        _Vector(3, "[x, y, heading] (3 numbers)"))
    waypoints: tuple[tuple[float, float], ...] = _rule((), _points)
    loops: int = _rule(1, _Int(0))


@dataclass(frozen=True)
class DropSpec:
    """A scheduled link cut over ``[start, end)`` s of simulated time; ``link`` is two
    robot ids (one link) or one (that robot loses all its links)."""

    link: tuple[int, ...] = _required(_link)
    start: float = _required(_Real(0))
    end: float = _required(_Real(0))


@dataclass(frozen=True)
class DatasetSpec:
    """A recorded dataset replayed instead of a simulation (``world.replay``).

    ``path`` is its folder (in a scenario file, relative to the file's folder). Links:
    ``radio_range`` 0 links every two robots at strength 1, else the strength is
    ``max(0, 1 - d / radio_range)`` from the true distance d. ``duration`` 0 replays the
    whole recording, else its first ``duration`` seconds. The timestep is
    ``[sensor] period``; the robots and landmarks are the dataset's."""

    path: str = _required(_text)
    kind: str = _rule("mrclam", _Choice(DATASET_KINDS))
    radio_range: float = _rule(0.0, _Real(0))
    duration: float = _rule(0.0, _Real(0))


DATASET_DEFAULTS: dict[str, dict[str, Any]] = {
    "mrclam": {
        # the whole recording (900 s is 4500 timesteps of 0.2 s)
        "steps": 1_000_000,
        # iRobot Create, commands at ~67 Hz. Over 0.2 s the commanded motion differs
        # from the true one by ~3 mm forward and ~1.2 deg in heading (std; the true
        # turns lag the commands); dead reckoning from the true start ends 1-4 rad off
        # in heading (3-5 % of the turning) and 1.7-4.3 m RMS off in position after
        # the 884 s of Dataset 6. Per control step (~0.015 s)
        # these sigmas add ~1.6 mm and ~0.5 deg per 0.2 s: about half the spread, which
        # did best with 25 particles on Dataset 6 (known association, `single`: twice
        # the sigmas gave a ~10 % larger mean ATE over 4 seeds, 40 deg/s twice the ATE)
        "motion": {"model": "unicycle", "sigma_v": MRCLAM_SIGMA_V,
                   "sigma_turn_deg": MRCLAM_SIGMA_TURN_DEG},
        # Dataset 6 measured against the ground truth: robust spread (1.48 MAD) 0.13 m
        # in range, 0.5 deg in bearing (0.1 m and 0.4 deg for robots), heavy tails
        # (95 % within 0.4 m and 1.8 deg), plus the motion between a measurement and
        # its timestep (up to P/2); ranges 0.9-8.6 m, bearings within +-0.59 rad
        "sensor": {"max_range": 10.0, "fov_deg": 70.0, "period": 0.2,
                   "sigma_range": MRCLAM_SIGMA_RANGE,
                   "sigma_bearing_deg": MRCLAM_SIGMA_BEARING_DEG,
                   "detect_prob": MRCLAM_DETECT_PROB},
        "detect": {"max_range": 10.0, "fov_deg": 70.0, "sigma_range": MRCLAM_SIGMA_RANGE,
                   "sigma_bearing_deg": MRCLAM_SIGMA_BEARING_DEG},
        # landmarks stand 0.15-0.3 m apart in places
        "evaluation": {"match_gate": 1.0},
        # so a neighbour's frame is fixed only with landmark pairs nothing else matches
        "consensus": {"frame_margin": MRCLAM_FRAME_MARGIN},
    },
}
"""Defaults of a dataset scenario, by kind: what its file does not give."""


_SECTIONS: dict[str, type] = {
    "world": WorldSpec, "motion": MotionSpec, "sensor": SensorSpec, "detect": DetectSpec,
    "radio": RadioSpec, "filter": FilterSpec, "evaluation": EvaluationSpec,
    "consensus": ConsensusSpec,
}


@dataclass(frozen=True)
class Scenario:
    """A fully resolved scenario: every default filled in, landmarks explicit."""

    name: str = _required(_name)
    seed: int = _rule(1, _Int(0, (1 << 63) - 1))
    steps: int = _rule(600, _Int(1))
    association: str = _rule("unknown", _Choice(ASSOCIATIONS))
    world: WorldSpec = field(default_factory=WorldSpec)
    motion: MotionSpec = field(default_factory=MotionSpec)
    sensor: SensorSpec = field(default_factory=SensorSpec)
    detect: DetectSpec = field(default_factory=DetectSpec)
    radio: RadioSpec = field(default_factory=RadioSpec)
    filter: FilterSpec = field(default_factory=FilterSpec)
    evaluation: EvaluationSpec = field(default_factory=EvaluationSpec)
    consensus: ConsensusSpec = field(default_factory=ConsensusSpec)
    robots: tuple[RobotSpec, ...] = ()
    drops: tuple[DropSpec, ...] = ()
    dataset: DatasetSpec | None = None  # a replay; then robots and landmarks are empty

    def with_overrides(self, *, method: str | None = None, iterations: int | None = None,
                       particles: int | None = None, steps: int | None = None,
                       seed: int | None = None, association: str | None = None,
                       duration: float | None = None) -> Scenario:
        """A copy with the given values replaced, validated like a file. ``duration``
        (seconds, 0: all) is that of a dataset scenario's replay."""
        origin = f"{self.name} (overrides)"
        data = asdict(self)
        if data["dataset"] is None:
            if duration is not None:
                raise _fail(origin, "[dataset] duration", "only a dataset scenario has one")
            del data["dataset"]
        for section, key, value in (("consensus", "method", method),
                                    ("consensus", "iterations", iterations),
                                    ("filter", "particles", particles), (None, "steps", steps),
                                    (None, "seed", seed), (None, "association", association),
                                    ("dataset", "duration", duration)):
            if value is not None:
                (data if section is None else data[section])[key] = value
        return _build(data, origin)


# --- reading --------------------------------------------------------------------------------


def _fail(origin: str, where: str, message: str) -> ScenarioError:
    return ScenarioError(f"{origin}: {where}: {message}")


def _unknown(origin: str, table: dict[str, Any], known: list[str], prefix: str) -> None:
    """Raise for the first key of ``table`` that is not in ``known``."""
    for key, value in table.items():
        if key not in known:
            close = difflib.get_close_matches(key, known, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            if isinstance(value, dict) and not prefix:
                raise _fail(origin, f"[{key}]", f"unknown table{hint}")
            raise _fail(origin, f"{prefix}{key}", f"unknown key{hint}")


def _fields(cls: type, table: Any, origin: str, where: str, prefix: str,
            skip: tuple[str, ...] = (), extra: tuple[str, ...] = ()) -> dict[str, Any]:
    """Check ``table`` against the field rules of ``cls``; return its cleaned values,
    defaults filled in. ``skip`` fields are the caller's to check; ``extra`` keys are
    allowed although not fields."""
    if not isinstance(table, dict):
        raise _fail(origin, where, f"expected a table, got {_show(table)}")
    cls_fields: list[Field[Any]] = list(fields(cls))
    _unknown(origin, table, [f.name for f in cls_fields] + list(extra), prefix)
    out: dict[str, Any] = {}
    for f in cls_fields:
        if f.name in skip:
            continue
        if f.name in table:
            try:
                out[f.name] = f.metadata["check"](table[f.name])
            except _Invalid as err:
                raise _fail(origin, prefix + f.name + err.suffix, str(err)) from None
        elif f.default is not MISSING:
            out[f.name] = f.default
        else:
            raise _fail(origin, prefix + f.name, "missing")
    return out


def _inside(size: tuple[float, float], p: tuple[float, ...]) -> bool:
    return 0.0 <= p[0] <= size[0] and 0.0 <= p[1] <= size[1]


def _outside(size: tuple[float, float], p: tuple[float, ...]) -> str:
    return (f"({p[0]:g}, {p[1]:g}) is outside the world [0, {size[0]:g}] x "
            f"[0, {size[1]:g}]")


def _check_points(points: tuple[tuple[float, ...], ...], size: tuple[float, float],
                  origin: str, where: str) -> None:
    for i, p in enumerate(points):
        if not _inside(size, p):
            raise _fail(origin, f"{where}[{i}]", _outside(size, p))


def _world(table: Any, seed: int, origin: str, replay: bool) -> WorldSpec:
    """``[world]``: size, and landmarks listed or drawn (``landmark_count``) from seed;
    none in a ``replay`` (the dataset has them)."""
    values = _fields(WorldSpec, table, origin, "[world]", "[world] ",
                     extra=("landmark_count",))
    size = values["size"]
    if replay:
        for key in ("landmarks", "landmark_count"):
            if table.get(key):
                raise _fail(origin, f"[world] {key}", "a dataset scenario takes its "
                            "landmarks from the dataset")
        return WorldSpec(size=size)
    if "landmarks" in table:
        if "landmark_count" in table:
            raise _fail(origin, "[world] landmark_count",
                        "give landmarks or landmark_count, not both")
        _check_points(values["landmarks"], size, origin, "[world] landmarks")
        return WorldSpec(size=size, landmarks=values["landmarks"])
    try:
        count = _Int(0, MAX_LANDMARKS)(table.get("landmark_count", DEFAULT_LANDMARKS))
    except _Invalid as err:
        raise _fail(origin, "[world] landmark_count", str(err)) from None
    drawn = landmark_rng(seed).uniform((0.0, 0.0), size, size=(count, 2))
    return WorldSpec(size=size, landmarks=tuple((float(x), float(y)) for x, y in drawn))


def _array_of_tables(value: Any, origin: str, key: str) -> list[Any]:
    if not isinstance(value, list | tuple) or not all(isinstance(v, dict) for v in value):
        raise _fail(origin, key, f"expected an array of tables ([[{key}]]), got {_show(value)}")
    return list(value)


def _robots(value: Any, size: tuple[float, float], origin: str) -> tuple[RobotSpec, ...]:
    tables = _array_of_tables(value, origin, "robots")
    if not tables:
        raise _fail(origin, "robots", "expected at least one [[robots]] table")
    robots: list[RobotSpec] = []
    for i, table in enumerate(tables):
        where = f"robots[{i}]"
        robot = RobotSpec(**_fields(RobotSpec, table, origin, where, f"{where}."))
        if any(r.id == robot.id for r in robots):
            raise _fail(origin, f"{where}.id", f"{robot.id} is used twice")
        if not _inside(size, robot.start):
            raise _fail(origin, f"{where}.start", _outside(size, robot.start))
        _check_points(robot.waypoints, size, origin, f"{where}.waypoints")
        robots.append(robot)
    return tuple(robots)


def _drops(value: Any, ids: list[int] | None, origin: str) -> tuple[DropSpec, ...]:
    """The ``[[drops]]``; their robots must be in ``ids`` unless that is None (a
    dataset's robots, checked when it is read)."""
    drops = []
    for i, table in enumerate(_array_of_tables(value, origin, "drops")):
        where = f"drops[{i}]"
        drop = DropSpec(**_fields(DropSpec, table, origin, where, f"{where}."))
        for a in drop.link:
            if ids is not None and a not in ids:
                known = ", ".join(map(str, ids))
                raise _fail(origin, f"{where}.link", f"robot {a} is not in robots ({known})")
        if len(drop.link) == 2 and drop.link[0] == drop.link[1]:
            raise _fail(origin, f"{where}.link", f"{_show(drop.link)} names one robot twice")
        if drop.end <= drop.start:
            raise _fail(origin, f"{where}.end", f"expected a number > start "
                        f"({drop.start:g}), got {_show(table['end'])}")
        drops.append(drop)
    return tuple(drops)


def _with_defaults(data: dict[str, Any], defaults: dict[str, Any]) -> dict[str, Any]:
    """``data`` with the keys it lacks taken from ``defaults`` (tables key by key)."""
    out = dict(data)
    for key, value in defaults.items():
        if isinstance(value, dict) and isinstance(out.get(key, {}), dict):
            out[key] = {**value, **out.get(key, {})}
        else:
            out.setdefault(key, value)
    return out


def _dataset(data: dict[str, Any], origin: str) -> tuple[DatasetSpec, dict[str, Any]]:
    """A dataset scenario's ``[dataset]``, and the document with the dataset's defaults
    (``DATASET_DEFAULTS``) filled in."""
    dataset = DatasetSpec(**_fields(DatasetSpec, data["dataset"], origin, "[dataset]",
                                    "[dataset] "))
    data = _with_defaults(data, DATASET_DEFAULTS[dataset.kind])
    if data.get("robots"):
        raise _fail(origin, "robots", "a dataset scenario takes its robots from the dataset")
    return dataset, data


def _build(data: dict[str, Any], origin: str) -> Scenario:
    """Validate a parsed TOML document (plain dicts and lists) into a Scenario."""
    dataset = None
    if "dataset" in data:
        dataset, data = _dataset(data, origin)
    top = _fields(Scenario, {"name": _default_name(origin), **data}, origin, "", "",
                  skip=(*_SECTIONS, "robots", "drops", "dataset"))
    world = _world(data.get("world", {}), top["seed"], origin, dataset is not None)
    sections: dict[str, Any] = {"world": world}
    for key, cls in _SECTIONS.items():
        if key != "world":
            sections[key] = cls(**_fields(cls, data.get(key, {}), origin, f"[{key}]",
                                          f"[{key}] "))
    if sections["filter"].gate_new < sections["filter"].gate_known:
        raise _fail(origin, "[filter] gate_new", "expected a number >= gate_known "
                    f"({sections['filter'].gate_known:g}), got {sections['filter'].gate_new:g}")
    if dataset is not None:
        if sections["motion"].model != "unicycle":
            raise _fail(origin, "[motion] model", "a dataset replays unicycle odometry "
                        f'(v, angular velocity), got "{sections["motion"].model}"')
        drops = _drops(data.get("drops", []), None, origin)
        return Scenario(**top, **sections, drops=drops, dataset=dataset)
    ratio = sections["sensor"].period / sections["motion"].dt
    if abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) < 1:
        raise _fail(origin, "[sensor] period", f"{sections['sensor'].period:g} is not a "
                    f"whole multiple of [motion] dt = {sections['motion'].dt:g}")
    if "robots" not in data:
        raise _fail(origin, "robots", "missing (a scenario needs at least one [[robots]])")
    robots = _robots(data["robots"], world.size, origin)
    drops = _drops(data.get("drops", []), [r.id for r in robots], origin)
    return Scenario(**top, **sections, robots=robots, drops=drops)


def _default_name(origin: str) -> str:
    stem = Path(origin).stem
    return stem if _NAME.fullmatch(stem) else "scenario"


def scenario_from_dict(data: dict[str, Any], origin: str) -> Scenario:
    """A scenario from a document of plain dicts and lists, as ``tomllib`` reads one,
    validated like a file; ``origin`` starts every error."""
    return _build(data, origin)


def parse_scenario(text: str, origin: str) -> Scenario:
    """Read a scenario from TOML ``text``; ``origin`` (a file name) starts every error.

    The name defaults to the stem of ``origin``."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        reason = " ".join(str(err).split())
        raise ScenarioError(f"{origin}: not valid TOML: {reason}") from None
    return _build(data, origin)


def _shipped_dir() -> Traversable:
    return resources.files("world").joinpath("scenarios")


def shipped_scenarios() -> list[str]:
    """Names of the scenarios shipped in ``world/scenarios``."""
    return sorted(p.name.removesuffix(".toml") for p in _shipped_dir().iterdir()
                  if p.name.endswith(".toml"))


def _relative_to(s: Scenario, folder: Path) -> Scenario:
    """``s`` with a relative dataset path taken relative to ``folder``."""
    if s.dataset is None or Path(s.dataset.path).is_absolute():
        return s
    return replace(s, dataset=replace(s.dataset, path=str(folder / s.dataset.path)))


def load_scenario(source: str | Path) -> Scenario:
    """Load a scenario file, or a shipped scenario by name (e.g. ``"paper"``).

    A relative ``[dataset] path`` in a file is relative to the file's folder."""
    path = Path(source)
    if path.is_file():
        origin = str(source)
        try:
            text = path.read_bytes().decode("utf-8")
        except OSError as err:
            raise ScenarioError(f"{origin}: cannot read: {err.strerror}") from None
        except UnicodeDecodeError:
            raise ScenarioError(f"{origin}: not valid TOML: not UTF-8 text") from None
        return _relative_to(parse_scenario(text, origin), path.parent)
    names = shipped_scenarios()
    if str(source) in names:
        shipped = _shipped_dir().joinpath(f"{source}.toml")
        return parse_scenario(shipped.read_text(encoding="utf-8"), f"{source}.toml")
    if path.is_dir():
        raise ScenarioError(f"{source}: is a directory, not a scenario file")
    raise ScenarioError(f"no scenario file or shipped scenario named {str(source)!r} "
                        f"(shipped: {', '.join(names)})")


# --- writing -------------------------------------------------------------------------------


def _toml_value(value: Any) -> str:
    """One TOML value: a string, bool, int, float or (nested) array."""
    if isinstance(value, str):
        # a JSON string is a TOML basic string for every string a Scenario can hold
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)  # shortest exact form; inf and nan are TOML's spellings too
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {type(value).__name__}")


def _toml_table(table: dict[str, Any]) -> list[str]:
    lines = []
    for key, value in table.items():
        if key == "landmarks" and value:  # one point per line
            lines += ["landmarks = [", *(f"    {_toml_value(p)}," for p in value), "]"]
        else:
            lines.append(f"{key} = {_toml_value(value)}")
    return lines


def dump_scenario(s: Scenario) -> str:
    """The scenario as a TOML file with every default filled in and the landmarks listed;
    ``parse_scenario`` reads it back to an equal Scenario."""
    data = asdict(s)
    lines = [f"# Scenario {s.name!r}, resolved: every default filled in.", ""]
    lines += _toml_table({k: data[k] for k in ("name", "seed", "steps", "association")})
    for key in _SECTIONS:
        lines += ["", f"[{key}]", *_toml_table(data[key])]
    if data["dataset"] is not None:
        lines += ["", "[dataset]", *_toml_table(data["dataset"])]
    for key in ("robots", "drops"):
        for table in data[key]:
            lines += ["", f"[[{key}]]", *_toml_table(table)]
    return "\n".join(lines) + "\n"
