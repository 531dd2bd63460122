"""The likelihood field: distance to the nearest map point on sparse voxel grids, coarse to fine.

Each level stores grid nodes in B^3 blocks, only blocks within the truncation distance of a map point, behind a
dense block index over the map's bounding box; distances are uint16 fractions of the truncation distance.
"""

import hashlib
import io
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from . import kernels
from .atomic import atomic_write
from .config import FieldConfig
from .errors import FieldlocError
from .preprocess import voxel_downsample

_FORMAT = 1
_QMAX = 65535


@dataclass
class FieldGrid:
    """One level: nodes at origin + i * resolution (map frame, m); distances saturate at `truncation`."""

    resolution: float
    sigma_hit: float
    truncation: float
    origin: np.ndarray  # (3,) float64
    block_index: np.ndarray  # (nbx, nby, nbz) int32, -1 where no block is stored
    blocks: np.ndarray  # (nblocks, B, B, B) uint16

    @property
    def scale(self) -> float:
        return self.truncation / _QMAX

    @property
    def nbytes(self) -> int:
        return self.block_index.nbytes + self.blocks.nbytes

    def args(self) -> tuple:
        """The plain-array arguments the kernels take after the points."""
        return (self.origin, 1.0 / self.resolution, self.block_index, self.blocks, self.truncation, self.scale)

    def distance(self, points_map: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distances (N,) in m and their gradients (N, 3) at map-frame points (N, 3)."""
        return kernels.distances(np.asarray(points_map, dtype=np.float64), *self.args())


def build_grid(tree: cKDTree, map_points: np.ndarray, resolution: float, sigma_hit: float, truncation: float,
               block: int) -> FieldGrid:
    """One level of the field from a KD-tree of the map: nodes of every block within `truncation` of a point."""
    size = resolution * block
    origin = map_points.min(axis=0) - truncation - size
    # every block that a point's truncation cube overlaps
    lo = np.floor((map_points - truncation - origin) / size).astype(np.int64)
    hi = np.floor((map_points + truncation - origin) / size).astype(np.int64)
    dims = hi.max(axis=0) + 2
    reach = int((hi - lo).max()) + 1
    keys = []
    for dx in range(reach):
        for dy in range(reach):
            for dz in range(reach):
                k = np.minimum(lo + (dx, dy, dz), hi)
                keys.append(np.unique((k[:, 0] * dims[1] + k[:, 1]) * dims[2] + k[:, 2]))
    occupied = np.unique(np.concatenate(keys))
    bxyz = np.stack([occupied // (dims[1] * dims[2]), (occupied // dims[2]) % dims[1], occupied % dims[2]], axis=1)
    block_index = np.full(dims, -1, dtype=np.int32)
    block_index[bxyz[:, 0], bxyz[:, 1], bxyz[:, 2]] = np.arange(len(bxyz), dtype=np.int32)
    local = np.stack(np.meshgrid(*[np.arange(block)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    blocks = np.empty((len(bxyz), block, block, block), dtype=np.uint16)
    flat = blocks.reshape(len(bxyz), -1)
    chunk = max(1, 2_000_000 // block**3)
    for start in range(0, len(bxyz), chunk):
        nodes = ((bxyz[start:start + chunk, None, :] * block + local[None]) * resolution + origin).reshape(-1, 3)
        d, _ = tree.query(nodes, distance_upper_bound=truncation, workers=-1)
        q = np.minimum(d, truncation) * (_QMAX / truncation)
        flat[start:start + chunk] = np.rint(q).astype(np.uint16).reshape(-1, block**3)
    return FieldGrid(resolution, sigma_hit, truncation, origin, block_index, blocks)


class LikelihoodField:
    """The levels of the field, coarse to fine, with their build and cache."""

    def __init__(self, levels: list[FieldGrid], key: str = ""):
        self.levels = levels
        self.key = key

    @property
    def nbytes(self) -> int:
        """In-memory size of the field's arrays, bytes."""
        return sum(level.nbytes for level in self.levels)

    @classmethod
    def build(cls, map_points: np.ndarray, config: FieldConfig, key: str = "") -> "LikelihoodField":
        """Build every level of `config` from map points (M, 3) in the map frame."""
        if len(map_points) == 0:
            raise FieldlocError("MAP_EMPTY", "cannot build a likelihood field from an empty map")
        map_points = np.asarray(map_points, dtype=np.float64)
        levels = []
        for lv in config.levels:
            # a coarse level measures distance to the map thinned at a quarter of its resolution: an error of a
            # few cm against sigma_hit of metres, and the wide truncation's searches get far cheaper
            points = voxel_downsample(map_points, lv.resolution / 4) if lv.resolution / 4 > config.map_voxel else map_points
            levels.append(build_grid(cKDTree(points), points, lv.resolution, lv.sigma_hit,
                                     config.truncation_sigmas * lv.sigma_hit, config.block))
        return cls(levels, key)

    def save(self, path: str | Path) -> None:
        """Write the field to `path` (npz, uncompressed so that loading is a copy), atomically."""
        arrays = {"meta": np.frombuffer(json.dumps({
            "format": _FORMAT, "key": self.key,
            "levels": [[lv.resolution, lv.sigma_hit, lv.truncation] for lv in self.levels]}).encode(), np.uint8)}
        for i, lv in enumerate(self.levels):
            arrays[f"origin{i}"] = lv.origin
            arrays[f"index{i}"] = lv.block_index
            arrays[f"blocks{i}"] = lv.blocks
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        with atomic_write(path, "wb") as f:
            f.write(buffer.getbuffer())

    @classmethod
    def load(cls, path: str | Path) -> "LikelihoodField":
        """Read a field written by `save`; anything unreadable or inconsistent is FIELD_CACHE_INVALID."""
        try:
            with np.load(path) as z:
                meta = json.loads(bytes(z["meta"]).decode())
                if meta.get("format") != _FORMAT:
                    raise ValueError(f"format {meta.get('format')}, expected {_FORMAT}")
                levels = []
                for i, (res, sigma, trunc) in enumerate(meta["levels"]):
                    grid = FieldGrid(res, sigma, trunc, z[f"origin{i}"], z[f"index{i}"], z[f"blocks{i}"])
                    if grid.block_index.max(initial=-1) >= len(grid.blocks) or grid.blocks.dtype != np.uint16:
                        raise ValueError(f"level {i} is inconsistent")
                    levels.append(grid)
        except Exception as e:  # zip, pickle-free npz, JSON and key errors all mean a bad cache
            raise FieldlocError("FIELD_CACHE_INVALID", f"{path}: {e}") from None
        return cls(levels, meta["key"])


def field_key(map_path: str | Path, config: FieldConfig) -> str:
    """Hash of the map file's bytes and the field parameters: a cache is valid only for the same both."""
    h = hashlib.sha256(Path(map_path).read_bytes())
    h.update(config.model_dump_json().encode())
    return h.hexdigest()


def cache_path(map_path: str | Path) -> Path:
    """Where the field of a map is cached: beside the map file."""
    map_path = Path(map_path)
    return map_path.with_name(map_path.name + ".field.npz")
