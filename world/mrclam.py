"""Reader of the UTIAS MRCLAM datasets (Leung, Halpern, Barfoot, Liu, IJRR 30(8), 2011).

A dataset folder holds ``Barcodes.dat`` (subject, barcode), ``Landmark_Groundtruth.dat``
(subject, x, y, x std, y std) and, for each robot N = 1..5, ``RobotN_Odometry.dat``
(time, forward velocity, angular velocity), ``RobotN_Measurement.dat`` (time, barcode,
range, bearing) and ``RobotN_Groundtruth.dat`` (time, x, y, heading). Times are seconds
of the Unix epoch, distances metres, angles radians. Subjects 1-5 are the robots; the
landmarks are the subjects of ``Landmark_Groundtruth.dat`` (6-20 in every dataset of
the family).

The files are whitespace tables: tabs and spaces, LF or CRLF line ends, trailing and
blank lines, and lines starting with ``#`` (the four header lines) are all accepted.
Measured barcodes map to subjects through ``Barcodes.dat``, which differs between
datasets; a barcode that maps to no robot or landmark is dropped and counted. Any
problem raises ``DatasetError`` with one line naming the folder or the file.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from world.scenario import ScenarioError

ROBOT_SUBJECTS = (1, 2, 3, 4, 5)
BARCODES = "Barcodes.dat"
LANDMARKS = "Landmark_Groundtruth.dat"
ODOMETRY, MEASUREMENT, GROUNDTRUTH = "Odometry", "Measurement", "Groundtruth"


class DatasetError(ScenarioError):
    """A dataset folder that cannot be used; ``str(err)`` is one line naming the folder
    or the file (a ``ScenarioError``, so that callers report both alike)."""


def robot_file(robot: int, kind: str) -> str:
    """The name of robot ``robot``'s file of ``kind`` (ODOMETRY, MEASUREMENT or
    GROUNDTRUTH), e.g. ``Robot3_Odometry.dat``."""
    return f"Robot{robot}_{kind}.dat"


def required_files() -> list[str]:
    """Every file a MRCLAM folder must hold, in the order they are checked."""
    return [BARCODES, LANDMARKS] + [robot_file(r, kind) for r in ROBOT_SUBJECTS
                                    for kind in (ODOMETRY, MEASUREMENT, GROUNDTRUTH)]


def check_folder(folder: Path) -> Path:
    """Raise ``DatasetError`` unless ``folder`` is a folder with every required file.

    -> the folder, resolved
    """
    folder = Path(folder)
    if not folder.is_dir():
        what = "is not a folder" if folder.exists() else "does not exist"
        raise DatasetError(f"MRCLAM folder {folder} {what}")
    for name in required_files():
        if not (folder / name).is_file():
            raise DatasetError(f"MRCLAM folder {folder} has no {name}")
    return folder.resolve()


# --- tables ------------------------------------------------------------------------------


def _first_bad_line(text: str, columns: int) -> str:
    """Where and why a table does not parse: ``line N: ...`` (1-based line numbers)."""
    for number, line in enumerate(text.splitlines(), start=1):
        cells = line.split()
        if not cells or cells[0].startswith("#"):
            continue
        if len(cells) != columns:
            return f"line {number}: expected {columns} numbers, got {len(cells)}"
        for cell in cells:
            try:
                value = float(cell)
            except ValueError:
                return f"line {number}: {cell[:20]!r} is not a number"
            if not np.isfinite(value):
                return f"line {number}: {cell[:20]!r} is not a finite number"
    return "not a table of numbers"


def read_table(path: Path, columns: int) -> np.ndarray:
    """A whitespace table of ``columns`` numbers per line, ``#`` lines skipped.

    -> shape (n, columns) float64 (n may be 0)
    """
    try:
        text = path.read_bytes().decode("latin-1")
    except OSError as err:
        raise DatasetError(f"{path}: cannot read: {err.strerror}") from None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data"
            table = np.loadtxt(text.splitlines(), comments="#", ndmin=2)
    except ValueError:
        raise DatasetError(f"{path}: {_first_bad_line(text, columns)}") from None
    if table.size == 0:
        return np.zeros((0, columns))
    if table.shape[1] != columns or not np.isfinite(table).all():
        raise DatasetError(f"{path}: {_first_bad_line(text, columns)}")
    return table


def _integers(path: Path, values: np.ndarray, what: str) -> np.ndarray:
    """Integer-valued column -> int64; raise ``DatasetError`` naming ``what``."""
    if (values != np.round(values)).any():
        raise DatasetError(f"{path}: {what} must be whole numbers")
    return values.astype(np.int64)


def _by_time(table: np.ndarray) -> np.ndarray:
    """Rows in non-decreasing time (column 0), equal times in file order."""
    if (np.diff(table[:, 0]) >= 0).all():
        return table
    return table[np.argsort(table[:, 0], kind="stable")]


# --- the dataset ---------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class RobotLog:
    """One robot's recordings, each in non-decreasing time.

    odometry : shape (n, 3) time, forward velocity v [m/s], angular velocity w [rad/s]
    meas_time : shape (m,); meas_subject : shape (m,) int64 (a robot or a landmark);
    meas_z : shape (m, 2) range, bearing
    truth : shape (g, 4) time, x, y, heading
    unknown_barcodes : rows dropped per barcode that maps to no robot or landmark
    """

    subject: int
    odometry: np.ndarray
    meas_time: np.ndarray
    meas_subject: np.ndarray
    meas_z: np.ndarray
    truth: np.ndarray
    unknown_barcodes: dict[int, int]


@dataclass(frozen=True, eq=False)
class MrclamData:
    """A MRCLAM dataset as read from its folder.

    robots : each robot's log by subject, ascending
    landmark_subjects : shape (L,) int64 ascending; landmarks, landmark_std : shape (L, 2)
    barcodes : barcode -> subject, as ``Barcodes.dat`` gives it
    """

    folder: Path
    robots: dict[int, RobotLog]
    landmark_subjects: np.ndarray
    landmarks: np.ndarray
    landmark_std: np.ndarray
    barcodes: dict[int, int]

    @property
    def unknown_barcodes(self) -> dict[int, int]:
        """Rows dropped per unknown barcode, over every robot."""
        total: dict[int, int] = {}
        for log in self.robots.values():
            for barcode, n in log.unknown_barcodes.items():
                total[barcode] = total.get(barcode, 0) + n
        return dict(sorted(total.items()))


def read_barcodes(path: Path) -> dict[int, int]:
    """``Barcodes.dat`` -> barcode -> subject; both must be unique."""
    table = read_table(path, 2)
    subjects = _integers(path, table[:, 0], "subjects")
    codes = _integers(path, table[:, 1], "barcodes")
    for values, what in ((subjects, "subject"), (codes, "barcode")):
        unique, counts = np.unique(values, return_counts=True)
        if (counts > 1).any():
            raise DatasetError(f"{path}: {what} {unique[counts > 1][0]} is listed twice")
    return dict(zip(codes.tolist(), subjects.tolist(), strict=True))


def read_landmarks(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``Landmark_Groundtruth.dat`` -> subjects (L,), positions (L, 2), std (L, 2), in
    ascending subject order."""
    table = read_table(path, 5)
    subjects = _integers(path, table[:, 0], "subjects")
    if np.unique(subjects).size != subjects.size:
        raise DatasetError(f"{path}: a landmark subject is listed twice")
    if np.isin(subjects, ROBOT_SUBJECTS).any():
        raise DatasetError(f"{path}: subjects {ROBOT_SUBJECTS[0]}-{ROBOT_SUBJECTS[-1]} are "
                           "robots, not landmarks")
    order = np.argsort(subjects)
    return subjects[order], table[order, 1:3], table[order, 3:5]


def map_barcodes(barcodes: np.ndarray, to_subject: dict[int, int],
                 known: np.ndarray) -> tuple[np.ndarray, dict[int, int]]:
    """Subjects of measured barcodes, -1 where a barcode maps to no subject of ``known``.

    barcodes : shape (m,) int64; known : shape (S,) subject ids
    -> subjects : shape (m,) int64, and the number of rows per unknown barcode
    """
    subjects = np.array([to_subject.get(b, -1) for b in barcodes.tolist()], dtype=np.int64)
    subjects[~np.isin(subjects, known)] = -1
    unknown, counts = np.unique(barcodes[subjects < 0], return_counts=True)
    return subjects, dict(zip(unknown.tolist(), counts.tolist(), strict=True))


def read_robot(folder: Path, robot: int, to_subject: dict[int, int],
               known: np.ndarray) -> RobotLog:
    """Robot ``robot``'s three files; ``known`` are the subjects a measurement may name.

    Odometry and ground truth must have at least one row; measurements may be empty."""
    logs: dict[str, np.ndarray] = {}
    for kind, columns in ((ODOMETRY, 3), (MEASUREMENT, 4), (GROUNDTRUTH, 4)):
        path = folder / robot_file(robot, kind)
        table = _by_time(read_table(path, columns))
        if kind != MEASUREMENT and table.shape[0] == 0:
            raise DatasetError(f"{path}: no data rows")
        logs[kind] = table
    path = folder / robot_file(robot, MEASUREMENT)
    meas = logs[MEASUREMENT]
    subjects, unknown = map_barcodes(_integers(path, meas[:, 1], "barcodes"), to_subject,
                                     known)
    keep = subjects >= 0
    return RobotLog(subject=robot, odometry=logs[ODOMETRY], meas_time=meas[keep, 0],
                    meas_subject=subjects[keep], meas_z=meas[keep, 2:4],
                    truth=logs[GROUNDTRUTH], unknown_barcodes=unknown)


def load_mrclam(folder: Path | str) -> MrclamData:
    """Read a MRCLAM dataset folder (see the module docstring).

    Raises ``DatasetError`` for a missing folder or file (naming it) and for a file
    that is not a table of the right shape (naming the file and line).
    """
    folder = check_folder(Path(folder))
    to_subject = read_barcodes(folder / BARCODES)
    subjects, landmarks, std = read_landmarks(folder / LANDMARKS)
    known = np.concatenate([np.array(ROBOT_SUBJECTS, dtype=np.int64), subjects])
    robots = {r: read_robot(folder, r, to_subject, known) for r in ROBOT_SUBJECTS}
    return MrclamData(folder=folder, robots=robots, landmark_subjects=subjects,
                      landmarks=landmarks, landmark_std=std, barcodes=to_subject)
