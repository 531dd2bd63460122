"""The likelihood field: distance to the map on sparse voxel grids, coarse to fine.

A surface level (the finest, by default) stores at each node the index of the map point whose surface (its plane,
line or the point itself, `surface.py`) is nearest to the node, and the surfaces themselves; a lookup measures the
distance from the point to the nearest of the surfaces its cell's corners name, so the distance is exact on planes
whatever the grid's alignment (`lookup.py`). A distance level (the coarse ones) stores the distance to the nearest
map point as a uint16 fraction of the truncation: smooth, for the basin, and biased towards nodes. Each level
stores its nodes in B^3 blocks, only blocks within the truncation distance of a map point, behind a dense block
index over the map's bounding box.
"""

import io
import json
import math
import os
from concurrent.futures import ThreadPoolExecutor
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path

import numba as nb
import numpy as np

from . import lookup
from .atomic import atomic_write
from .codes import Code
from .config import FieldConfig
from .errors import FieldlocError
from .lookup import FAR
from .npzmap import map_npz
from .surface import LINE, PLANE, POINT, surface_shapes

_FORMAT = 3
_THREADS = os.cpu_count() or 1
_TIE = 1e-3  # a node's surface: the one nearest to it, of equals (coplanar discs) the one whose point is nearest


NO_SURFACES = np.zeros((0, 8), dtype=np.float32)


def pack_surfaces(anchors: np.ndarray, axes: np.ndarray, kinds: np.ndarray, spread: np.ndarray,
                  origin: np.ndarray) -> np.ndarray:
    """The surfaces of a level as one (M, 8) float32 array, a row per map point (one cache line's half): anchor
    relative to the level's origin (3), axis (3), kind, spread (`surface_shapes`)."""
    return np.ascontiguousarray(np.column_stack([anchors - origin, axes, kinds, spread]), dtype=np.float32)


@dataclass
class FieldGrid:
    """One level: nodes at origin + i * resolution (map frame, m); distances saturate at `truncation`."""

    resolution: float
    sigma_hit: float
    truncation: float
    origin: np.ndarray  # (3,) float64
    block_index: np.ndarray  # (nbx, nby, nbz) int32, -1 where no block is stored
    blocks: np.ndarray  # (nblocks, B, B, B): uint32 indices into the surfaces (FAR: none), or uint16 distances
    surfaces: np.ndarray = field(default_factory=lambda: NO_SURFACES)  # (M, 8) float32 (`pack_surfaces`): a surface
    # level's map points and shapes
    radius: float = 0.0  # m, a plane (a line) stands for a disc (a segment) of this radius around its map point

    @property
    def surface(self) -> bool:
        """True for a level of surfaces, False for one of nearest-point distances."""
        return self.blocks.dtype == np.uint32

    @property
    def nbytes(self) -> int:
        return self.block_index.nbytes + self.blocks.nbytes + self.surfaces.nbytes

    def args(self) -> tuple:
        """The plain-array arguments the kernels take after the points."""
        return (self.origin, 1.0 / self.resolution, self.block_index, self.blocks, self.truncation, self.surfaces,
                self.radius)

    def distance(self, points_map: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distances (N,) in m and their gradients (N, 3) at map-frame points (N, 3)."""
        return lookup.distances(np.asarray(points_map, dtype=np.float64), *self.args())


@nb.njit(cache=True, nogil=True)
def _splat(points, kinds, axes, radius, offset, origin, resolution, truncation, block_index, out, first, bx0, bx1):
    """Fill out[b - first], the stored blocks b whose x block index is in [bx0, bx1): every point lowers the
    squared distance of the nodes in its truncation cube. uint32 `out`: the index (offset + k) of the point whose
    surface (`surface_vector`) is nearest to each node, FAR where no point reaches; uint16: the distance to the
    nearest point as a fraction of the truncation (saturated there)."""
    d2, nearest = _nearest_points(points, kinds, axes, radius, out.itemsize == 4, origin, resolution, truncation,
                                  block_index, out.shape, first, bx0, bx1)
    if out.itemsize == 2:
        _quantise_distances(d2, truncation, out)
    else:
        flat, flat_out = nearest.ravel(), out.ravel()
        for i in range(flat.size):
            flat_out[i] = FAR if flat[i] < 0 else np.uint32(flat[i] + offset)


@nb.njit(cache=True, nogil=True)
def _nearest_points(points, kinds, axes, radius, surface, origin, resolution, truncation, block_index, shape, first,
                    bx0, bx1):
    """(d2, nearest) of shape `shape` (blocks of the slab [bx0, bx1), B, B, B): each node's squared distance to its
    nearest point, or with `surface` to its nearest point's surface (truncation² where none is within the
    truncation), and that point's index (-1 where none)."""
    B = shape[1]
    t2 = truncation * truncation
    d2 = np.full(shape, t2)
    nearest = np.full(shape, -1, dtype=np.int32)
    inv = 1.0 / resolution
    ox, oy, oz = origin[0], origin[1], origin[2]
    dz2 = np.empty(int(2 * truncation * inv) + 3)
    for k in range(points.shape[0]):
        px, py, pz = points[k, 0], points[k, 1], points[k, 2]
        shaped = surface and kinds[k] != POINT
        x0 = max(int(math.ceil((px - truncation - ox) * inv)), bx0 * B)
        x1 = min(int(math.floor((px + truncation - ox) * inv)), bx1 * B - 1)
        y0, y1 = int(math.ceil((py - truncation - oy) * inv)), int(math.floor((py + truncation - oy) * inv))
        z0, z1 = int(math.ceil((pz - truncation - oz) * inv)), int(math.floor((pz + truncation - oz) * inv))
        for iz in range(z0, z1 + 1):
            dz2[iz - z0] = (iz * resolution + oz - pz) ** 2
        for bx in range(x0 // B, x1 // B + 1):
            for by in range(y0 // B, y1 // B + 1):
                for bz in range(z0 // B, z1 // B + 1):
                    b = block_index[bx, by, bz]
                    if b < 0:  # only if rounding put a node just outside the cube
                        continue
                    blk, near = d2[b - first], nearest[b - first]
                    za, zb = max(z0, bz * B), min(z1, bz * B + B - 1) + 1
                    for ix in range(max(x0, bx * B), min(x1, bx * B + B - 1) + 1):
                        dx2 = (ix * resolution + ox - px) ** 2
                        for iy in range(max(y0, by * B), min(y1, by * B + B - 1) + 1):
                            dxy = dx2 + (iy * resolution + oy - py) ** 2
                            if dxy >= t2:
                                continue
                            row, nrow = blk[ix - bx * B, iy - by * B], near[ix - bx * B, iy - by * B]
                            for iz in range(za, zb):
                                e = dxy + dz2[iz - z0]
                                if shaped and e < t2:
                                    vx, vy, vz = lookup.surface_vector(ix * resolution + ox - px,
                                                                       iy * resolution + oy - py,
                                                                       iz * resolution + oz - pz, kinds[k], axes[k, 0],
                                                                       axes[k, 1], axes[k, 2], radius)
                                    e = vx * vx + vy * vy + vz * vz + _TIE * e  # ties: the nearer point
                                if e < row[iz - bz * B]:
                                    row[iz - bz * B] = e
                                    nrow[iz - bz * B] = k
    return d2, nearest


@nb.njit(cache=True, nogil=True)
def _quantise_distances(d2, truncation, out):
    """uint16 `out`: each node's distance sqrt(d2) as a fraction of the truncation, 65535 at the truncation."""
    q = 65535.0 / truncation
    flat, flat_out = d2.ravel(), out.ravel()
    for i in range(flat.size):
        flat_out[i] = np.uint16(np.rint(math.sqrt(flat[i]) * q))


def build_grid(map_points: np.ndarray, kinds: np.ndarray, axes: np.ndarray, spread: np.ndarray, radius: float,
               resolution: float, sigma_hit: float, truncation: float, block: int, surface: bool = True) -> FieldGrid:
    """One level of the field from the map points (M, 3) and their shapes (`surface_shapes`): nodes of every block
    within `truncation` of a point, filled by `_splat` on threads over slabs of blocks; the nearest surfaces or,
    with `surface` False, nearest-point distances."""
    size = resolution * block
    origin = map_points.min(axis=0) - truncation - size
    # every block that a point's truncation cube overlaps: the cube's first block and its extent (< reach blocks
    # per axis), deduplicated, then marked
    lo = np.floor((map_points - truncation - origin) / size).astype(np.int64)
    ext = np.floor((map_points + truncation - origin) / size).astype(np.int64) - lo
    dims = (lo + ext).max(axis=0) + 2
    reach = int(ext.max()) + 1
    keys = np.unique((((lo[:, 0] * dims[1] + lo[:, 1]) * dims[2] + lo[:, 2]) * reach + ext[:, 0]) * reach**2
                     + ext[:, 1] * reach + ext[:, 2])
    cube, ext = keys // reach**3, np.stack([keys // reach**2 % reach, keys // reach % reach, keys % reach], axis=1)
    lo = np.stack([cube // (dims[1] * dims[2]), cube // dims[2] % dims[1], cube % dims[2]], axis=1)
    stored = np.zeros(dims, dtype=bool)
    for offset in np.ndindex(reach, reach, reach):
        k = lo + np.minimum(offset, ext)
        stored[k[:, 0], k[:, 1], k[:, 2]] = True
    block_index = np.full(dims, -1, dtype=np.int32)
    block_index[stored] = np.arange(np.count_nonzero(stored), dtype=np.int32)
    blocks = np.empty((np.count_nonzero(stored), block, block, block), dtype=np.uint32 if surface else np.uint16)
    # block ids run x-major: slabs of x block indices are runs of blocks, filled independently from the points
    # within `truncation` of the slab; about equal block counts per slab
    order = np.argsort(map_points[:, 0])
    points, kinds, axes, spread = map_points[order], kinds[order], axes[order], spread[order]
    first = np.concatenate([[0], np.cumsum(np.count_nonzero(stored, axis=(1, 2)))])
    cuts = np.unique(np.searchsorted(first, np.linspace(0, len(blocks), 8 * _THREADS + 1)))
    cuts[0], cuts[-1] = 0, dims[0]

    def fill(bx0: int, bx1: int) -> None:
        a, b = np.searchsorted(points[:, 0], origin[0] + np.array([bx0 * size - truncation, bx1 * size + truncation]))
        _splat(points[a:b], kinds[a:b], axes[a:b], radius, a, origin, resolution, truncation, block_index,
               blocks[first[bx0]:first[bx1]], first[bx0], bx0, bx1)

    with ThreadPoolExecutor(_THREADS) as pool:
        list(pool.map(fill, cuts[:-1], cuts[1:]))
    if not surface:
        return FieldGrid(resolution, sigma_hit, truncation, origin, block_index, blocks)
    # the surfaces in the order of their blocks, then of their nodes in the block: a lookup's candidates (the
    # surfaces of neighbouring nodes) lie close together in memory
    node = np.floor((points - origin) / resolution).astype(np.int64)
    blk, local = node // block, node % block
    key = (((blk[:, 0] * dims[1] + blk[:, 1]) * dims[2] + blk[:, 2]) * block + local[:, 0]) * block ** 2 \
        + local[:, 1] * block + local[:, 2]
    order = np.argsort(key, kind="stable")
    rank = np.empty(len(order), dtype=np.uint32)
    rank[order] = np.arange(len(order), dtype=np.uint32)
    named = blocks != FAR
    blocks[named] = rank[blocks[named]]
    return FieldGrid(resolution, sigma_hit, truncation, origin, block_index, blocks,
                     pack_surfaces(points[order], axes[order], kinds[order], spread[order], origin), float(radius))


def _indices_valid(blocks: np.ndarray, count: int) -> bool:
    """Every stored index names one of `count` surfaces (or is FAR): a cache that passes cannot read past them."""
    inside = blocks[blocks != FAR]
    return inside.size == 0 or int(inside.max()) < count


class LikelihoodField:
    """The levels of the field, coarse to fine, with their build and cache."""

    def __init__(self, levels: list[FieldGrid], key: str = "", shapes: dict | None = None):
        self.levels = levels
        self.key = key
        self.shapes = shapes or {}  # map points by local shape: plane, line, point (no plane or line fits)

    @property
    def nbytes(self) -> int:
        """In-memory size of the field's arrays, bytes."""
        return sum(level.nbytes for level in self.levels)

    @classmethod
    def build(cls, map_points: np.ndarray, config: FieldConfig, key: str = "") -> "LikelihoodField":
        """Build every level of `config` from map points (M, 3) in the map frame."""
        if len(map_points) == 0:
            raise FieldlocError(Code.MAP_EMPTY, "cannot build a likelihood field from an empty map")
        map_points = np.asarray(map_points, dtype=np.float64)
        bad = ~np.isfinite(map_points).all(axis=1)
        if bad.any():
            raise FieldlocError(Code.MAP_INVALID, f"map has {int(bad.sum())} non-finite points (first: index "
                                                  f"{int(np.argmax(bad))})")
        kinds, axes, anchors, spread = surface_shapes(map_points, config)
        shapes = {"plane": int((kinds == PLANE).sum()), "line": int((kinds == LINE).sum())}
        shapes["point"] = len(kinds) - shapes["plane"] - shapes["line"]
        # every level measures distance to the full map (a plane's points moved onto it): the splat costs the same
        # per point at any resolution (truncation = 5 sigma = 5 nodes)
        levels = [build_grid(anchors, kinds, axes, spread, config.surface_radius, lv.resolution, lv.sigma_hit,
                             lv.truncation or config.truncation_sigmas * lv.sigma_hit, config.block, lv.surface)
                  for lv in config.levels]
        return cls(levels, key, shapes)

    def save(self, path: str | Path) -> None:
        """Write the field to `path` (npz, uncompressed so that loading is a copy), atomically."""
        arrays = {"meta": np.frombuffer(json.dumps({
            "format": _FORMAT, "key": self.key, "shapes": self.shapes,
            "levels": [[lv.resolution, lv.sigma_hit, lv.truncation] for lv in self.levels],
            "radius": [lv.radius for lv in self.levels]}).encode(), np.uint8)}
        for i, lv in enumerate(self.levels):
            arrays[f"origin{i}"] = lv.origin
            arrays[f"index{i}"] = lv.block_index
            arrays[f"blocks{i}"] = lv.blocks
            arrays[f"surfaces{i}"] = lv.surfaces
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        with atomic_write(path, "wb") as f:
            f.write(buffer.getbuffer())

    @classmethod
    def load(cls, path: str | Path, mmap: bool = False) -> "LikelihoodField":
        """Read a field written by `save`; anything unreadable or inconsistent is FIELD_CACHE_INVALID. With `mmap`
        its arrays are read-only views of the file's pages (`map_npz`), shared by every process that maps it."""
        try:
            with nullcontext(map_npz(path)) if mmap else np.load(path) as z:
                meta = json.loads(bytes(z["meta"]).decode())
                if meta.get("format") != _FORMAT:
                    raise ValueError(f"format {meta.get('format')}, expected {_FORMAT}")
                levels = []
                for i, ((res, sigma, trunc), radius) in enumerate(zip(meta["levels"], meta["radius"])):
                    grid = FieldGrid(res, sigma, trunc, z[f"origin{i}"], z[f"index{i}"], z[f"blocks{i}"],
                                     z[f"surfaces{i}"], radius)
                    surface = grid.blocks.dtype == np.uint32
                    if (grid.block_index.max(initial=-1) >= len(grid.blocks)
                            or grid.blocks.dtype not in (np.uint16, np.uint32)
                            or grid.surfaces.dtype != np.float32 or grid.surfaces.shape[1:] != (8,)
                            or (surface and not _indices_valid(grid.blocks, len(grid.surfaces)))):
                        raise ValueError(f"level {i} is inconsistent")
                    levels.append(grid)
        except Exception as e:  # zip, pickle-free npz, JSON and key errors all mean a bad cache
            raise FieldlocError(Code.FIELD_CACHE_INVALID, f"{path}: {e}") from None
        return cls(levels, meta["key"], meta.get("shapes"))
