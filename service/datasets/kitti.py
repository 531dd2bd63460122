"""Dataset folders: KITTI-like (scans/ one cloud a file, optional poses.txt, times.txt, unscored.txt,
groundtruth.yaml) and the KITTI odometry layout (sequences/NN/velodyne/*.bin, times.txt, calib.txt, and poses/NN.txt
beside sequences/; a groundtruth.yaml in the sequence folder).
ROS 1/2 bags and MCAP files open through the same `open_dataset`; bags.py reads them."""

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import yaml
from tqdm import tqdm

from fieldloc.matching.cloud import SUFFIXES, read_points, write_pcd
from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.fieldcache import generated_map_file
from fieldloc.matching.maps import merge_scans
from fieldloc.service.config import Config

if TYPE_CHECKING:
    from fieldloc.service.datasets.bags import BagDataset


@dataclass
class Dataset:
    """A KITTI-like folder: scan files sorted by name, T_world_lidar per scan when poses.txt exists."""

    root: Path
    scan_files: list[Path]
    poses: list[np.ndarray] | None
    times: np.ndarray | None
    unscored: set[int] = field(default_factory=set)
    # (sigma_trans_m, sigma_rot_deg) per axis of the ground truth's noise (groundtruth.yaml); None: exact poses
    gt_sigma: tuple[float, float] | None = None

    def __len__(self) -> int:
        return len(self.scan_files)

    def scan(self, i: int) -> np.ndarray:
        """Raw points (N, 3) float32 of scan i in the lidar frame."""
        return read_points(self.scan_files[i]).astype(np.float32)

    def stamp(self, i: int) -> float:
        """Time stamp of scan i in seconds (0.1 s a scan when there is no times.txt)."""
        return float(self.times[i]) if self.times is not None else 0.1 * i

    def name(self, i: int) -> str:
        """The scan's name: its file path."""
        return str(self.scan_files[i])

    def scan_times(self, i: int) -> np.ndarray | None:
        """Per-point times of scan i: none, the scan files hold none."""
        return None

    @property
    def cache_key(self) -> str:
        """What a map generated from this dataset is keyed by (with the scan count): the folder."""
        return str(self.root.resolve())


def read_kitti_poses(path: Path) -> list[np.ndarray]:
    """Poses of a KITTI poses file: one line of 12 floats (row-major top 3x4) per pose."""
    poses = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            values = [float(v) for v in line.split()]
        except ValueError:
            values = []
        if len(values) != 12 or not np.all(np.isfinite(values)):
            raise FieldlocError(Code.POSES_INVALID, f"{path}:{n}: expected 12 finite numbers")
        T = np.eye(4)
        T[:3, :] = np.reshape(values, (3, 4))
        poses.append(T)
    return poses


GROUNDTRUTH_FILE = "groundtruth.yaml"
GROUNDTRUTH_KEYS = ("sigma_trans_m", "sigma_rot_deg")


def read_groundtruth_noise(path: Path) -> tuple[float, float]:
    """(sigma_trans_m, sigma_rot_deg) of a groundtruth.yaml `{sigma_trans_m: float, sigma_rot_deg: float}`: the
    per-axis standard deviations of the ground-truth poses' noise. Both keys, no others, finite numbers >= 0;
    anything else (unreadable, not YAML, not a mapping) is a FieldlocError GROUNDTRUTH_INVALID naming the file."""
    def bad(why: str) -> FieldlocError:
        return FieldlocError(Code.GROUNDTRUTH_INVALID, f"{path}: {why}")

    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, UnicodeDecodeError) as e:
        raise bad(f"unreadable ({type(e).__name__}: {e})") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise bad(f"not valid YAML{where}") from None
    if not isinstance(data, dict):
        raise bad("expected a mapping {sigma_trans_m: float, sigma_rot_deg: float}")
    unknown = sorted(str(k) for k in data if k not in GROUNDTRUTH_KEYS)
    if unknown:
        raise bad(f"unknown key {unknown[0]!r} (expected {', '.join(GROUNDTRUTH_KEYS)})")
    values = []
    for key in GROUNDTRUTH_KEYS:
        if key not in data:
            raise bad(f"missing key {key!r}")
        v = data[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise bad(f"{key}: expected a number, got {v!r}")
        if not np.isfinite(v) or v < 0:
            raise bad(f"{key}: expected a finite number >= 0, got {v!r}")
        values.append(float(v))
    return values[0], values[1]


def write_kitti_poses(path: Path, poses: list[np.ndarray]) -> None:
    """Write poses as KITTI lines (row-major top 3x4), atomically."""
    from fieldloc.matching.atomic import atomic_write_text

    atomic_write_text(path, "".join(" ".join(f"{v:.9g}" for v in T[:3, :].ravel()) + "\n" for T in poses))


def read_kitti_calib_tr(path: Path) -> np.ndarray:
    """Tr (4, 4) of a KITTI odometry calib.txt: the velodyne-to-camera-0 transform, T_cam0_velo."""
    for line in path.read_text().splitlines():
        if line.startswith("Tr:"):
            try:
                values = [float(v) for v in line[3:].split()]
            except ValueError:
                break
            if len(values) == 12 and np.all(np.isfinite(values)):
                T = np.eye(4)
                T[:3, :] = np.reshape(values, (3, 4))
                return T
            break
    raise FieldlocError(Code.CALIB_INVALID, f"{path}: no line 'Tr:' with 12 finite numbers")


def _kitti_odometry_poses(root: Path, path: Path) -> list[np.ndarray] | None:
    """A KITTI odometry sequence's ground truth as T_world_lidar: poses/NN.txt (camera 0 poses) moved to the
    velodyne with calib.txt's Tr, inv(Tr) T_cam0(0)_cam0(k) Tr, as KISS-ICP's dataloader does."""
    if not path.is_file():
        return None
    calib = root / "calib.txt"
    if not calib.is_file():
        raise FieldlocError(Code.CALIB_INVALID, f"{calib}: needed to move {path} to the velodyne frame")
    Tr = read_kitti_calib_tr(calib)
    Tr_inv = np.linalg.inv(Tr)
    return [Tr_inv @ T @ Tr for T in read_kitti_poses(path)]


def is_dataset(path: Path) -> bool:
    """Whether `path` looks like a dataset open_dataset reads: a folder with scans/ or velodyne/, or a bag."""
    from fieldloc.service.datasets.bags import is_bag

    return is_bag(path) or (path / "scans").is_dir() or (path / "velodyne").is_dir()


def open_dataset(root: str | Path, topic: str | None = None,
                 groundtruth: str | Path | None = None) -> "Dataset | BagDataset":
    """Open a KITTI-like folder, or a KITTI odometry sequence folder (with velodyne/); a poses or times file whose
    line count differs from the scans is an error. A .bag, .mcap, .db3 or rosbag2 folder opens as a bag: its
    PointCloud2 `topic`, poses from a TUM or KITTI `groundtruth` file (bags.py)."""
    root = Path(root)
    from fieldloc.service.datasets.bags import is_bag, open_bag  # bags.py imports this module

    if is_bag(root):
        return open_bag(root, topic, groundtruth)
    if topic is not None or groundtruth is not None:
        raise FieldlocError(Code.DATASET_OPTION, f"{root}: a topic and a groundtruth file apply to bags only "
                                                 "(a folder's ground truth is its poses.txt)")
    odometry_layout = (root / "velodyne").is_dir() and not (root / "scans").is_dir()
    scan_dir = root / ("velodyne" if odometry_layout else "scans")
    if not scan_dir.is_dir():
        raise FieldlocError(Code.DATASET_INVALID, f"{root}: no scans/ folder (or velodyne/ of a KITTI sequence)")
    files = sorted(p for p in scan_dir.iterdir() if p.suffix.lower() in SUFFIXES)
    if not files:
        raise FieldlocError(Code.DATASET_EMPTY, f"{scan_dir}: no scan files ({', '.join(SUFFIXES)})")
    if odometry_layout:
        poses_file = root.parent.parent / "poses" / f"{root.name}.txt"
        poses = _kitti_odometry_poses(root, poses_file)
    else:
        poses_file = root / "poses.txt"
        poses = read_kitti_poses(poses_file) if poses_file.is_file() else None
    if poses is not None and len(poses) != len(files):
        raise FieldlocError(Code.POSES_MISMATCH, f"{poses_file}: {len(poses)} poses for {len(files)} scans")
    times = None
    if (root / "times.txt").is_file():
        try:
            times = np.loadtxt(root / "times.txt", dtype=np.float64, ndmin=1)
        except ValueError as e:
            raise FieldlocError(Code.TIMES_INVALID, f"{root / 'times.txt'}: {e}") from None
        if len(times) != len(files):
            raise FieldlocError(Code.TIMES_MISMATCH,
                                f"{root / 'times.txt'}: {len(times)} stamps for {len(files)} scans")
    unscored = set()
    if (root / "unscored.txt").is_file():
        unscored = {int(v) for v in (root / "unscored.txt").read_text().split()}
    gt_file = root / GROUNDTRUTH_FILE
    gt_sigma = read_groundtruth_noise(gt_file) if gt_file.exists() else None
    return Dataset(root, files, poses, times, unscored, gt_sigma)


def dataset_map(ds: "Dataset | BagDataset", indices: range, voxel: float, min_range: float, max_range: float,
                progress: bool = True) -> np.ndarray:
    """Merge the scans `indices` of a dataset with their poses, each cropped to [min_range, max_range] m, voxelised."""
    if ds.poses is None:
        raise FieldlocError(Code.POSES_MISSING, f"{ds.root}: a map needs poses (poses.txt; a bag's groundtruth file)")
    scans = ((ds.scan(i), ds.poses[i]) for i in tqdm(indices, desc="merging scans", disable=not progress))
    return merge_scans(scans, voxel, min_range, max_range)


def even_scans_map(ds: "Dataset | BagDataset", config: Config) -> Path:
    """The map of a dataset's even scans, built once into FIELDLOC_CACHE (the demo's and bench-service's map)."""
    pre = config.preprocess
    map_path = generated_map_file("demo", ds.cache_key, len(ds), config.map.voxel, pre.min_range, pre.max_range)
    if not map_path.is_file():
        write_pcd(map_path, dataset_map(ds, range(0, len(ds), 2), config.map.voxel, pre.min_range, pre.max_range))
    return map_path
