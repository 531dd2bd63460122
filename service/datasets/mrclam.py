"""Reader of MRCLAM-format logs (UTIAS Multi-Robot Cooperative Localization and Mapping), zipped or unzipped.

A log folder holds `Barcodes.dat`, `Landmark_Groundtruth.dat`, `RobotN_Odometry.dat`, `RobotN_Measurement.dat` and
`RobotN_Groundtruth.dat` (time, x, y, heading[, valid]), directly, in subfolders or inside .zip files in it.
Measurements carry barcodes; Barcodes.dat maps them to subjects (1-5 robots, 6+ landmarks).
"""

import io
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fieldloc.landmarks.landmark_map import LandmarkMap, make_landmark_map
from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.motion import integrate_velocity, normalize_angle

_NAMES = re.compile(r"(Barcodes|Landmark_Groundtruth|Robot\d+_(Odometry|Measurement|Groundtruth))\.dat$")


@dataclass
class RobotLog:
    odometry: np.ndarray  # (N, 3) time, v m/s, w rad/s; each command holds until the next row
    measurements: np.ndarray  # (M, 4) time, barcode, range m, bearing rad
    groundtruth: np.ndarray  # (G, 5) time, x, y, heading, valid (1/0)


@dataclass
class MrclamLog:
    root: Path
    barcodes: dict[int, int]  # barcode -> subject
    landmarks: LandmarkMap  # subjects 6+ as ids "6".."20"
    robots: dict[int, RobotLog]

    def subject(self, barcode: int) -> int | None:
        return self.barcodes.get(int(barcode))


def _read_files(root: Path) -> dict[str, str]:
    """File name -> text of every MRCLAM .dat under `root`, from the folder tree and from the .zip files in it."""
    texts: dict[str, str] = {}
    for path in sorted(root.rglob("*")):
        if path.is_file() and _NAMES.search(path.name):
            texts[path.name] = path.read_text()
        elif path.is_file() and path.suffix == ".zip":
            try:
                with zipfile.ZipFile(path) as z:
                    for info in z.infolist():
                        name = Path(info.filename).name
                        if _NAMES.search(name) and name not in texts:
                            texts[name] = z.read(info).decode()
            except zipfile.BadZipFile as e:
                raise FieldlocError(Code.DATASET_INVALID, f"{path}: not a readable zip ({e})") from None
    return texts


def _table(texts: dict[str, str], name: str, root: Path, columns: tuple[int, ...]) -> np.ndarray:
    if name not in texts:
        raise FieldlocError(Code.DATASET_INVALID, f"{root}: {name} not found (folder or .zip inside it)")
    try:
        table = np.loadtxt(io.StringIO(texts[name]), comments="#", ndmin=2)
    except ValueError as e:
        raise FieldlocError(Code.DATASET_INVALID, f"{root}/{name}: {e}") from None
    if table.shape[1] not in columns:
        raise FieldlocError(Code.DATASET_INVALID, f"{root}/{name}: {table.shape[1]} columns, expected {columns}")
    return table


def open_mrclam(root: str | Path) -> MrclamLog:
    """Read a whole MRCLAM log; a missing or malformed file is a DATASET_INVALID error naming it."""
    root = Path(root)
    if not root.is_dir():
        raise FieldlocError(Code.DATASET_INVALID, f"{root}: not a folder")
    texts = _read_files(root)
    barcodes = {int(b): int(s) for s, b in _table(texts, "Barcodes.dat", root, (2,))}
    marks = _table(texts, "Landmark_Groundtruth.dat", root, (3, 5))
    sigma = np.hypot(marks[:, 3], marks[:, 4]) / np.sqrt(2) if marks.shape[1] == 5 else np.zeros(len(marks))
    landmarks = make_landmark_map([(str(int(s)), [x, y], e) for (s, x, y), e in zip(marks[:, :3], sigma)],
                                  f"{root}/Landmark_Groundtruth.dat")
    robots = {}
    for n in sorted(int(m.group(1)) for m in (re.match(r"Robot(\d+)_Odometry\.dat", k) for k in texts) if m):
        gt = _table(texts, f"Robot{n}_Groundtruth.dat", root, (4, 5))
        if gt.shape[1] == 4:
            gt = np.column_stack([gt, np.ones(len(gt))])
        robots[n] = RobotLog(_table(texts, f"Robot{n}_Odometry.dat", root, (3,)),
                             _table(texts, f"Robot{n}_Measurement.dat", root, (4,)), gt)
        for what, table in (("Odometry", robots[n].odometry), ("Measurement", robots[n].measurements),
                            ("Groundtruth", gt)):
            if len(table) == 0 or np.any(np.diff(table[:, 0]) < 0):
                raise FieldlocError(Code.DATASET_INVALID, f"{root}/Robot{n}_{what}.dat: empty or times not sorted")
    if not robots:
        raise FieldlocError(Code.DATASET_INVALID, f"{root}: no RobotN_Odometry.dat found")
    return MrclamLog(root, barcodes, landmarks, robots)


def groundtruth_at(gt: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth (K, 3) x, y, heading at `times`, linearly interpolated (heading on the circle), and a mask of
    the valid instants: inside the record with both neighbouring rows valid."""
    times = np.asarray(times, dtype=np.float64)
    j = np.clip(np.searchsorted(gt[:, 0], times, side="right"), 1, len(gt) - 1)
    t0, t1 = gt[j - 1, 0], gt[j, 0]
    f = np.clip((times - t0) / np.maximum(t1 - t0, 1e-12), 0.0, 1.0)[:, None]
    xy = gt[j - 1, 1:3] * (1 - f) + gt[j, 1:3] * f
    dh = normalize_angle(gt[j, 3] - gt[j - 1, 3])
    heading = normalize_angle(gt[j - 1, 3] + f[:, 0] * dh)
    valid = (times >= gt[0, 0]) & (times <= gt[-1, 0]) & (gt[j - 1, 4] > 0) & (gt[j, 4] > 0)
    return np.column_stack([xy, heading]), valid


@dataclass
class MotionWindows:
    """Consecutive windows of one robot at valid ground truth: dead-reckoning and true poses at each window's start
    and end, the interval and the mean commands over it."""

    odo_prev: np.ndarray
    odo: np.ndarray
    gt_prev: np.ndarray
    gt: np.ndarray
    dt: np.ndarray
    v: np.ndarray
    w: np.ndarray


def motion_windows(robot: RobotLog, window: float = 1.0, scale: tuple[float, float] = (1.0, 1.0)) -> MotionWindows:
    """`window`-second windows over the robot's run, dead reckoning with commands times `scale`."""
    t = np.arange(robot.odometry[0, 0], robot.odometry[-1, 0], window)
    odo = integrate_velocity(robot.odometry, np.zeros(3), t, scale)
    gt, valid = groundtruth_at(robot.groundtruth, t)
    keep = valid[:-1] & valid[1:]
    # time-weighted mean command over each window: the integral of the piecewise-constant commands
    c = robot.odometry
    seg = np.diff(np.append(c[:, 0], c[-1, 0]))
    area = np.column_stack([np.concatenate([[0.0], np.cumsum(c[:, k] * seg)]) for k in (1, 2)])
    j = np.clip(np.searchsorted(c[:, 0], t, side="right") - 1, 0, len(c) - 1)
    integral = area[j] + (t - c[j, 0])[:, None] * c[j, 1:3]
    mean = np.diff(integral, axis=0) / window * np.asarray(scale)
    return MotionWindows(odo[:-1][keep], odo[1:][keep], gt[:-1][keep], gt[1:][keep], np.full(keep.sum(), window),
                         mean[keep, 0], mean[keep, 1])


def sighting_errors(log: MrclamLog, n: int, max_range_error: float = 1.0, max_bearing_error: float = 0.3):
    """Errors of robot n's landmark sightings against the ground truth at valid instants, as published (gross
    mislabels removed by the thresholds): (times, landmark ids, range errors m, bearing errors rad, ranges m,
    measured bearings rad)."""
    m = log.robots[n].measurements
    ids = np.array([log.subject(b) or 0 for b in m[:, 1]])
    rows = np.array([log.landmarks.index(str(i)) if i >= 6 else None for i in ids], dtype=object)
    known = np.array([r is not None for r in rows])
    m, ids, rows = m[known], ids[known], rows[known].astype(int)
    pose, valid = groundtruth_at(log.robots[n].groundtruth, m[:, 0])
    d = log.landmarks.positions[rows, :2] - pose[:, :2]
    range_error = m[:, 2] - np.hypot(d[:, 0], d[:, 1])
    bearing_error = normalize_angle(m[:, 3] - (np.arctan2(d[:, 1], d[:, 0]) - pose[:, 2]))
    keep = valid & (np.abs(range_error) < max_range_error) & (np.abs(bearing_error) < max_bearing_error)
    return m[keep, 0], ids[keep], range_error[keep], bearing_error[keep], m[keep, 2], m[keep, 3]
