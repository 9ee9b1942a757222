"""Scenario files: defaults, validation messages, landmarks, overrides and round trips."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest

from world.scenario import (
    ConsensusSpec,
    DetectSpec,
    DropSpec,
    EvaluationSpec,
    FilterSpec,
    MotionSpec,
    RadioSpec,
    RobotSpec,
    Scenario,
    ScenarioError,
    SensorSpec,
    dump_scenario,
    load_scenario,
    parse_scenario,
    shipped_scenarios,
)

ROBOT = "\n[[robots]]\nid = 1\nstart = [10.0, 10.0, 0.0]\n"
TWO_ROBOTS = ROBOT + "\n[[robots]]\nid = 2\nstart = [20.0, 20.0, 1.0]\n"


def parse(text: str) -> Scenario:
    return parse_scenario(text, "my.toml")


# --- defaults ------------------------------------------------------------------------


def test_defaults_are_the_papers() -> None:
    s = parse(ROBOT)
    assert (s.name, s.seed, s.steps, s.association) == ("my", 1, 600, "unknown")
    assert s.world.size == (100.0, 100.0)
    assert len(s.world.landmarks) == 100
    assert s.motion == MotionSpec("bicycle", 4.0, 0.025, 3.0, 30.0, 20.0, 1.0, 10.0)
    assert s.sensor == SensorSpec(30.0, 0.2, 360.0, 1.0, 10.0)
    assert s.detect == DetectSpec(30.0, 180.0, 0.5, 2.0, 5.0)
    assert s.radio == RadioSpec(30.0)
    assert s.filter == FilterSpec(25, 0.5, "systematic", 9.21, 13.82)
    assert s.evaluation == EvaluationSpec(5.0)
    assert s.consensus == ConsensusSpec("posterior", 20, 1e-3, 9.21)
    assert s.robots == (RobotSpec(1, (10.0, 10.0, 0.0), (), 1),)
    assert s.drops == ()


def test_ints_are_accepted_as_floats_and_stored_as_floats() -> None:
    s = parse("[motion]\nwheelbase = 3\n[world]\nsize = [50, 60]\n" + ROBOT)
    assert s.motion.wheelbase == 3.0 and isinstance(s.motion.wheelbase, float)
    assert s.world.size == (50.0, 60.0) and all(isinstance(v, float) for v in s.world.size)


def test_name_defaults_to_the_file_stem() -> None:
    assert parse_scenario(ROBOT, "some/dir/corridor.toml").name == "corridor"
    assert parse_scenario('name = "x1"\n' + ROBOT, "a.toml").name == "x1"


def test_drops_are_read() -> None:
    s = parse(TWO_ROBOTS + "[[drops]]\nlink = [1, 2]\nstart = 4\nend = 7.5\n"
              "[[drops]]\nlink = [2]\nstart = 0.0\nend = 1.0\n")
    assert s.drops == (DropSpec((1, 2), 4.0, 7.5), DropSpec((2,), 0.0, 1.0))


# --- landmarks -----------------------------------------------------------------------


def test_listed_landmarks_are_kept() -> None:
    s = parse("[world]\nlandmarks = [[1, 2], [3.5, 4]]\n" + ROBOT)
    assert s.world.landmarks == ((1.0, 2.0), (3.5, 4.0))


def test_drawn_landmarks_lie_in_the_world_and_follow_the_seed() -> None:
    text = "[world]\nsize = [40.0, 10.0]\nlandmark_count = 250\n" + ROBOT
    a, b = parse("seed = 3\n" + text), parse("seed = 3\n" + text)
    c = parse("seed = 4\n" + text)
    assert len(a.world.landmarks) == 250
    assert a.world.landmarks == b.world.landmarks
    assert a.world.landmarks != c.world.landmarks
    assert all(0 <= x <= 40 and 0 <= y <= 10 for x, y in a.world.landmarks)
    # uniform: both halves of the long side get a fair share
    left = sum(x < 20 for x, _ in a.world.landmarks)
    assert 90 < left < 160


def test_zero_landmarks_are_allowed() -> None:
    assert parse("[world]\nlandmark_count = 0\n" + ROBOT).world.landmarks == ()
    assert parse("[world]\nlandmarks = []\n" + ROBOT).world.landmarks == ()


# --- validation ----------------------------------------------------------------------

BAD = [
    # syntax
    ("[motion\n" + ROBOT, "not valid TOML: Expected ']' at the end of a table declaration "
     "(at line 1, column 8)"),
    # unknown keys at every level
    ("colour = 1\n" + ROBOT, "colour: unknown key"),
    ("[motoin]\nwheelbase = 1\n" + ROBOT, "[motoin]: unknown table (did you mean 'motion'?)"),
    ("[motion]\nwheelbse = 1\n" + ROBOT,
     "[motion] wheelbse: unknown key (did you mean 'wheelbase'?)"),
    ("[motion.sub]\nx = 1\n" + ROBOT, "[motion] sub: unknown key"),
    (ROBOT + "speed = 3\n", "robots[0].speed: unknown key"),
    (TWO_ROBOTS + "[[drops]]\nlink = [1, 2]\nstart = 1\nend = 2\nwhy = 1\n",
     "drops[0].why: unknown key"),
    # types
    ("motion = 3\n" + ROBOT, "[motion]: expected a table, got 3"),
    ("[motion]\ndt = true\n" + ROBOT, "[motion] dt: expected a number > 0, got true"),
    ('[motion]\ndt = "fast"\n' + ROBOT, '[motion] dt: expected a number > 0, got "fast"'),
    ("[motion]\ndt = 1979-05-27\n" + ROBOT,
     "[motion] dt: expected a number > 0, got 1979-05-27"),
    ("[filter]\nparticles = 2.5\n" + ROBOT,
     "[filter] particles: expected an integer in [1, 100000], got 2.5"),
    ("seed = 1.0\n" + ROBOT, "seed: expected an integer in [0, 9223372036854775807], got 1.0"),
    (ROBOT.replace("id = 1", "id = true"),
     "robots[0].id: expected an integer in [1, 1048576], got true"),
    ("[world]\nsize = 100\n" + ROBOT,
     "[world] size: expected [width, height] (2 numbers > 0), got 100"),
    ("[world]\nlandmarks = 5\n" + ROBOT,
     "[world] landmarks: expected a list of [x, y] points, got 5"),
    ("[world]\nlandmarks = [[1, 2], [3]]\n" + ROBOT,
     "[world] landmarks[1]: expected [x, y] (2 numbers), got [3]"),
    # ranges
    ("[motion]\nwheelbase = -1\n" + ROBOT, "[motion] wheelbase: expected a number > 0, got -1"),
    ("[motion]\ndt = 0\n" + ROBOT, "[motion] dt: expected a number > 0, got 0"),
    ("[motion]\nspeed = 0\n" + ROBOT, "[motion] speed: expected a number > 0, got 0"),
    ("[motion]\nmax_steer_deg = 90\n" + ROBOT,
     "[motion] max_steer_deg: expected a number in (0, 90), got 90"),
    ("[motion]\nsteer_rate_deg = 0\n" + ROBOT,
     "[motion] steer_rate_deg: expected a number > 0, got 0"),
    ("[motion]\nsigma_v = -0.1\n" + ROBOT, "[motion] sigma_v: expected a number >= 0, got -0.1"),
    ("[motion]\nsigma_v = nan\n" + ROBOT, "[motion] sigma_v: expected a number >= 0, got nan"),
    ("[motion]\nsigma_steer_deg = -1\n" + ROBOT,
     "[motion] sigma_steer_deg: expected a number >= 0, got -1"),
    ("[sensor]\nmax_range = 0\n" + ROBOT, "[sensor] max_range: expected a number > 0, got 0"),
    ("[sensor]\nperiod = -0.2\n" + ROBOT, "[sensor] period: expected a number > 0, got -0.2"),
    ("[sensor]\nfov_deg = 0\n" + ROBOT, "[sensor] fov_deg: expected a number in (0, 360], got 0"),
    ("[sensor]\nfov_deg = 360.5\n" + ROBOT,
     "[sensor] fov_deg: expected a number in (0, 360], got 360.5"),
    ("[sensor]\nsigma_range = -1\n" + ROBOT,
     "[sensor] sigma_range: expected a number >= 0, got -1"),
    ("[sensor]\nsigma_bearing_deg = -1\n" + ROBOT,
     "[sensor] sigma_bearing_deg: expected a number >= 0, got -1"),
    ("[sensor]\ndetect_prob = 0\n" + ROBOT,
     "[sensor] detect_prob: expected a number in (0, 1], got 0"),
    ("[sensor]\ndetect_prob = 1.5\n" + ROBOT,
     "[sensor] detect_prob: expected a number in (0, 1], got 1.5"),
    ("[detect]\nmax_range = -3\n" + ROBOT, "[detect] max_range: expected a number > 0, got -3"),
    ("[detect]\nfov_deg = 400\n" + ROBOT,
     "[detect] fov_deg: expected a number in (0, 360], got 400"),
    ("[detect]\nsigma_range = -1\n" + ROBOT,
     "[detect] sigma_range: expected a number >= 0, got -1"),
    ("[detect]\nsigma_bearing_deg = -1\n" + ROBOT,
     "[detect] sigma_bearing_deg: expected a number >= 0, got -1"),
    ("[detect]\nsigma_heading_deg = -1\n" + ROBOT,
     "[detect] sigma_heading_deg: expected a number >= 0, got -1"),
    ("[radio]\nrange = 0\n" + ROBOT, "[radio] range: expected a number > 0, got 0"),
    ("[radio]\nrange = inf\n" + ROBOT, "[radio] range: expected a number > 0, got inf"),
    ("[filter]\nparticles = 0\n" + ROBOT,
     "[filter] particles: expected an integer in [1, 100000], got 0"),
    ("[filter]\nresample_ess = 1.5\n" + ROBOT,
     "[filter] resample_ess: expected a number in [0, 1], got 1.5"),
    ("[filter]\nresample_ess = -0.5\n" + ROBOT,
     "[filter] resample_ess: expected a number in [0, 1], got -0.5"),
    ('[filter]\nresampler = "multinomial"\n' + ROBOT,
     '[filter] resampler: expected one of "systematic", "stratified", got "multinomial"'),
    ("[filter]\ngate_known = 0\n" + ROBOT, "[filter] gate_known: expected a number > 0, got 0"),
    ("[filter]\ngate_new = 5.0\n" + ROBOT,
     "[filter] gate_new: expected a number >= gate_known (9.21), got 5"),
    ("[evaluation]\nmatch_gate = 0\n" + ROBOT,
     "[evaluation] match_gate: expected a number > 0, got 0"),
    ('[consensus]\nmethod = "fancy"\n' + ROBOT, '[consensus] method: expected one of '
     '"single", "no-consensus", "weight", "posterior", got "fancy"'),
    ("[consensus]\niterations = 0\n" + ROBOT,
     "[consensus] iterations: expected an integer in [1, 1000], got 0"),
    ("[consensus]\ntolerance = -1e-3\n" + ROBOT,
     "[consensus] tolerance: expected a number >= 0, got -0.001"),
    ("[consensus]\nframe_margin = -1\n" + ROBOT,
     "[consensus] frame_margin: expected a number >= 0, got -1"),
    ("[consensus]\nmap_gate = -1\n" + ROBOT, "[consensus] map_gate: expected a number > 0, got -1"),
    ('association = "maybe"\n' + ROBOT,
     'association: expected one of "known", "unknown", got "maybe"'),
    ('[motion]\nmodel = "tank"\n' + ROBOT,
     '[motion] model: expected one of "bicycle", "unicycle", got "tank"'),
    ("seed = -1\n" + ROBOT, "seed: expected an integer in [0, 9223372036854775807], got -1"),
    ("steps = 0\n" + ROBOT, "steps: expected an integer >= 1, got 0"),
    ('name = "a b"\n' + ROBOT,
     "name: expected a name of at most 64 letters, digits, '_', '-' or '.', got \"a b\""),
    ("[world]\nsize = [100, 0]\n" + ROBOT,
     "[world] size: expected [width, height] (2 numbers > 0), got [100, 0]"),
    ("[world]\nlandmark_count = -1\n" + ROBOT,
     "[world] landmark_count: expected an integer in [0, 100000], got -1"),
    ("[world]\nlandmark_count = 2\nlandmarks = [[1, 2]]\n" + ROBOT,
     "[world] landmark_count: give landmarks or landmark_count, not both"),
    # cross-field rules
    ("[sensor]\nperiod = 0.21\n" + ROBOT,
     "[sensor] period: 0.21 is not a whole multiple of [motion] dt = 0.025"),
    ("[sensor]\nperiod = 0.01\n" + ROBOT,
     "[sensor] period: 0.01 is not a whole multiple of [motion] dt = 0.025"),
    ("[world]\nlandmarks = [[1, 2], [300, 4]]\n" + ROBOT,
     "[world] landmarks[1]: (300, 4) is outside the world [0, 100] x [0, 100]"),
    ("[world]\nsize = [50, 50]\n" + ROBOT.replace("[10.0, 10.0", "[60.0, 10.0"),
     "robots[0].start: (60, 10) is outside the world [0, 50] x [0, 50]"),
    (ROBOT + "waypoints = [[1, 2], [3, -0.5]]\n",
     "robots[0].waypoints[1]: (3, -0.5) is outside the world [0, 100] x [0, 100]"),
    # robots
    ("", "robots: missing (a scenario needs at least one [[robots]])"),
    ("robots = []\n", "robots: expected at least one [[robots]] table"),
    ("robots = 3\n", "robots: expected an array of tables ([[robots]]), got 3"),
    (ROBOT + ROBOT, "robots[1].id: 1 is used twice"),
    (ROBOT.replace("id = 1", "id = 0"), "robots[0].id: expected an integer in [1, 1048576], got 0"),
    (ROBOT.replace("id = 1\n", ""), "robots[0].id: missing"),
    (ROBOT.replace("start = [10.0, 10.0, 0.0]\n", ""), "robots[0].start: missing"),
    (ROBOT.replace("[10.0, 10.0, 0.0]", "[10.0, 10.0]"),
     "robots[0].start: expected [x, y, heading] (3 numbers), got [10.0, 10.0]"),
    (ROBOT + "loops = -1\n", "robots[0].loops: expected an integer >= 0, got -1"),
    # drops
    (TWO_ROBOTS + "[[drops]]\nlink = [1, 7]\nstart = 1.0\nend = 2.0\n",
     "drops[0].link: robot 7 is not in robots (1, 2)"),
    (TWO_ROBOTS + "[[drops]]\nlink = [1, 1]\nstart = 1.0\nend = 2.0\n",
     "drops[0].link: [1, 1] names one robot twice"),
    (TWO_ROBOTS + "[[drops]]\nlink = [1, 2, 3]\nstart = 1.0\nend = 2.0\n",
     "drops[0].link: expected [a, b] or [a] (robot ids), got [1, 2, 3]"),
    (TWO_ROBOTS + "[[drops]]\nlink = 1\nstart = 1.0\nend = 2.0\n",
     "drops[0].link: expected [a, b] or [a] (robot ids), got 1"),
    (TWO_ROBOTS + "[[drops]]\nstart = 1.0\nend = 2.0\n", "drops[0].link: missing"),
    (TWO_ROBOTS + "[[drops]]\nlink = [1]\nstart = -1.0\nend = 2.0\n",
     "drops[0].start: expected a number >= 0, got -1.0"),
    (TWO_ROBOTS + "[[drops]]\nlink = [1]\nstart = 3.0\nend = 3.0\n",
     "drops[0].end: expected a number > start (3), got 3.0"),
    (TWO_ROBOTS + "[[drops]]\nlink = [1]\nstart = 3.0\n", "drops[0].end: missing"),
    ("drops = 4\n" + TWO_ROBOTS, "drops: expected an array of tables ([[drops]]), got 4"),
]


@pytest.mark.parametrize(("text", "message"), BAD, ids=[m.split(":")[0] for _, m in BAD])
def test_bad_scenarios_give_one_line_naming_the_key(text: str, message: str) -> None:
    with pytest.raises(ScenarioError) as err:
        parse(text)
    assert str(err.value) == f"my.toml: {message}"
    assert "\n" not in str(err.value)


def test_validation_happens_in_any_order_the_first_fault_wins() -> None:
    # two faults: the error names one of them, and only one line
    with pytest.raises(ScenarioError, match=r"^my\.toml: \[motion\] dt: ") as err:
        parse("[motion]\ndt = -1\n[sensor]\nmax_range = -1\n" + ROBOT)
    assert "\n" not in str(err.value)


# --- files and shipped scenarios -----------------------------------------------------


def test_load_from_a_path(tmp_path: Path) -> None:
    path = tmp_path / "corridor.toml"
    path.write_text('seed = 7\n' + ROBOT, encoding="utf-8")
    s = load_scenario(path)
    assert (s.name, s.seed) == ("corridor", 7)
    assert load_scenario(str(path)) == s


def test_errors_of_a_file_name_the_file(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("[motion]\nwheelbase = -1\n" + ROBOT, encoding="utf-8")
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    assert str(err.value) == f"{path}: [motion] wheelbase: expected a number > 0, got -1"


def test_a_file_that_is_not_text(tmp_path: Path) -> None:
    path = tmp_path / "binary.toml"
    path.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(ScenarioError, match=r"binary\.toml: not valid TOML: not UTF-8 text$"):
        load_scenario(path)


def test_a_directory_is_not_a_scenario(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match=r"is a directory, not a scenario file$"):
        load_scenario(tmp_path)


def test_missing_scenario() -> None:
    with pytest.raises(ScenarioError) as err:
        load_scenario("x")
    assert str(err.value) == ("no scenario file or shipped scenario named 'x' (shipped: "
                              f"{', '.join(shipped_scenarios())})")
    assert "paper" in str(err.value)


def test_shipped_scenarios() -> None:
    assert "paper" in shipped_scenarios()
    paper = load_scenario("paper")
    assert paper.name == "paper"
    assert [r.id for r in paper.robots] == [1, 2, 3, 4]
    assert len(paper.world.landmarks) == 100
    assert paper.world.size == (100.0, 100.0)
    # the paper's settings, spelled out in the file, are the defaults
    defaults = parse(ROBOT)
    for section in ("motion", "sensor", "detect", "radio", "filter", "evaluation",
                    "consensus"):
        assert getattr(paper, section) == getattr(defaults, section), section


# --- overrides -----------------------------------------------------------------------


def test_with_overrides_replaces_only_what_is_given() -> None:
    base = parse(ROBOT)
    s = base.with_overrides(method="weight", iterations=5, particles=40, steps=50, seed=9,
                            association="known")
    assert (s.consensus.method, s.consensus.iterations) == ("weight", 5)
    assert (s.filter.particles, s.steps, s.seed, s.association) == (40, 50, 9, "known")
    assert s.world == base.world  # the map is the scenario's, a new seed changes noise only
    assert s.motion == base.motion and s.robots == base.robots
    assert base.with_overrides() == base


@pytest.mark.parametrize(("overrides", "message"), [
    ({"method": "magic"}, '[consensus] method: expected one of "single", "no-consensus", '
     '"weight", "posterior", got "magic"'),
    ({"iterations": 0}, "[consensus] iterations: expected an integer in [1, 1000], got 0"),
    ({"particles": -3}, "[filter] particles: expected an integer in [1, 100000], got -3"),
    ({"steps": 0}, "steps: expected an integer >= 1, got 0"),
    ({"seed": -1}, "seed: expected an integer in [0, 9223372036854775807], got -1"),
    ({"association": "both"}, 'association: expected one of "known", "unknown", got "both"'),
])
def test_bad_overrides_are_refused(overrides: dict[str, object], message: str) -> None:
    with pytest.raises(ScenarioError) as err:
        parse(ROBOT).with_overrides(**overrides)  # type: ignore[arg-type]
    assert str(err.value) == f"my (overrides): {message}"


# --- writing -------------------------------------------------------------------------


def _full() -> Scenario:
    return parse('name = "full-1"\nseed = 12\nsteps = 77\nassociation = "known"\n'
                 "[world]\nsize = [120.5, 80]\nlandmark_count = 7\n"
                 '[motion]\nmodel = "unicycle"\nwheelbase = 2.5\ndt = 0.05\nspeed = 1.5\n'
                 "max_steer_deg = 45\nsteer_rate_deg = 90\nsigma_v = 0\nsigma_steer_deg = 0.1\n"
                 "[sensor]\nmax_range = 12.25\nperiod = 0.5\nfov_deg = 120\nsigma_range = 0\n"
                 "sigma_bearing_deg = 1e-7\ndetect_prob = 0.35\n"
                 "[detect]\nmax_range = 8\nfov_deg = 360\nsigma_range = 0.1\n"
                 "sigma_bearing_deg = 0.3\nsigma_heading_deg = 0.7\n"
                 '[radio]\nrange = 50\n[filter]\nparticles = 3\nresample_ess = 1\n'
                 'resampler = "stratified"\ngate_known = 1\ngate_new = 1\n'
                 "[evaluation]\nmatch_gate = 0.1\n"
                 '[consensus]\nmethod = "no-consensus"\niterations = 1000\ntolerance = 0\n'
                 "map_gate = 3.3\nframe_margin = 2.5\n" + TWO_ROBOTS
                 + "waypoints = [[1, 2], [3.25, 4]]\nloops = 3\n"
                 "[[drops]]\nlink = [2, 1]\nstart = 0\nend = 1e-3\n"
                 "[[drops]]\nlink = [1]\nstart = 10\nend = 20\n")


@pytest.mark.parametrize("scenario", [_full(), load_scenario("paper"), parse(ROBOT)],
                         ids=["full", "paper", "minimal"])
def test_dump_reads_back_equal(scenario: Scenario) -> None:
    text = dump_scenario(scenario)
    assert parse_scenario(text, "elsewhere.toml") == scenario
    assert dump_scenario(parse_scenario(text, "again.toml")) == text


def test_dump_fills_in_every_key() -> None:
    text = dump_scenario(parse(ROBOT))
    for section in ("[world]", "[motion]", "[sensor]", "[detect]", "[radio]", "[filter]",
                    "[evaluation]", "[consensus]", "[[robots]]"):
        assert f"\n{section}\n" in text
    for spec in (MotionSpec, SensorSpec, DetectSpec, FilterSpec, ConsensusSpec):
        for f in dataclasses.fields(spec):
            assert f"\n{f.name} = " in text, f.name
    # the drawn landmarks are written out, one per line
    assert "landmark_count" not in text
    assert text.count("\n    [") == 100


def test_dump_keeps_floats_exact() -> None:
    s = parse("[world]\nlandmarks = [[0.1, 33.333333333333336]]\n" + ROBOT)
    back = parse(dump_scenario(s))
    assert back.world.landmarks[0] == (0.1, 33.333333333333336)
    assert math.isclose(back.consensus.tolerance, 1e-3, rel_tol=0)
