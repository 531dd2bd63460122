"""`fieldloc simulate`: a drive through the synthetic street world (synthetic.py) written as a KITTI-like dataset
folder: scans/000000.laz ... (lidar frame, 0.1 mm scale), poses.txt (exact T_world_lidar, row-major top 3x4, full
float precision), times.txt (i * spacing / speed, seconds) and simulate.json (the arguments, which the bench
records). No unscored.txt, no groundtruth.yaml: the poses are
exact. The folder is written beside DIR under a temporary name and renamed into place when complete."""

import json
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from fieldloc.matching.atomic import atomic_write, atomic_write_text
from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError

LAZ_SCALE = 1e-4  # m: quantisation (at most 0.05 mm an axis) far below the range noise
SIMULATE_FILE = "simulate.json"


def check_arguments(directory: Path, scans: int, spacing: float, speed: float, noise: float, seed: int,
                    yaw: float) -> None:
    """SIMULATE_INVALID naming the first bad argument: scans < 2, spacing or speed <= 0, noise < 0, a non-finite
    value, a negative seed, or DIR existing and not an empty folder."""
    def bad(message: str):
        raise FieldlocError(Code.SIMULATE_INVALID, message)

    for name, value in (("--spacing", spacing), ("--speed", speed), ("--noise", noise), ("--yaw", yaw)):
        if not math.isfinite(value):
            bad(f"{name} {value}: must be a finite number")
    if scans < 2:
        bad(f"--scans {scans}: need at least 2 scans")
    if spacing <= 0:
        bad(f"--spacing {spacing}: must be > 0 (metres between scans)")
    if speed <= 0:
        bad(f"--speed {speed}: must be > 0 (metres per second)")
    if noise < 0:
        bad(f"--noise {noise}: must be >= 0 (range noise sigma, metres)")
    if seed < 0:
        bad(f"--seed {seed}: must be >= 0")
    if directory.exists() and (not directory.is_dir() or any(directory.iterdir())):
        bad(f"DIR {directory}: exists and is not an empty folder (choose a new one)")


def simulated_arguments(root: Path) -> dict | None:
    """The arguments `simulate` wrote into the dataset folder `root` (simulate.json), None for any other folder."""
    path = Path(root) / SIMULATE_FILE
    if not path.is_file():
        return None
    try:
        arguments = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise FieldlocError(Code.DATASET_INVALID, f"{path}: not JSON ({e})") from None
    if not isinstance(arguments, dict):
        raise FieldlocError(Code.DATASET_INVALID, f"{path}: expected an object of simulate's arguments")
    return arguments


def write_laz(path: Path, points: np.ndarray) -> None:
    """(N, 3) points as a LAZ file (point format 0, LAS 1.2, LAZ_SCALE, offset 0; lazrs), atomically."""
    import laspy

    las = laspy.create(point_format=0, file_version="1.2")
    las.header.scales = [LAZ_SCALE] * 3
    las.header.offsets = [0.0, 0.0, 0.0]
    p = np.asarray(points, dtype=np.float64)
    las.x, las.y, las.z = p[:, 0], p[:, 1], p[:, 2]
    with atomic_write(path, "wb") as f:
        las.write(f, do_compress=True, laz_backend=laspy.LazBackend.Lazrs)


def pose_line(T: np.ndarray) -> str:
    """A KITTI poses line with every float at full precision (repr round-trips exactly)."""
    return " ".join(repr(float(v)) for v in np.asarray(T, dtype=np.float64)[:3, :].ravel()) + "\n"


def simulate(directory: str | Path, scans: int = 100, spacing: float = 2.0, speed: float = 10.0,
             noise: float = 0.02, seed: int = 0, yaw: float = 0.0,
             progress: Callable[[Iterable], Iterable] = lambda it: it) -> dict:
    """Write the drive of `scans` poses `spacing` m apart at `speed` m/s through street_world(seed) (rotated by `yaw`
    degrees about z, `noise` m Gaussian range noise) into `directory`; returns a summary. The scans are those of
    synthetic.simulate_dataset(scans, seed, spacing=spacing, noise_sigma=noise, yaw=radians(yaw))."""
    from fieldloc.service.datasets.synthetic import simulate_scan, simulation

    directory = Path(directory)
    check_arguments(directory, scans, spacing, speed, noise, seed, yaw)
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=directory.parent, prefix=f".{directory.name}.", suffix=".tmp"))
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)  # mkdtemp's 0700 would outlive the rename
        (tmp / "scans").mkdir()
        scene, poses, rng = simulation(scans, seed, spacing, math.radians(yaw))
        counts = []
        for i in progress(range(scans)):
            points = simulate_scan(scene, poses[i], noise_sigma=noise, rng=rng)
            write_laz(tmp / "scans" / f"{i:06d}.laz", points)
            counts.append(len(points))
        atomic_write_text(tmp / "poses.txt", "".join(pose_line(T) for T in poses))
        atomic_write_text(tmp / "times.txt", "".join(f"{repr(i * spacing / speed)}\n" for i in range(scans)))
        atomic_write_text(tmp / SIMULATE_FILE, json.dumps({"scans": scans, "spacing": spacing, "speed": speed,
                                                           "noise": noise, "seed": seed, "yaw": yaw}) + "\n")
        if directory.exists():  # an empty folder (checked above): rename replaces it
            directory.rmdir()
        os.replace(tmp, directory)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    path = np.array([T[:3, 3] for T in poses])
    return {"dir": str(directory), "scans": scans, "points_min": min(counts), "points_mean": float(np.mean(counts)),
            "points_max": max(counts), "path_m": float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()),
            "climb_m": float(path[:, 2].max() - path[:, 2].min()), "duration_s": (scans - 1) * spacing / speed}
