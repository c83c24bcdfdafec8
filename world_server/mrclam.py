"""Parser of one run folder of the UTIAS MRCLAM dataset (Leung et al., IJRR 2011).

A run folder holds (whitespace separated, ``#`` header lines, CRLF line ends)::

    Barcodes.dat               subject barcode             subjects 1..N robots, then landmarks
    Landmark_Groundtruth.dat   subject x y x_std y_std     m (Vicon frame)
    RobotN_Groundtruth.dat     time x y theta              s, m, m, rad (Vicon, ~60 Hz)
    RobotN_Odometry.dat        time v omega                s, m/s, rad/s (commanded, body frame)
    RobotN_Measurement.dat     time barcode range bearing  s, -, m, rad (body frame)

Times are Unix seconds shared by every robot. The second column of a measurement is a
*barcode*, not a subject, whatever the file's header says: :meth:`Run.subject_of` maps it
through the run's own ``Barcodes.dat`` (the mapping differs between runs). A few barcodes
appear in no row of ``Barcodes.dat``; they are misreads and map to -1.

Frames: the Vicon frame (x, y in metres, theta in radians counter-clockwise from x), in
which ground truth and landmarks are given. Body frame: x forward, y left; a bearing is
counter-clockwise from the heading.

Every problem with the folder raises :class:`DatasetError` (a
:class:`~common.config.ConfigError`, so the CLI exits with code 2) with one line naming the
file. Parsing uses ``np.loadtxt``: run 6's ~30 MB take about 0.3 s, so nothing is cached.

Pure module: numpy only.
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.config import ConfigError

UNKNOWN = -1
"""Subject of a barcode that is in no row of ``Barcodes.dat``."""


class DatasetError(ConfigError):
    """A missing or malformed dataset file; the one-line message names the file."""


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def load_table(path: Path, columns: int, what: str) -> np.ndarray:
    """The numeric table of one file as (n, columns) float64, read-only.

    ``what`` names the columns in error messages. Raises DatasetError when the file is
    missing, unreadable, not numeric, has another column count, holds non-finite values
    or no rows.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: missing (expected columns: {what})")
    try:
        with warnings.catch_warnings():
            # An empty file is reported below as an error; numpy's warning would only repeat it.
            warnings.simplefilter("ignore", UserWarning)
            a = np.loadtxt(path, comments="#", ndmin=2, dtype=np.float64)
    except ValueError as exc:
        # numpy's message is already specific ("could not convert string 'x' to float64 at
        # row 3, column 2"); keep it, on one line.
        msg = " ".join(str(exc).split())
        raise DatasetError(f"{path}: malformed ({msg}); expected columns: {what}") from None
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read: {exc.strerror}") from None
    if a.shape[0] == 0:
        raise DatasetError(f"{path}: no data rows (expected columns: {what})")
    if a.shape[1] != columns:
        raise DatasetError(f"{path}: {a.shape[1]} columns, expected {columns}: {what}")
    if not np.all(np.isfinite(a)):
        row = int(np.flatnonzero(~np.all(np.isfinite(a), axis=1))[0])
        raise DatasetError(f"{path}: non-finite value in data row {row + 1}")
    return _readonly(a)


def _check_times(path: Path, t: np.ndarray) -> None:
    bad = np.flatnonzero(np.diff(t) < 0)
    if bad.size:
        raise DatasetError(
            f"{path}: time goes backwards at data row {int(bad[0]) + 2} "
            f"({t[bad[0]]:.3f} s then {t[bad[0] + 1]:.3f} s)"
        )


def _integer_column(path: Path, col: np.ndarray, name: str) -> np.ndarray:
    ints = np.rint(col)
    if np.any(np.abs(col - ints) > 1e-9):
        row = int(np.flatnonzero(np.abs(col - ints) > 1e-9)[0])
        raise DatasetError(f"{path}: {name} in data row {row + 1} is not an integer")
    return ints.astype(np.int64)


@dataclass(frozen=True, eq=False)
class RobotLog:
    """One robot's files. ``robot``: its subject number (1-based, as in the file names).

    ``groundtruth``: (n, 4) ``[t s, x m, y m, theta rad]`` Vicon frame.
    ``odometry``: (n, 3) ``[t s, v m/s, omega rad/s]`` commanded, body frame; each record
    holds until the next one.
    ``measurements``: (n, 4) ``[t s, barcode, range m, bearing rad]``, body frame.
    All sorted by time (checked), read-only.
    """

    robot: int
    groundtruth: np.ndarray
    odometry: np.ndarray
    measurements: np.ndarray

    @property
    def barcodes(self) -> np.ndarray:
        """(n,) int64 barcode of every measurement."""
        return self.measurements[:, 1].astype(np.int64)

    def span(self) -> tuple[float, float]:
        """(first, last) time in s where both odometry and ground truth exist."""
        t0 = max(self.groundtruth[0, 0], self.odometry[0, 0])
        t1 = min(self.groundtruth[-1, 0], self.odometry[-1, 0])
        return float(t0), float(t1)


@dataclass(frozen=True, eq=False)
class Run:
    """One parsed run folder.

    ``barcodes``: (S, 2) int64 ``[subject, barcode]`` rows of ``Barcodes.dat``.
    ``landmarks``: (L, 5) ``[subject, x m, y m, x_std m, y_std m]`` sorted by subject
    (Vicon frame). ``robots``: the RobotLogs of subjects 1..N. Robot subjects are
    ``1..N``; landmark subjects are those of ``Landmark_Groundtruth.dat``.
    """

    path: Path
    barcodes: np.ndarray
    landmarks: np.ndarray
    robots: tuple[RobotLog, ...]

    @property
    def robot_count(self) -> int:
        return len(self.robots)

    @property
    def landmark_subjects(self) -> np.ndarray:
        """(L,) int64 landmark subjects in truth-id order (truth id = row index)."""
        return self.landmarks[:, 0].astype(np.int64)

    @property
    def landmark_xy(self) -> np.ndarray:
        """(L, 2) m, landmark positions in the Vicon frame, truth-id order."""
        return self.landmarks[:, 1:3]

    def barcode_of(self, subject: int) -> int:
        """The barcode of ``subject`` (KeyError if it has none)."""
        hit = np.flatnonzero(self.barcodes[:, 0] == subject)
        if hit.size == 0:
            raise KeyError(subject)
        return int(self.barcodes[hit[0], 1])

    def subject_of(self, barcodes: np.ndarray) -> np.ndarray:
        """Subjects (int64) of an array of barcodes; :data:`UNKNOWN` (-1) for misreads."""
        barcodes = np.asarray(barcodes, dtype=np.int64)
        lut = dict(zip(self.barcodes[:, 1].tolist(), self.barcodes[:, 0].tolist(), strict=True))
        return np.array([lut.get(b, UNKNOWN) for b in barcodes.tolist()], dtype=np.int64)

    def truth_id_of(self, subjects: np.ndarray) -> np.ndarray:
        """Landmark truth ids (row of :attr:`landmarks`, int64) of subjects; -1 if none."""
        subjects = np.asarray(subjects, dtype=np.int64)
        lut = {s: i for i, s in enumerate(self.landmark_subjects.tolist())}
        return np.array([lut.get(s, -1) for s in subjects.tolist()], dtype=np.int64)

    def unknown_barcodes(self) -> dict[int, dict[int, int]]:
        """Robot subject -> {barcode: count} of measurements whose barcode is in no row."""
        out: dict[int, dict[int, int]] = {}
        for log in self.robots:
            bc = log.barcodes
            bad = bc[self.subject_of(bc) == UNKNOWN]
            vals, counts = np.unique(bad, return_counts=True)
            out[log.robot] = dict(zip(vals.tolist(), counts.tolist(), strict=True))
        return out

    def span(self) -> tuple[float, float]:
        """(start, end) in Unix s: the common time where every robot has odometry and truth."""
        spans = [r.span() for r in self.robots]
        return max(s[0] for s in spans), min(s[1] for s in spans)


_ROBOT_FILE = re.compile(r"^Robot(\d+)_Groundtruth\.dat$")

BARCODES_COLUMNS = "subject barcode"
LANDMARK_COLUMNS = "subject x[m] y[m] x_std[m] y_std[m]"
GROUNDTRUTH_COLUMNS = "time[s] x[m] y[m] theta[rad]"
ODOMETRY_COLUMNS = "time[s] v[m/s] omega[rad/s]"
MEASUREMENT_COLUMNS = "time[s] barcode range[m] bearing[rad]"


def load_run(path: str | Path) -> Run:
    """Parse an MRCLAM run folder. Raises DatasetError (one line, naming the file)."""
    root = Path(path)
    if not root.is_dir():
        raise DatasetError(f"{root}: not a dataset folder (expected an MRCLAM run folder)")
    numbers = sorted(
        int(m.group(1)) for p in root.iterdir() if (m := _ROBOT_FILE.match(p.name))
    )
    if not numbers:
        raise DatasetError(f"{root}: no RobotN_Groundtruth.dat files (not an MRCLAM run folder)")
    if numbers != list(range(1, len(numbers) + 1)):
        missing = sorted(set(range(1, max(numbers) + 1)) - set(numbers))
        raise DatasetError(f"{root / f'Robot{missing[0]}_Groundtruth.dat'}: missing")

    bpath = root / "Barcodes.dat"
    b = load_table(bpath, 2, BARCODES_COLUMNS)
    barcodes = np.stack(
        [_integer_column(bpath, b[:, 0], "subject"), _integer_column(bpath, b[:, 1], "barcode")],
        axis=1,
    )
    for col, name in ((0, "subject"), (1, "barcode")):
        vals, counts = np.unique(barcodes[:, col], return_counts=True)
        if np.any(counts > 1):
            raise DatasetError(f"{bpath}: {name} {int(vals[counts > 1][0])} appears twice")
    n = len(numbers)
    missing_robot = sorted(set(range(1, n + 1)) - set(barcodes[:, 0].tolist()))
    if missing_robot:
        raise DatasetError(f"{bpath}: no barcode for robot subject {missing_robot[0]}")

    lpath = root / "Landmark_Groundtruth.dat"
    lm = load_table(lpath, 5, LANDMARK_COLUMNS)
    subj = _integer_column(lpath, lm[:, 0], "subject")
    if len(np.unique(subj)) != len(subj):
        raise DatasetError(f"{lpath}: a landmark subject appears twice")
    if np.any(subj <= n):
        raise DatasetError(f"{lpath}: subject {int(subj[subj <= n][0])} is a robot (1..{n})")
    unmapped = sorted(set(subj.tolist()) - set(barcodes[:, 0].tolist()))
    if unmapped:
        raise DatasetError(f"{lpath}: subject {unmapped[0]} has no row in {bpath.name}")
    lm = _readonly(lm[np.argsort(subj, kind="stable")])

    robots = []
    for i in numbers:
        tables = {}
        for kind, cols, what in (
            ("Groundtruth", 4, GROUNDTRUTH_COLUMNS),
            ("Odometry", 3, ODOMETRY_COLUMNS),
            ("Measurement", 4, MEASUREMENT_COLUMNS),
        ):
            p = root / f"Robot{i}_{kind}.dat"
            t = load_table(p, cols, what)
            _check_times(p, t[:, 0])
            if kind == "Measurement":
                _integer_column(p, t[:, 1], "barcode")
                if np.any(t[:, 2] <= 0):
                    row = int(np.flatnonzero(t[:, 2] <= 0)[0])
                    raise DatasetError(f"{p}: range <= 0 m in data row {row + 1}")
            tables[kind] = t
        log = RobotLog(i, tables["Groundtruth"], tables["Odometry"], tables["Measurement"])
        t0, t1 = log.span()
        if t1 <= t0:
            raise DatasetError(
                f"{root / f'Robot{i}_Odometry.dat'}: no time shared with "
                f"Robot{i}_Groundtruth.dat"
            )
        robots.append(log)
    run = Run(root, _readonly(barcodes), lm, tuple(robots))
    t0, t1 = run.span()
    if t1 <= t0:
        raise DatasetError(f"{root}: the robots' odometry and ground truth share no time span")
    return run
