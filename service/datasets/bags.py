"""ROS bags as datasets: the sensor_msgs/PointCloud2 messages of one topic, each a scan, read with rosbags.

Accepted: a ROS 1 bag (`.bag`), a ROS 2 bag (a folder with metadata.yaml, sqlite3 or mcap storage), or a bare
`.mcap` or `.db3` file (rosbags 0.11 reads those without a metadata.yaml; a `.db3` without message definitions is
decoded with the ROS 2 Humble types).

- Topic: the only PointCloud2 topic of the bag, or the one named; several and none named is BAG_TOPIC, listing them.
- Index: opening reads the topic once, keeping each message's header stamp (a zero stamp falls back to the bag's
  receive time) and receive time; `scan(i)` reads message i alone, found by its receive time, so any order of
  access is cheap and nothing is held in memory (a KITTI scan is ~2 MB a message).
- Points: x, y, z of every point, float32, NaN rows kept so that `scan_times(i)` lines up with them (clean_and_crop
  drops them). `scan_times(i)` is the per-point time field (`t`, `timestamp` or `time`, kiss-icp's names) scaled
  to [0, 1], or None without one. Decoding is kiss-icp's PointCloud2 reader.
- Ground truth, T_world_lidar per scan (poses of the lidar frame itself: no extrinsic is applied):
  a TUM file (`stamp x y z qx qy qz qw` a line, '#' comments), each scan taking the pose of the nearest stamp within
  0.01 s (evo's association; no interpolation). A scan without one is GROUNDTRUTH_UNMATCHED, naming its stamp: no
  pose is made up, and none is left out, because the map and the scores need every scan's pose. Or a KITTI poses
  file (12 floats a line), one pose per scan in bag order; a count that differs is POSES_MISMATCH.
- A bag that rosbags cannot read (missing, truncated, corrupt, not a bag) is BAG_INVALID, naming it.
"""

import hashlib
import sqlite3
import struct
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
from kiss_icp.tools.point_cloud2 import read_points
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag1 import ReaderError as Rosbag1Error
from rosbags.rosbag2 import ReaderError as Rosbag2Error
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation

from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.service.datasets.kitti import read_kitti_poses

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
BAG_SUFFIXES = (".bag", ".mcap", ".db3")
TIME_FIELDS = ("t", "timestamp", "time")  # the per-point time fields kiss-icp's read_point_cloud looks for
TUM_TOLERANCE = 0.01  # s, as evo's associate_trajectories
# rosbags reports a damaged file with its own errors, and some damaged ROS 1 records with a bare assert
READ_ERRORS = (AnyReaderError, Rosbag1Error, Rosbag2Error, SerdeError, AssertionError, sqlite3.Error, OSError,
               EOFError, struct.error, ValueError)


@contextmanager
def _bag_errors(name: str) -> Iterator[None]:
    """Turn rosbags' read errors into BAG_INVALID naming the bag (or scan)."""
    try:
        yield
    except READ_ERRORS as e:
        raise FieldlocError(Code.BAG_INVALID, f"{name}: unreadable bag ({str(e) or type(e).__name__})") from None


def is_bag(path: Path) -> bool:
    """A `.bag`, `.mcap` or `.db3` path, or a folder holding a rosbag2 metadata.yaml."""
    return path.suffix.lower() in BAG_SUFFIXES or (path.is_dir() and (path / "metadata.yaml").is_file())


def _open_reader(path: Path) -> AnyReader:
    with _bag_errors(str(path)):
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    return reader


def cloud_points(msg, name: str) -> tuple[np.ndarray, np.ndarray | None]:
    """x, y, z (N, 3) float32 of a PointCloud2 (NaN rows kept), and its per-point times (N,) scaled to [0, 1]
    (None without a time field, or when all are equal)."""
    names = [f.name for f in msg.fields]
    if not {"x", "y", "z"} <= set(names):
        raise FieldlocError(Code.BAG_INVALID, f"{name}: PointCloud2 fields {names}, expected x, y and z")
    time_field = next((n for n in names if n in TIME_FIELDS), None)
    try:
        cloud = read_points(msg, ["x", "y", "z"] + ([time_field] if time_field else []))
    except (ValueError, TypeError, AssertionError) as e:
        raise FieldlocError(Code.BAG_INVALID,
                            f"{name}: undecodable PointCloud2 ({str(e) or type(e).__name__})") from None
    points = np.column_stack([cloud["x"], cloud["y"], cloud["z"]]).astype(np.float32)
    if time_field is None or len(points) == 0:
        return points, None
    t = cloud[time_field].astype(np.float64)
    span = np.ptp(t)
    return points, ((t - t.min()) / span if span > 0 else None)


@dataclass
class BagDataset:
    """The PointCloud2 messages of one topic of a bag, read lazily by index; T_world_lidar per scan with ground
    truth. The interface of dataset.Dataset: root, poses, times, unscored, len, scan, stamp, name, scan_times."""

    root: Path
    topic: str
    times: np.ndarray  # (K,) header stamps, s
    receive_ns: np.ndarray  # (K,) int64 the bag's receive time of each message: the key to read it again
    ordinal: np.ndarray  # (K,) position among the topic's messages of the same receive time
    poses: list[np.ndarray] | None = None
    unscored: set[int] = field(default_factory=set)
    cache_key: str = ""  # what a generated map is keyed by: the bag, the topic and the ground truth's content
    _reader: AnyReader | None = field(default=None, repr=False, compare=False)
    _last: tuple | None = field(default=None, repr=False, compare=False)  # (i, points, times): scan then scan_times

    def __len__(self) -> int:
        return len(self.times)

    def stamp(self, i: int) -> float:
        """Header stamp of scan i in seconds."""
        return float(self.times[i])

    def name(self, i: int) -> str:
        """The scan's name, BAGPATH:TOPIC#k (k its index in the topic)."""
        return f"{self.root}:{self.topic}#{range(len(self))[i]}"

    def scan(self, i: int) -> np.ndarray:
        """Raw points (N, 3) float32 of scan i in the lidar frame (NaN rows kept)."""
        return self._decoded(i)[0]

    def scan_times(self, i: int) -> np.ndarray | None:
        """Per-point times (N,) of scan i in [0, 1] (first to last point), or None when the cloud has none."""
        return self._decoded(i)[1]

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    def __getstate__(self) -> dict:
        # an open reader holds files and a sqlite connection: a copy in another process opens its own
        return {**self.__dict__, "_reader": None, "_last": None}

    def _decoded(self, i: int) -> tuple:
        i = range(len(self))[i]  # negative indices as a list's; out of range is IndexError
        if self._last is None or self._last[0] != i:
            self._last = (i, *cloud_points(self._message(i), self.name(i)))
        return self._last[1:]

    def _message(self, i: int):
        if self._reader is None:
            self._reader = _open_reader(self.root)
        reader = self._reader
        connections = [c for c in reader.connections if c.topic == self.topic]
        t = int(self.receive_ns[i])
        with _bag_errors(self.name(i)):
            same_time = reader.messages(connections=connections, start=t, stop=t + 1)
            for k, (connection, _, raw) in enumerate(same_time):
                if k == self.ordinal[i]:
                    return reader.deserialize(raw, connection.msgtype)
        raise FieldlocError(Code.BAG_INVALID, f"{self.name(i)}: message not found at receive time {t} ns")


def open_bag(path: str | Path, topic: str | None = None, groundtruth: str | Path | None = None) -> BagDataset:
    """Open a bag's PointCloud2 `topic` (the only one when None) as a dataset, with poses from a TUM or KITTI
    `groundtruth` file when given; see the module docstring for the rules."""
    path = Path(path)
    if not path.exists():
        raise FieldlocError(Code.BAG_INVALID, f"{path}: no such bag file or folder")
    reader = _open_reader(path)
    try:
        topic = _choose_topic(path, reader, topic)
        connections = [c for c in reader.connections if c.topic == topic]
        stamps, receive = [], []
        with _bag_errors(str(path)):
            for connection, receive_ns, raw in reader.messages(connections=connections):
                stamp = reader.deserialize(raw, connection.msgtype).header.stamp
                stamps.append(stamp.sec + 1e-9 * stamp.nanosec)
                receive.append(receive_ns)
    except BaseException:
        reader.close()
        raise
    if not stamps:
        reader.close()
        raise FieldlocError(Code.DATASET_EMPTY, f"{path}: topic {topic} has no messages")
    receive_ns = np.array(receive, dtype=np.int64)  # in receive-time order, as rosbags yields them
    times = np.where(np.array(stamps) == 0.0, 1e-9 * receive_ns, np.array(stamps))
    ordinal = np.arange(len(receive_ns)) - np.searchsorted(receive_ns, receive_ns)
    ds = BagDataset(path, topic, times, receive_ns, ordinal, _reader=reader)
    ds.cache_key = f"{path.resolve()}|{topic}"
    if groundtruth is not None:
        try:
            ds.poses = read_groundtruth(groundtruth, times)
        except FieldlocError:
            ds.close()
            raise
        ds.cache_key += "|" + hashlib.sha256(Path(groundtruth).read_bytes()).hexdigest()[:16]
    return ds


def _choose_topic(path: Path, reader: AnyReader, topic: str | None) -> str:
    clouds = sorted(t for t, info in reader.topics.items() if info.msgtype == POINTCLOUD2)
    listed = ", ".join(clouds) if clouds else "none"
    if topic is None:
        if len(clouds) == 1:
            return clouds[0]
        if not clouds:
            others = ", ".join(sorted(reader.topics)) or "none"
            raise FieldlocError(Code.BAG_TOPIC, f"{path}: no {POINTCLOUD2} topic (topics: {others})")
        raise FieldlocError(Code.BAG_TOPIC, f"{path}: several {POINTCLOUD2} topics, name one: {listed}")
    if topic not in clouds:
        what = f"is {reader.topics[topic].msgtype}" if topic in reader.topics else "does not exist"
        raise FieldlocError(Code.BAG_TOPIC, f"{path}: topic {topic} {what}; {POINTCLOUD2} topics: {listed}")
    return topic


def nearest_stamps(reference: np.ndarray, stamps: np.ndarray) -> np.ndarray:
    """Index (K,) into sorted `reference` (M,) of the stamp nearest each of `stamps` (K,), the earlier on a tie."""
    after = np.searchsorted(reference, stamps).clip(0, len(reference) - 1)
    before = (after - 1).clip(0)
    return np.where(np.abs(reference[before] - stamps) <= np.abs(reference[after] - stamps), before, after)


def read_tum(path: Path, lines: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Stamps (M,) s and poses (M, 4, 4) of a TUM file's data `lines`, sorted by stamp."""
    try:
        rows = np.loadtxt(lines, dtype=np.float64, ndmin=2)
    except ValueError as e:
        raise FieldlocError(Code.GROUNDTRUTH_INVALID, f"{path}: {e}") from None
    if rows.shape[1] != 8 or not np.isfinite(rows).all():
        raise FieldlocError(Code.GROUNDTRUTH_INVALID, f"{path}: expected 8 finite numbers a line "
                                                      "(stamp x y z qx qy qz qw)")
    norms = np.linalg.norm(rows[:, 4:], axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > 1e-3)
    if len(bad):
        raise FieldlocError(Code.GROUNDTRUTH_INVALID, f"{path}: quaternion norm {norms[bad[0]]:.6g} at stamp "
                                                      f"{rows[bad[0], 0]:.6f}, expected 1")
    rows = rows[np.argsort(rows[:, 0], kind="stable")]
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(rows[:, 4:]).as_matrix()  # TUM and scipy both order qx qy qz qw
    poses[:, :3, 3] = rows[:, 1:4]
    return rows[:, 0], poses


def read_groundtruth(path: str | Path, stamps: np.ndarray, tolerance: float = TUM_TOLERANCE) -> list[np.ndarray]:
    """T_world_lidar per scan of `stamps` (K,) s: from a TUM file by nearest stamp within `tolerance` s, or from a
    KITTI poses file by line; told apart by the first data line's column count (8 or 12)."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise FieldlocError(Code.GROUNDTRUTH_INVALID, f"{path}: {e}") from None
    lines = [line for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#")]
    if not lines:
        raise FieldlocError(Code.GROUNDTRUTH_INVALID, f"{path}: no poses")
    columns = len(lines[0].split())
    if columns == 12:
        poses = read_kitti_poses(path)
        if len(poses) != len(stamps):
            raise FieldlocError(Code.POSES_MISMATCH, f"{path}: {len(poses)} poses for {len(stamps)} scans")
        return poses
    if columns != 8:
        raise FieldlocError(Code.GROUNDTRUTH_INVALID, f"{path}: {columns} columns, expected 8 (TUM) or 12 (KITTI)")
    reference, poses = read_tum(path, lines)
    nearest = nearest_stamps(reference, stamps)
    unmatched = np.flatnonzero(np.abs(reference[nearest] - stamps) > tolerance)
    if len(unmatched):
        k = unmatched[0]
        raise FieldlocError(Code.GROUNDTRUTH_UNMATCHED, f"{path}: no pose within {tolerance} s of scan {k} (stamp "
                            f"{stamps[k]:.6f}; {len(unmatched)} of {len(stamps)} scans unmatched; TUM stamps "
                            f"{reference[0]:.6f}..{reference[-1]:.6f})")
    return list(poses[nearest])
