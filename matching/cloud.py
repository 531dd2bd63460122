"""Point-cloud files: read .las/.laz (laspy), .pcd/.ply (open3d), KITTI .bin; write .pcd atomically."""

import os
from pathlib import Path

import numpy as np

from .atomic import atomic_write
from .codes import Code
from .errors import FieldlocError

SUFFIXES = (".las", ".laz", ".pcd", ".ply", ".bin")


def read_points(path: str | Path) -> np.ndarray:
    """(N, 3) float64 points of a cloud file, in the file's own frame; unreadable or truncated is CLOUD_UNREADABLE."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise FieldlocError(Code.CLOUD_FORMAT, f"{path}: unknown point-cloud format (use {', '.join(SUFFIXES)})")
    if not path.is_file():
        raise FieldlocError(Code.CLOUD_UNREADABLE, f"{path}: no such file")
    try:
        if suffix in (".las", ".laz"):
            import laspy

            points = np.asarray(laspy.read(path).xyz, dtype=np.float64)
        elif suffix == ".bin":
            raw = np.fromfile(path, dtype=np.float32)
            if raw.size % 4:
                raise ValueError(f"size {raw.size * 4} bytes is not a whole number of (x, y, z, i) float32 records")
            points = raw.reshape(-1, 4)[:, :3].astype(np.float64)
        else:
            points = _read_open3d(path)
    except FieldlocError:
        raise
    except Exception as e:  # laspy and open3d raise many kinds; all mean the same to a user
        raise FieldlocError(Code.CLOUD_UNREADABLE, f"{path}: {e}") from None
    return points


def _read_open3d(path: Path) -> np.ndarray:
    from .o3d import o3d

    if path.suffix.lower() == ".pcd":
        _check_pcd(path)
    cloud = o3d.io.read_point_cloud(str(path))
    return np.asarray(cloud.points, dtype=np.float64)


def _check_pcd(path: Path) -> None:
    """Open3D reads a truncated PCD as a shorter cloud without a word; check the body holds all POINTS."""
    with open(path, "rb") as f:
        header = {}
        while True:
            line = f.readline()
            if not line:
                raise ValueError("PCD header ends before DATA")
            key, _, value = line.decode("ascii", "replace").strip().partition(" ")
            header[key.upper()] = value
            if key.upper() == "DATA":
                break
        body = os.fstat(f.fileno()).st_size - f.tell()
    n = int(header.get("POINTS", header.get("WIDTH", "0")).split()[0])
    if header["DATA"].strip() == "binary":
        sizes = [int(s) for s in header.get("SIZE", "").split()]
        counts = [int(c) for c in header.get("COUNT", " ".join("1" * len(sizes))).split()]
        need = n * sum(s * c for s, c in zip(sizes, counts))
        if body < need:
            raise ValueError(f"truncated PCD: {body} bytes of data, {need} expected for {n} points")


def write_pcd(path: str | Path, points: np.ndarray) -> None:
    """Write (N, 3) points as a binary float32 PCD, atomically."""
    points = np.ascontiguousarray(points, dtype=np.float32)
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n"
        f"COUNT 1 1 1\nWIDTH {len(points)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(points)}\nDATA binary\n"
    )
    with atomic_write(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(points.tobytes())
