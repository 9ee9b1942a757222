"""MRCLAM data: the loader, the replay world, dataset scenarios, and replays of the
shipped excerpt (and, marked slow, of the full Dataset 6 when it is at hand)."""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import time
from pathlib import Path

import numpy as np
import pytest

from cslam.sim import simulate
from protocol import SensorData, decode, encode
from world.mrclam import DatasetError, load_mrclam, read_table, required_files
from world.replay import (
    ReplayWorld,
    control_pieces,
    dataset_scenario,
    load_world,
    measurement_steps,
    scenario_robot_ids,
    timestep_count,
    truth_on_grid,
)
from world.scenario import (
    DATASET_DEFAULTS,
    Scenario,
    ScenarioError,
    dump_scenario,
    load_scenario,
    parse_scenario,
)
from world.simulation import World

EXCERPT = Path(__file__).parent / "data" / "mrclam6_excerpt"
# The full Dataset 6: $CSLAM_MRCLAM6, else the project's shared data folder next to the
# checkout (or the workplace's, for clones made elsewhere).
_CANDIDATES = [Path(__file__).resolve().parents[2] / "shared/data/mrclam/MRCLAM_Dataset6",
               Path("/work/shared/data/mrclam/MRCLAM_Dataset6")]
FULL = Path(os.environ.get("CSLAM_MRCLAM6") or next(
    (c for c in _CANDIDATES if c.is_dir()), _CANDIDATES[0]))
T0 = 1_000_000.0  # the synthetic datasets' clock
HEADER = ("# UTIAS Multi-Robot Cooperative Localization and Mapping Dataset\n"
          "# produced by a test\n# Data Format:\n# columns\n")
# subjects 1-5 robots (barcodes 5, 14, 41, 32, 23), 6-8 landmarks (barcodes 63, 81, 7)
BARCODES = [(1, 5), (2, 14), (3, 41), (4, 32), (5, 23), (6, 63), (7, 81), (8, 7)]
LANDMARKS = [(8, 3.0, 1.0), (6, 1.0, 2.0), (7, 2.0, -1.0)]  # file order is not subject order


def _cell(v: float) -> str:
    """A number as it reads back exactly (ints as ints: subjects, barcodes)."""
    return str(v) if isinstance(v, int) else repr(float(v))


def _text(rows: list[tuple[float, ...]], style: str) -> str:
    """A MRCLAM table in one of several whitespace styles."""
    if style == "tabs":  # the dataset's own: space-tab-spaces
        lines = [" \t ".join(map(_cell, row)) for row in rows]
    elif style == "messy":  # tabs and runs of spaces, trailing blanks, blank lines
        lines = ["  " + "\t  \t".join(map(_cell, row)) + " \t " for row in rows]
        lines.insert(len(lines) // 2, "   ")
        lines.append("")
    else:
        lines = [" ".join(map(_cell, row)) for row in rows]
    text = HEADER + "\n".join(lines) + "\n"
    return text.replace("\n", "\r\n") if style in ("crlf", "messy") else text


def write_dataset(folder: Path, *, odometry: dict[int, list[tuple[float, ...]]] | None = None,
                  measurements: dict[int, list[tuple[float, ...]]] | None = None,
                  truth: dict[int, list[tuple[float, ...]]] | None = None,
                  barcodes: list[tuple[int, int]] = BARCODES, style: str = "tabs") -> Path:
    """A small MRCLAM folder; rows use times relative to T0. By default every robot
    drives straight along x at 0.1 m/s from (k, 0), commands every 0.05 s from t = 0
    to 2 s, with truth every 0.1 s, and no measurements."""
    folder.mkdir(parents=True, exist_ok=True)
    odometry, measurements, truth = odometry or {}, measurements or {}, truth or {}
    (folder / "Barcodes.dat").write_bytes(_text(barcodes, style).encode())
    (folder / "Landmark_Groundtruth.dat").write_bytes(
        _text([(s, x, y, 1e-4, 2e-4) for s, x, y in LANDMARKS], style).encode())
    for k in range(1, 6):
        odo = odometry.get(k, [(0.05 * i, 0.1, 0.0) for i in range(41)])
        gt = truth.get(k, [(0.1 * i, float(k) + 0.01 * i, 0.0, 0.0) for i in range(21)])
        for kind, rows in (("Odometry", odo), ("Measurement", measurements.get(k, [])),
                           ("Groundtruth", gt)):
            shifted = [(T0 + row[0], *row[1:]) for row in rows]
            (folder / f"Robot{k}_{kind}.dat").write_bytes(_text(shifted, style).encode())
    return folder


def replay(folder: Path, **dataset: object) -> ReplayWorld:
    """A replay of ``folder`` with known association, ``dataset`` keys in [dataset]."""
    table = "".join(f"{k} = {v!r}\n".replace("'", '"') for k, v in dataset.items())
    s = parse_scenario(f'association = "known"\n[dataset]\npath = "{folder}"\n{table}', "t.toml")
    return ReplayWorld(s, "r")


def steps_of(world: ReplayWorld) -> list:
    out = []
    while (st := world.step()) is not None:
        out.append(st)
    return out


# --- the loader ---------------------------------------------------------------------------


@pytest.mark.parametrize("style", ["tabs", "spaces", "crlf", "messy"])
def test_loader_reads_every_whitespace_style(tmp_path: Path, style: str) -> None:
    odo = {2: [(0.0, 0.086, -0.398), (0.015, 0.086, 0.408)]}
    meas = {2: [(0.5, 63, 3.787, -0.257), (0.5, 5, 6.758, -0.005), (0.7, 7, 2.0, 0.1)]}
    data = load_mrclam(write_dataset(tmp_path / style, odometry=odo, measurements=meas,
                                     style=style))
    log = data.robots[2]
    np.testing.assert_array_equal(log.odometry, [[T0, 0.086, -0.398],
                                                 [T0 + 0.015, 0.086, 0.408]])
    np.testing.assert_array_equal(log.meas_time, [T0 + 0.5, T0 + 0.5, T0 + 0.7])
    np.testing.assert_array_equal(log.meas_subject, [6, 1, 8])  # barcodes 63, 5, 7
    np.testing.assert_array_equal(log.meas_z, [[3.787, -0.257], [6.758, -0.005], [2.0, 0.1]])
    assert log.truth.shape == (21, 4) and log.truth[3, 1] == pytest.approx(2.03)
    assert sorted(data.robots) == [1, 2, 3, 4, 5]
    np.testing.assert_array_equal(data.landmark_subjects, [6, 7, 8])  # sorted by subject
    np.testing.assert_array_equal(data.landmarks, [[1.0, 2.0], [2.0, -1.0], [3.0, 1.0]])
    np.testing.assert_array_equal(data.landmark_std, np.tile([1e-4, 2e-4], (3, 1)))


def test_barcodes_map_through_the_folders_own_table(tmp_path: Path) -> None:
    # the same measured barcode names another subject when Barcodes.dat says so
    swapped = [(s, {63: 81, 81: 63}.get(b, b)) for s, b in BARCODES]
    meas = {1: [(0.5, 63, 2.0, 0.0)]}
    a = load_mrclam(write_dataset(tmp_path / "a", measurements=meas))
    b = load_mrclam(write_dataset(tmp_path / "b", measurements=meas, barcodes=swapped))
    assert a.robots[1].meas_subject.tolist() == [6]
    assert b.robots[1].meas_subject.tolist() == [7]


def test_unknown_barcodes_are_counted_and_dropped(tmp_path: Path) -> None:
    # 43 and 50 are in no Barcodes.dat row; 99 maps to subject 9, neither robot nor landmark
    meas = {3: [(0.1, 43, 1.0, 0.0), (0.2, 63, 2.0, 0.1), (0.3, 43, 1.0, 0.0)],
            4: [(0.1, 50, 1.0, 0.0), (0.2, 99, 1.0, 0.0)]}
    data = load_mrclam(write_dataset(tmp_path, measurements=meas,
                                     barcodes=[*BARCODES, (9, 99)]))
    assert data.robots[3].unknown_barcodes == {43: 2}
    assert data.robots[4].unknown_barcodes == {50: 1, 99: 1}
    assert data.unknown_barcodes == {43: 2, 50: 1, 99: 1}
    assert data.robots[3].meas_subject.tolist() == [6]
    np.testing.assert_array_equal(data.robots[3].meas_z, [[2.0, 0.1]])
    assert data.robots[4].meas_time.size == 0


@pytest.mark.parametrize("name", ["Barcodes.dat", "Landmark_Groundtruth.dat",
                                  "Robot3_Odometry.dat", "Robot1_Measurement.dat",
                                  "Robot5_Groundtruth.dat"])
def test_a_missing_file_is_one_line_naming_it(tmp_path: Path, name: str) -> None:
    folder = write_dataset(tmp_path / "d")
    (folder / name).unlink()
    with pytest.raises(DatasetError) as err:
        load_mrclam(folder)
    assert str(err.value) == f"MRCLAM folder {folder} has no {name}"
    assert isinstance(err.value, ScenarioError)  # the CLI reports both alike


def test_every_required_file_is_checked() -> None:
    names = required_files()
    assert len(names) == 17 and "Robot5_Measurement.dat" in names


def test_a_missing_folder_is_one_line(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=r"^MRCLAM folder .*nowhere does not exist$"):
        load_mrclam(tmp_path / "nowhere")
    (tmp_path / "file").write_text("x")
    with pytest.raises(DatasetError, match=r"is not a folder$"):
        load_mrclam(tmp_path / "file")


@pytest.mark.parametrize(("line", "why"), [
    ("1000000.5 \t 0.1", "line 7: expected 3 numbers, got 2"),
    ("1000000.5 \t 0.1 \t x", "line 7: 'x' is not a number"),
    ("1000000.5 \t 0.1 \t nan", "line 7: 'nan' is not a finite number"),
])
def test_a_bad_line_names_the_file_and_line(tmp_path: Path, line: str, why: str) -> None:
    folder = write_dataset(tmp_path)
    path = folder / "Robot2_Odometry.dat"
    lines = path.read_text().splitlines()
    lines.insert(6, line)  # after the header and two rows: line 7
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError) as err:
        load_mrclam(folder)
    assert str(err.value) == f"{path}: {why}"


def test_rows_out_of_time_order_are_sorted_stably(tmp_path: Path) -> None:
    odo = {1: [(0.0, 0.1, 0.0), (0.2, 0.3, 0.0), (0.1, 0.2, 0.0), (0.2, 0.4, 0.0)]}
    log = load_mrclam(write_dataset(tmp_path, odometry=odo)).robots[1]
    np.testing.assert_array_equal(log.odometry[:, 1], [0.1, 0.2, 0.3, 0.4])


def test_a_table_without_rows_is_empty(tmp_path: Path) -> None:
    (tmp_path / "t.dat").write_text(HEADER + "\n  \n")
    assert read_table(tmp_path / "t.dat", 4).shape == (0, 4)


def test_odometry_without_rows_is_refused(tmp_path: Path) -> None:
    folder = write_dataset(tmp_path)
    (folder / "Robot4_Odometry.dat").write_text(HEADER)
    with pytest.raises(DatasetError, match=r"Robot4_Odometry.dat: no data rows$"):
        load_mrclam(folder)


# --- the replay's pure parts ----------------------------------------------------------------


def test_control_pieces_clip_each_command_to_its_timestep() -> None:
    # commands at -0.03 (before the origin), 0.05, 0.05 (repeated stamp), 0.15, 0.33
    odo = np.array([[-0.03, 1.0, 0.1], [0.05, 2.0, 0.2], [0.05, 3.0, 0.3],
                    [0.15, 4.0, 0.4], [0.33, 5.0, 0.5]])
    dts, controls, offsets = control_pieces(odo, 0.2, 3)
    assert offsets.tolist() == [0, 0, 3, 5]  # timestep 0 has no controls
    np.testing.assert_allclose(dts[0:3], [0.05, 0.10, 0.05])
    np.testing.assert_array_equal(controls[0:3], [[1.0, 0.1], [3.0, 0.3], [4.0, 0.4]])
    np.testing.assert_allclose(dts[3:5], [0.13, 0.07])
    np.testing.assert_array_equal(controls[3:5], [[4.0, 0.4], [5.0, 0.5]])


def test_measurements_go_to_the_nearest_timestep_once_per_subject() -> None:
    times = np.array([-0.15, -0.05, 0.09, 0.11, 0.12, 0.31, 0.33, 0.52])
    subjects = np.array([6, 6, 7, 7, 8, 6, 6, 6])
    rows, steps, duplicates = measurement_steps(times, subjects, 0.2, 3)
    # -0.15 rounds to timestep -1 and 0.52 to 3: outside. 0.09 and 0.11 (subject 7) go to
    # timesteps 0 and 1. 0.31 and 0.33 (subject 6) both go to 2 (0.4): 0.33 is nearer.
    assert rows.tolist() == [1, 2, 3, 4, 6]
    assert steps.tolist() == [0, 0, 1, 1, 2]
    assert duplicates == 1


def test_timestep_count_takes_the_earliest_limit() -> None:
    assert timestep_count([10.0, 12.0], 0.2, 0.0, 10**6) == 51
    assert timestep_count([10.0, 12.0], 0.2, 3.0, 10**6) == 16
    assert timestep_count([10.0, 12.0], 0.2, 0.0, 7) == 7


def test_truth_is_interpolated_and_marked_where_held_or_in_a_gap() -> None:
    truth = np.array([[0.0, 0.0, 0.0, 3.0], [0.2, 0.2, 0.0, -3.0], [0.4, 0.4, 0.0, -3.0],
                      [2.0, 2.0, 1.0, -3.0]])
    times = np.array([-0.5, 0.1, 0.3, 1.0, 1.9, 2.0, 2.1, 3.0])
    poses, valid = truth_on_grid(truth, times)
    np.testing.assert_allclose(poses[1, :2], [0.1, 0.0])
    assert abs(abs(poses[1, 2]) - math.pi) < 1e-9  # 3 -> -3 the short way, round pi
    np.testing.assert_allclose(poses[3, :2], [1.0, 0.375])  # across the gap
    np.testing.assert_allclose(poses[0], [0.0, 0.0, 3.0])  # the first held before
    np.testing.assert_allclose(poses[7], [2.0, 1.0, -3.0])  # the last held after
    # 1.0 is 0.6 s from any sample; 2.1 and 3.0 are after the recording
    assert valid.tolist() == [False, True, True, False, True, True, False, False]


# --- the replay world ----------------------------------------------------------------------


def test_timesteps_carry_the_recorded_commands(tmp_path: Path) -> None:
    # robot 3 starts last (origin T0 + 0.1); the others' earlier commands lead in
    odo = {k: [(0.0, 0.1, 0.0), (0.02, 0.1 * k, 0.01 * k)] + [
        (0.1 + 0.07 * i, 0.01 * i, -0.02 * i) for i in range(1, 30)] for k in (1, 2, 4, 5)}
    odo[3] = [(0.1 + 0.05 * i, 0.05, 0.5) for i in range(40)]
    world = replay(write_dataset(tmp_path, odometry=odo))
    assert world.origin == T0 + 0.1
    steps = steps_of(world)
    assert len(steps) == world.steps == 10  # robot 3's last command is at 1.95 s
    assert steps[0].sensor[1].dts.size == 0
    for st in steps[1:]:
        for data in st.sensor.values():
            assert data.dts.sum() == pytest.approx(0.2, abs=1e-12)
            assert (data.dts > 0).all()
    first = steps[1].sensor[2]  # [0, 0.2): the commands stamped -0.08, 0.07 and 0.14
    np.testing.assert_allclose(first.dts, [0.07, 0.07, 0.06])
    np.testing.assert_allclose(first.controls, [[0.2, 0.02], [0.01, -0.02], [0.02, -0.04]])
    np.testing.assert_array_equal(steps[4].sensor[3].controls, np.tile([0.05, 0.5], (4, 1)))


def test_known_ids_are_landmark_ranks_and_unknown_ids_are_hidden(tmp_path: Path) -> None:
    meas = {1: [(0.39, 7, 2.0, 0.1), (0.41, 63, 3.0, -0.2), (0.42, 14, 1.5, 0.05)]}
    folder = write_dataset(tmp_path, measurements=meas)
    data = steps_of(replay(folder))[2].sensor[1]  # all three at timestep 2 (0.4 s)
    np.testing.assert_array_equal(data.obs, [[2.0, 0.1], [3.0, -0.2]])
    assert data.obs_ids.tolist() == [2, 0]  # subjects 8, 6 -> ranks among 6, 7, 8
    s = parse_scenario(f'[dataset]\npath = "{folder}"\n', "t.toml")
    assert s.association == "unknown"
    hidden = steps_of(ReplayWorld(s, "r"))[2].sensor[1]
    np.testing.assert_array_equal(hidden.obs, data.obs)
    assert hidden.obs_ids.tolist() == [-1, -1]


def test_robot_measurements_are_detections_without_heading(tmp_path: Path) -> None:
    meas = {1: [(0.2, 14, 1.5, 0.05), (0.2, 5, 9.0, 0.0)],  # robot 2, and itself
            3: [(0.21, 23, 2.5, -0.3), (0.19, 5, 2.0, 0.3)]}
    steps = steps_of(replay(write_dataset(tmp_path, measurements=meas)))
    one, three = steps[1].sensor[1], steps[1].sensor[3]
    assert one.det_ids.tolist() == [2]  # its own barcode is never a detection
    np.testing.assert_array_equal(one.det, [[1.5, 0.05, 0.0]])
    assert not one.det_has_heading.any() and one.obs.shape == (0, 2)
    assert three.det_ids.tolist() == [1, 5]  # in time order, as the loader sorts them
    np.testing.assert_array_equal(three.det, [[2.0, 0.3, 0.0], [2.5, -0.3, 0.0]])
    detects = steps[1].truth.detects
    assert {(int(a) + 1, int(b) + 1) for a, b in zip(*np.nonzero(detects), strict=True)} == {
        (1, 2), (3, 5), (3, 1)}
    assert not steps[2].truth.detects.any()


def test_links_are_all_connected_or_range_based_with_drops(tmp_path: Path) -> None:
    folder = write_dataset(tmp_path)  # robot k at (k + 0.01 t/0.1, 0)
    first = replay(folder).step()
    assert first is not None
    np.testing.assert_array_equal(first.truth.links, 1.0 - np.eye(5))
    assert first.sensor[3].nbr_ids.tolist() == [1, 2, 4, 5]
    np.testing.assert_array_equal(first.sensor[3].nbr_strength, np.ones(4))
    ranged = replay(folder, radio_range=2.5).step()
    assert ranged is not None
    assert ranged.sensor[1].nbr_ids.tolist() == [2, 3]
    np.testing.assert_allclose(ranged.sensor[1].nbr_strength, [1 - 1 / 2.5, 1 - 2 / 2.5])
    s = parse_scenario(f'[dataset]\npath = "{folder}"\n[[drops]]\nlink = [1, 2]\n'
                       'start = 0.0\nend = 0.3\n', "t.toml")
    world = ReplayWorld(s, "r")
    world.set_drop(3, None, True)
    st = world.step()
    assert st is not None
    assert st.sensor[1].nbr_ids.tolist() == [4, 5] and st.sensor[3].nbr_ids.size == 0
    world.set_drop(3, None, False)
    world.step()
    st = world.step()  # t = 0.4: the scheduled drop is over
    assert st is not None and st.sensor[1].nbr_ids.tolist() == [2, 3, 4, 5]


def test_ground_truth_never_reaches_the_sensor_data(tmp_path: Path) -> None:
    meas = {2: [(0.4, 63, 2.0, 0.1), (0.6, 41, 1.0, 0.0)]}
    moved = {k: [(0.1 * i, 50.0 + k, 7.0 * i, 1.0) for i in range(21)] for k in range(1, 6)}
    a = steps_of(replay(write_dataset(tmp_path / "a", measurements=meas)))
    b = steps_of(replay(write_dataset(tmp_path / "b", measurements=meas, truth=moved)))
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert not np.array_equal(x.truth.poses, y.truth.poses)
        for k in x.sensor:
            assert encode(x.sensor[k]) == encode(y.sensor[k])
            assert isinstance(decode(encode(x.sensor[k])), SensorData)


def test_truth_of_a_robot_whose_recording_ended_is_held_and_marked(tmp_path: Path) -> None:
    short = {1: [(0.1 * i, 1.0 + 0.01 * i, 0.0, 0.5) for i in range(9)]}  # ends at 0.8 s
    world = replay(write_dataset(tmp_path, truth=short))
    info = world.info()
    np.testing.assert_allclose(info.starts[:, :2], [[k, 0.0] for k in range(1, 6)])
    steps = steps_of(world)
    assert [bool(st.truth.valid[0]) for st in steps] == [True] * 5 + [False] * 6
    assert all(st.truth.valid[1:].all() for st in steps)
    np.testing.assert_allclose(steps[-1].truth.poses[0], [1.08, 0.0, 0.5])
    np.testing.assert_allclose(steps[-1].truth.poses[1], [2.2, 0.0, 0.0])


def test_info_lists_landmarks_in_rank_order_and_the_real_step_count(tmp_path: Path) -> None:
    world = replay(write_dataset(tmp_path), duration=1.0)
    info = world.info()
    np.testing.assert_array_equal(info.landmarks, [[1.0, 2.0], [2.0, -1.0], [3.0, 1.0]])
    assert info.steps == world.steps == 6 and info.robot_ids.tolist() == [1, 2, 3, 4, 5]
    assert len(steps_of(world)) == 6 and world.step() is None
    assert parse_scenario(info.scenario_toml, "again.toml") == world.scenario


def test_agents_get_unicycle_configs(tmp_path: Path) -> None:
    world = replay(write_dataset(tmp_path))
    cfg = world.agent_config(4)
    m, sensor = world.scenario.motion, world.scenario.sensor
    assert cfg.motion_model == "unicycle" and cfg.robot == 4
    assert cfg.sigma_turn == pytest.approx(math.radians(m.sigma_turn_deg))
    assert cfg.sigma_v == m.sigma_v and cfg.sigma_range == sensor.sigma_range
    assert cfg.sensor_fov == pytest.approx(math.radians(sensor.fov_deg))
    with pytest.raises(ValueError, match="no robot 6"):
        world.agent_config(6)


# --- dataset scenarios ---------------------------------------------------------------------


def test_a_dataset_scenario_takes_the_kinds_defaults_and_round_trips(tmp_path: Path) -> None:
    folder = write_dataset(tmp_path / "My data")
    s = dataset_scenario(folder, association="known", duration=1.5, method="single")
    assert s.name == "My-data" and s.robots == () and s.world.landmarks == ()
    assert s.dataset is not None and Path(s.dataset.path) == folder.resolve()
    assert (s.dataset.duration, s.dataset.radio_range) == (1.5, 0.0)
    defaults = DATASET_DEFAULTS["mrclam"]
    assert s.motion.model == "unicycle" and s.steps == defaults["steps"]
    assert s.motion.sigma_turn_deg == defaults["motion"]["sigma_turn_deg"]
    assert s.sensor.fov_deg == defaults["sensor"]["fov_deg"]
    assert s.consensus.method == "single" and s.association == "known"
    assert parse_scenario(dump_scenario(s), "again.toml") == s
    again = s.with_overrides(duration=0.0, particles=7)
    assert again.dataset is not None and again.dataset.duration == 0.0
    assert again.filter.particles == 7 and again.motion == s.motion


def test_a_dataset_file_overrides_defaults_key_by_key(tmp_path: Path) -> None:
    s = parse_scenario('[dataset]\npath = "x"\nradio_range = 4.0\n'
                       "[sensor]\nsigma_range = 0.3\n[motion]\nsigma_v = 0.01\n", "t.toml")
    assert s.sensor.sigma_range == 0.3 and s.motion.sigma_v == 0.01
    defaults = DATASET_DEFAULTS["mrclam"]
    assert s.sensor.max_range == defaults["sensor"]["max_range"]
    assert s.motion.sigma_turn_deg == defaults["motion"]["sigma_turn_deg"]
    assert s.dataset is not None and s.dataset.radio_range == 4.0
    paper = Scenario(name="x")  # a simulation keeps the paper's
    assert paper.motion.sigma_v == 1.0 and paper.sensor.max_range == 30.0


@pytest.mark.parametrize(("text", "message"), [
    ('[dataset]\npath = "x"\n[[robots]]\nid = 1\nstart = [0, 0, 0]\n',
     "t.toml: robots: a dataset scenario takes its robots from the dataset"),
    ('[dataset]\npath = "x"\n[world]\nlandmarks = [[1.0, 1.0]]\n',
     "t.toml: [world] landmarks: a dataset scenario takes its landmarks from the dataset"),
    ('[dataset]\npath = "x"\n[world]\nlandmark_count = 5\n',
     "t.toml: [world] landmark_count: a dataset scenario takes its landmarks from the "
     "dataset"),
    ('[dataset]\npath = "x"\n[motion]\nmodel = "bicycle"\n',
     't.toml: [motion] model: a dataset replays unicycle odometry (v, angular velocity), '
     'got "bicycle"'),
    ('[dataset]\npath = "x"\nkind = "kitti"\n',
     't.toml: [dataset] kind: expected one of "mrclam", got "kitti"'),
    ('[dataset]\npath = ""\n', 't.toml: [dataset] path: expected a non-empty string, got ""'),
    ("[dataset]\nkind = \"mrclam\"\n", "t.toml: [dataset] path: missing"),
    ('[dataset]\npath = "x"\nduration = -1\n',
     "t.toml: [dataset] duration: expected a number >= 0, got -1"),
    ('[dataset]\npath = "x"\nfolder = 3\n', "t.toml: [dataset] folder: unknown key"),
    ('[motion]\nsigma_turn_deg = -2\n[[robots]]\nid = 1\nstart = [0, 0, 0]\n',
     "t.toml: [motion] sigma_turn_deg: expected a number >= 0, got -2"),
])
def test_bad_dataset_scenarios_give_one_line(text: str, message: str) -> None:
    with pytest.raises(ScenarioError) as err:
        parse_scenario(text, "t.toml")
    assert str(err.value) == message


def test_only_a_dataset_scenario_has_a_duration() -> None:
    with pytest.raises(ScenarioError, match=r"\[dataset\] duration: only a dataset"):
        load_scenario("paper").with_overrides(duration=10.0)


def test_a_relative_path_is_relative_to_the_scenario_file(tmp_path: Path) -> None:
    write_dataset(tmp_path / "data" / "d6")
    (tmp_path / "conf").mkdir()
    (tmp_path / "conf" / "m.toml").write_text('[dataset]\npath = "../data/d6"\n')
    s = load_scenario(tmp_path / "conf" / "m.toml")
    assert s.dataset is not None
    assert Path(s.dataset.path).resolve() == (tmp_path / "data" / "d6").resolve()
    assert isinstance(load_world(s, "r"), ReplayWorld)


def test_a_drop_of_a_robot_the_dataset_lacks_is_refused(tmp_path: Path) -> None:
    s = parse_scenario(f'[dataset]\npath = "{write_dataset(tmp_path)}"\n[[drops]]\n'
                       "link = [2, 9]\nstart = 0.0\nend = 1.0\n", "t.toml")
    with pytest.raises(ScenarioError, match=r"drops\[0\].link: robot 9 is not in the dataset"):
        ReplayWorld(s, "r")


def test_load_world_and_robot_ids_pick_the_kind_of_world(tmp_path: Path) -> None:
    paper = load_scenario("paper").with_overrides(steps=2)
    assert isinstance(load_world(paper, "r"), World)
    assert scenario_robot_ids(paper) == [1, 2, 3, 4]
    s = dataset_scenario(write_dataset(tmp_path / "d"))
    assert scenario_robot_ids(s) == [1, 2, 3, 4, 5]
    (tmp_path / "d" / "Robot3_Odometry.dat").unlink()
    for call in (lambda: dataset_scenario(tmp_path / "d"), lambda: scenario_robot_ids(s),
                 lambda: load_world(s, "r")):
        with pytest.raises(DatasetError, match=r"has no Robot3_Odometry\.dat$"):
            call()


# --- the shipped excerpt -----------------------------------------------------------------------


def test_the_excerpt_loads_with_its_known_barcodes() -> None:
    data = load_mrclam(EXCERPT)
    assert sorted(data.robots) == [1, 2, 3, 4, 5]
    assert data.landmark_subjects.tolist() == list(range(6, 21))
    assert data.barcodes[63] == 6 and data.barcodes[5] == 1
    assert data.unknown_barcodes == {}  # Dataset 6's (34, 43, 50) come later
    world = ReplayWorld(dataset_scenario(EXCERPT), "r", data)
    assert world.steps == 301  # 60 s after robot 4's first command
    assert world.origin == pytest.approx(1248444191.043)


def _ate(out: Path, world: ReplayWorld) -> dict[int, float]:
    """Per robot: RMSE of metrics.csv's pose_error over the rows with valid truth."""
    valid = np.stack([st.truth.valid for st in steps_of(world)])
    errors: dict[int, list[float]] = {}
    with (out / "metrics.csv").open() as f:
        for row in csv.DictReader(f):
            k, t = int(row["robot"]), int(row["timestep"])
            if valid[t, world.robot_ids.index(k)]:
                errors.setdefault(k, []).append(float(row["pose_error"]))
    return {k: float(np.sqrt(np.mean(np.square(e)))) for k, e in errors.items()}


def test_the_excerpt_replays_end_to_end_through_the_agents(tmp_path: Path) -> None:
    s = dataset_scenario(EXCERPT, association="known", method="single")
    summary = simulate(s, tmp_path / "out")
    assert summary["steps"] == 301 and sorted(summary["robots"]) == ["1", "2", "3", "4", "5"]
    ate = _ate(tmp_path / "out", ReplayWorld(s, "v"))
    # seed 1: ATE 0.04-0.61 m (mean 0.24; dead reckoning 0.09-0.58, mean 0.30), map
    # error 0.10-0.80 m (mean 0.39), 30 landmarks matched over the five robots
    assert np.mean(list(ate.values())) < 0.5 and max(ate.values()) < 1.0, ate
    robots = summary["robots"].values()
    assert np.mean([r["map_error_m"] for r in robots]) < 0.5, summary["robots"]
    assert sum(r["coverage"] for r in robots) >= 25, summary["robots"]
    with (tmp_path / "out" / "maps" / "landmarks.csv").open() as f:
        assert sum(1 for _ in f) == 16  # header + the 15 landmarks


def test_unknown_association_keeps_the_landmarks_the_camera_rarely_measures(
        tmp_path: Path) -> None:
    """In Dataset 6 a landmark in view is measured at about a fifth of the timesteps.
    With the dataset's ``detect_prob`` (0.2) a landmark seen once is kept through the
    misses that follow; a sensor model that never misses deletes most of them (seed 1:
    22 landmarks matched over the five robots against 5)."""
    s = dataset_scenario(EXCERPT, association="unknown", method="single")
    assert s.sensor.detect_prob == 0.2
    coverage = {}
    for p in (0.2, 1.0):
        run = dataclasses.replace(s, sensor=dataclasses.replace(s.sensor, detect_prob=p))
        robots = simulate(run, tmp_path / str(p))["robots"].values()
        coverage[p] = sum(r["coverage"] for r in robots)
    assert coverage[0.2] >= 18 and coverage[1.0] <= 12, coverage


def test_frames_fixed_only_by_unambiguous_landmarks_let_consensus_map_the_clusters(
        tmp_path: Path) -> None:
    """Dataset 6's landmarks stand in clusters 0.18-0.25 m apart. Fixing a neighbour's
    frame with every pair a one-to-one assignment makes among them turns the frame;
    with the dataset's ``frame_margin`` (1) only pairs nothing else matches count
    (seed 1: 49 landmarks matched over the five robots' maps against 35)."""
    s = dataset_scenario(EXCERPT, association="unknown", method="posterior")
    assert s.consensus.frame_margin == 1.0
    coverage = {}
    for margin in (1.0, 0.0):
        run = dataclasses.replace(s, consensus=dataclasses.replace(s.consensus,
                                                                   frame_margin=margin))
        robots = simulate(run, tmp_path / str(margin))["robots"].values()
        coverage[margin] = sum(r["coverage"] for r in robots)
    assert coverage[1.0] >= 44 and coverage[0.0] <= 40, coverage


@pytest.mark.slow
@pytest.mark.skipif(not FULL.is_dir(), reason=f"MRCLAM Dataset 6 not at {FULL}")
def test_the_full_dataset_6_replays_with_known_association(tmp_path: Path) -> None:
    started = time.perf_counter()
    data = load_mrclam(FULL)
    assert time.perf_counter() - started < 10.0
    assert data.unknown_barcodes == {34: 2, 43: 1, 50: 3}
    s = dataset_scenario(FULL, association="known", method="single")
    world = ReplayWorld(s, "r", data)
    assert world.steps == 4421  # 884 s
    valid = np.stack([st.truth.valid for st in steps_of(world)])
    assert valid[:, 0].sum() == 3780  # robot 1's truth ends 128 s early
    summary = simulate(s, tmp_path / "out")
    ate = _ate(tmp_path / "out", ReplayWorld(s, "v", data))
    # seed 1: ATE 0.59-1.63 m (mean 0.90; dead reckoning 1.7-4.3 m, mean 2.7), map
    # error 0.35-0.63 m (mean 0.47)
    assert np.mean(list(ate.values())) < 1.5, ate
    assert np.mean([r["map_error_m"] for r in summary["robots"].values()]) < 0.7, summary


def test_cslam_run_replays_the_excerpt_as_sim_does(tmp_path: Path) -> None:
    """`cslam run --dataset`: world, agents and recorder as processes over Zenoh give
    the rows of the one-process driver on the same (resolved) scenario."""
    import subprocess

    from tests.runtime_support import cslam, new_run_id, processes_of, rows
    from world.scenario import load_scenario

    run_id, out = new_run_id(), tmp_path / "run"
    try:
        done = subprocess.run(
            cslam("run", f"--dataset={EXCERPT}", "--duration=12", "--method=posterior",
                  "--association=known", f"--run={run_id}", f"--out={out}", "--quiet",
                  "--no-dashboard"), capture_output=True, text=True, timeout=180)
    finally:
        assert processes_of(run_id) == []
    assert done.returncode == 0, done.stderr
    simulate(load_scenario(out / "scenario.toml"), tmp_path / "sim", run_id=run_id)

    def table(folder: Path) -> list[dict[str, str]]:
        found = sorted(rows(folder), key=lambda r: (int(r["timestep"]), int(r["robot"])))
        return [{k: v for k, v in r.items() if k not in ("compute_ms", "wait_ms")}
                for r in found]

    got = table(out)
    assert len(got) == 5 * 61 and {r["robot"] for r in got} == {"1", "2", "3", "4", "5"}
    assert sum(int(r["msgs_recv"]) for r in got) > 100  # the agents talked
    assert got == table(tmp_path / "sim")
