"""Map building and loading: scans merged with their poses into one cloud in the map frame."""

from pathlib import Path
from typing import Iterable

import numpy as np

from .cloud import read_points
from .codes import Code
from .errors import FieldlocError
from .preprocess import clean_and_crop, voxel_downsample
from .se3 import transform_points


def merge_scans(scans: Iterable[tuple[np.ndarray, np.ndarray]], voxel: float, min_range: float,
                max_range: float) -> np.ndarray:
    """Merge (points_lidar, T_map_lidar) pairs, each cropped to [min_range, max_range], voxelised at `voxel` m."""
    parts = []
    for points, T_map_lidar in scans:
        cropped = clean_and_crop(points, min_range, max_range).points.astype(np.float64)
        parts.append(voxel_downsample(transform_points(T_map_lidar, cropped), voxel))
    if not parts:
        raise FieldlocError(Code.MAP_EMPTY, "no scans selected for the map")
    return voxel_downsample(np.concatenate(parts), voxel)


def load_map(path: str | Path) -> np.ndarray:
    """Map points (M, 3) float64 in the map frame; an empty map is MAP_EMPTY."""
    points = read_points(path)
    points = points[np.isfinite(points).all(axis=1)]
    if len(points) == 0:
        raise FieldlocError(Code.MAP_EMPTY, f"{path}: the map has no finite points")
    return points
