"""Scan preprocessing: drop NaN/Inf, crop by range, voxel downsample."""

from dataclasses import dataclass

import numpy as np

from .codes import Code
from .errors import FieldlocError
from .voxels import nearest_members, voxel_sums


@dataclass(frozen=True)
class Preprocessed:
    """A cleaned scan (N, 3) float32 in the lidar frame, and how many raw points were dropped as non-finite."""

    points: np.ndarray
    dropped_nonfinite: int
    keep: np.ndarray  # (N_raw,) bool: which raw points were kept, to select per-point times alike


def clean_and_crop(points: np.ndarray, min_range: float, max_range: float, name: str = "scan") -> Preprocessed:
    """Drop non-finite points and those outside [min_range, max_range] m; none left is SCAN_EMPTY."""
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 3:
        raise FieldlocError(Code.SCAN_SHAPE, f"{name}: points must be (N, 3), got {points.shape}")
    finite = np.isfinite(points).all(axis=1)
    r2 = np.einsum("ij,ij->i", points, points)
    keep = finite & (r2 >= min_range**2) & (r2 <= max_range**2)
    if not keep.any():
        raise FieldlocError(Code.SCAN_EMPTY, f"{name}: no points left within {min_range}-{max_range} m "
                                             f"({len(points)} raw, {int((~finite).sum())} non-finite)")
    return Preprocessed(np.ascontiguousarray(points[keep]), int((~finite).sum()), keep)


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point per occupied voxel of edge `voxel` m: the centroid of the points in it."""
    return voxel_points(points, voxel, "centroid")[0]


def voxel_points(points: np.ndarray, voxel: float, representative: str = "nearest") -> tuple[np.ndarray, np.ndarray]:
    """One point (M, 3) per occupied voxel of edge `voxel` m, in voxel key order, and how many points the voxel
    holds (M,): the scan point nearest the voxel's centroid (`nearest`), which lies on the surface where a centroid
    of a corner or a curved patch does not, or the centroid itself (`centroid`)."""
    if voxel <= 0 or len(points) == 0:
        return points, np.ones(len(points), dtype=np.int64)
    unique, sums, counts, member = voxel_sums(points, float(voxel))  # a hash table: np.unique's sort took ~10 ms
    order = np.argsort(unique)  # voxels in key order, as np.unique gave them
    if representative == "centroid":
        return (sums[order] / counts[order, None]).astype(points.dtype), counts[order]
    index = nearest_members(points, member, sums / counts[:, None])
    return points[index[order]], counts[order]
