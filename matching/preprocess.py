"""Scan preprocessing: drop NaN/Inf, crop by range, voxel downsample."""

from dataclasses import dataclass

import numpy as np

from .codes import Code
from .config import MatcherConfig
from .errors import FieldlocError
from .voxels import nearest_members, planar_groups, voxel_sums

PLANAR_FLATNESS = 0.2  # a voxel's points are planar when sqrt(l0 / l1) of their covariance is below this
PLANAR_MIN_POINTS = 5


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


def query_points(points: np.ndarray, config: MatcherConfig) -> tuple[np.ndarray, np.ndarray]:
    """The matcher's query from a cleaned scan (N, 3): one point per matcher.query_voxel voxel as matcher.query_point
    says (`voxel_points`), and its weight (M,): the voxel's count of raw points, times matcher.edge_weight where
    the voxel's points are not planar (edges, corners, foliage: their one point stands for no single surface)."""
    query, counts, planar = voxel_points(points, config.query_voxel, config.query_point, planar=True)
    return query, np.where(planar, 1.0, config.edge_weight) * counts


def voxel_points(points: np.ndarray, voxel: float, representative: str = "surface",
                 planar: bool = False) -> tuple[np.ndarray, ...]:
    """One point (M, 3) per occupied voxel of edge `voxel` m, in voxel key order, and how many points the voxel
    holds (M,): the scan point nearest the voxel's centroid (`nearest`), which lies on the surface where a centroid
    of a corner or a curved patch does not; the centroid itself (`centroid`); or the centroid where the voxel's
    points are planar (at least 5, sqrt(l0 / l1) < 0.2), which lies on their plane with their noise averaged, and
    the nearest point elsewhere (`surface`). With `planar`, also which voxels are planar (M,) bool."""
    if voxel <= 0 or len(points) == 0:
        out = points, np.ones(len(points), dtype=np.int64)
        return out + (np.ones(len(points), dtype=bool),) if planar else out
    unique, sums, counts, member = voxel_sums(points, float(voxel))  # a hash table: np.unique's sort took ~10 ms
    order = np.argsort(unique)  # voxels in key order, as np.unique gave them
    centres = sums / counts[:, None]
    flat = planar_groups(points, member, centres, PLANAR_FLATNESS, PLANAR_MIN_POINTS) if (
        planar or representative == "surface") else None
    if representative == "centroid":
        chosen = centres.astype(points.dtype)
    else:
        chosen = points[nearest_members(points, member, centres)]
        if representative == "surface":
            chosen = np.where(flat[:, None], centres, chosen).astype(points.dtype)
    out = chosen[order], counts[order]
    return out + (flat[order],) if planar else out
