"""The ground: a 2.5D grid of the map's ground height and drivable (free) cells, and a scan's own ground plane.

Global localisation searches x, y and yaw only: the height and the roll and pitch come from here, the scan
levelled by its own ground plane and set on the map's ground at the lidar's height above it.
"""

import logging
from dataclasses import dataclass

import numpy as np

from .codes import Code
from .config import GroundConfig
from .errors import FieldlocError
from .se3 import rpy_matrix

log = logging.getLogger("fieldloc")


@dataclass
class GroundMap:
    """Ground height and free space of a map on an x/y grid of `cell` m; cell (i, j) spans
    origin + (i, j) * cell .. origin + (i + 1, j + 1) * cell (map frame, m)."""

    cell: float
    origin: np.ndarray  # (2,) x, y of cell (0, 0)'s corner
    height: np.ndarray  # (nx, ny) float64 ground z of each cell, NaN where the map shows no ground
    free: np.ndarray  # (nx, ny) bool: ground there and no obstacle between clearance_low and clearance_high above it

    @classmethod
    def from_points(cls, map_points: np.ndarray, config: GroundConfig) -> "GroundMap":
        """The ground of map points (M, 3, map frame, z up): per cell a plane through the points near the cell's
        low percentile of z, kept when it is flat enough, holds enough points and is not a step above its
        surroundings (a car roof, a canopy); a cell is free when no map point stands in its clearance band."""
        points = np.asarray(map_points, dtype=np.float64)
        points = points[np.isfinite(points).all(axis=1)]
        if len(points) == 0:
            raise FieldlocError(Code.MAP_NO_GROUND, "the map has no points, so no ground")
        c = float(config.cell)
        origin = np.floor(points[:, :2].min(axis=0) / c) * c
        ij = np.floor((points[:, :2] - origin) / c).astype(np.int64)
        shape = tuple(ij.max(axis=0) + 1)
        flat = ij[:, 0] * shape[1] + ij[:, 1]
        n_cells = shape[0] * shape[1]

        # each cell's low percentile of z: points sorted by cell, then z
        order = np.lexsort((points[:, 2], flat))
        cells, start, count = np.unique(flat[order], return_index=True, return_counts=True)
        low = np.full(n_cells, np.nan)
        k = start + np.minimum((count - 1) * config.percentile / 100.0, count - 1).round().astype(np.int64)
        low[cells] = points[order[k], 2]

        # a plane through the points within `band` of it: its normal from the points' covariance
        near = np.abs(points[:, 2] - low[flat]) <= config.band
        f, p = flat[near], points[near]
        n = np.bincount(f, minlength=n_cells).astype(np.float64)
        mean = np.stack([np.bincount(f, p[:, a], n_cells) for a in range(3)], axis=1) / np.maximum(n, 1)[:, None]
        q = p - mean[f]
        cov = np.empty((n_cells, 3, 3))
        for a in range(3):
            for b in range(a, 3):
                cov[:, a, b] = cov[:, b, a] = np.bincount(f, q[:, a] * q[:, b], n_cells) / np.maximum(n, 1)
        values, vectors = np.linalg.eigh(cov)
        normal = vectors[:, :, 0] * np.sign(vectors[:, 2:3, 0] + 1e-12)  # smallest eigenvector, pointing up
        flat_enough = normal[:, 2] >= np.cos(np.radians(config.max_slope_deg))
        spread = values[:, 1] >= (config.min_spread * c) ** 2  # not a line (a kerb's edge, a wall's foot)
        ground = (n >= config.min_points) & flat_enough & spread
        # the plane's height at the cell's centre (exact on a slope, where a percentile is biased low)
        centre = origin + (np.stack(np.unravel_index(np.arange(n_cells), shape), axis=1) + 0.5) * c
        with np.errstate(invalid="ignore", divide="ignore"):
            z = mean[:, 2] - ((centre - mean[:, :2]) * normal[:, :2]).sum(axis=1) / normal[:, 2]
        height = np.where(ground, z, np.nan).reshape(shape)
        height[_steps(height, c, config)] = np.nan
        height = _fill_holes(height, config.fill)
        if not np.isfinite(height).any():
            raise FieldlocError(Code.MAP_NO_GROUND, f"no ground in the map's {len(points)} points: no {c:g} m cell "
                                                    f"holds {config.min_points}+ points on a plane within "
                                                    f"{config.max_slope_deg:g} deg of level")

        # free: ground and (almost) no map point between clearance_low and clearance_high above it
        above = points[:, 2] - height.ravel()[flat]
        blocked = np.bincount(flat[(above > config.clearance_low) & (above < config.clearance_high)],
                              minlength=n_cells) >= config.obstacle_points
        free = np.isfinite(height) & ~blocked.reshape(shape)
        return cls(c, origin, height, free)

    def _cells(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(i, j, inside) of x/y points (N, 2); i, j clipped into the grid."""
        ij = np.floor((np.asarray(xy, dtype=np.float64).reshape(-1, 2) - self.origin) / self.cell).astype(np.int64)
        inside = (ij >= 0).all(axis=1) & (ij < self.height.shape).all(axis=1)
        i = np.clip(ij[:, 0], 0, self.height.shape[0] - 1)
        j = np.clip(ij[:, 1], 0, self.height.shape[1] - 1)
        return i, j, inside

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        """Ground z (N,) at x/y points (N, 2), m: bilinear between the cell centres where the four around the point
        have ground, else the point's own cell's; NaN off the ground."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        i, j, inside = self._cells(xy)
        own = np.where(inside, self.height[i, j], np.nan)
        u = (xy - self.origin) / self.cell - 0.5  # in units of cells, centres at integers
        i0, j0 = np.floor(u[:, 0]).astype(np.int64), np.floor(u[:, 1]).astype(np.int64)
        fx, fy = u[:, 0] - i0, u[:, 1] - j0
        nx, ny = self.height.shape
        ok = (i0 >= 0) & (j0 >= 0) & (i0 + 1 < nx) & (j0 + 1 < ny)
        a, b = np.clip(i0, 0, nx - 2), np.clip(j0, 0, ny - 2)
        h = self.height
        bilinear = ((1 - fx) * ((1 - fy) * h[a, b] + fy * h[a, b + 1])
                    + fx * ((1 - fy) * h[a + 1, b] + fy * h[a + 1, b + 1]))
        return np.where(ok & np.isfinite(bilinear) & np.isfinite(own), bilinear, own)

    def is_free(self, xy: np.ndarray) -> np.ndarray:
        """Whether x/y points (N, 2) lie in free (drivable) cells: (N,) bool."""
        i, j, inside = self._cells(xy)
        return inside & self.free[i, j]

    def sample_free(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """n x/y points (n, 2), uniform over the free cells' area."""
        cells = np.argwhere(self.free)
        if len(cells) == 0:
            raise FieldlocError(Code.MAP_NO_FREE_SPACE, "the ground map has no free cell to sample")
        pick = cells[rng.integers(0, len(cells), n)]
        return self.origin + (pick + rng.random((n, 2))) * self.cell


def _steps(height: np.ndarray, cell: float, config: GroundConfig) -> np.ndarray:
    """Cells whose plane stands more than `config.step` above a neighbour's within `config.window` cells, allowing
    `max_slope_deg` of slope over the distance: raised flat surfaces (car roofs, walls' tops), not ground."""
    slope = np.tan(np.radians(config.max_slope_deg))
    w = config.window
    padded = np.pad(height, w, constant_values=np.nan)
    lowest = np.full(height.shape, np.inf)
    nx, ny = height.shape
    for di in range(-w, w + 1):
        for dj in range(-w, w + 1):
            if di == 0 and dj == 0:
                continue
            other = padded[w + di:w + di + nx, w + dj:w + dj + ny] + slope * cell * np.hypot(di, dj)
            lowest = np.fmin(lowest, other)
    with np.errstate(invalid="ignore"):
        return height > lowest + config.step


def _fill_holes(height: np.ndarray, reach: int) -> np.ndarray:
    """Cells without ground that have ground on both sides along x, y or a diagonal within `reach` cells get the
    distance-weighted mean of those two (the road under a lidar's blind disc, between rings); a hole open to one
    side (a building's inside behind its wall) stays empty."""
    out = height.copy()
    nx, ny = height.shape
    padded = np.pad(height, reach, constant_values=np.nan)
    best = np.full(height.shape, np.inf)
    for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
        found = []
        for sign in (1, -1):
            z, dist = np.full(height.shape, np.nan), np.full(height.shape, np.inf)
            for k in range(reach, 0, -1):  # nearest last, so it wins
                other = padded[reach + sign * k * di:reach + sign * k * di + nx,
                               reach + sign * k * dj:reach + sign * k * dj + ny]
                hit = np.isfinite(other)
                z[hit], dist[hit] = other[hit], k * np.hypot(di, dj)
            found.append((z, dist))
        (za, da), (zb, db) = found
        span = da + db
        take = np.isnan(height) & np.isfinite(span) & (span < best)
        out[take] = (za * db + zb * da)[take] / span[take]
        best[take] = span[take]
    return out


def level_scan(points_lidar: np.ndarray, config: GroundConfig) -> tuple[np.ndarray, float]:
    """The rotation R (3, 3) = Ry(pitch) Rx(roll) that makes the scan's own ground horizontal (R @ normal = z; yaw
    untouched) and the lidar's height above that ground (m), from a plane fitted to the lowest point of each
    scan_cell-m column within scan_min_range..scan_max_range (horizontal), outliers trimmed in rounds."""
    p = np.asarray(points_lidar, dtype=np.float64).reshape(-1, 3)
    p = p[np.isfinite(p).all(axis=1)]
    r = np.hypot(p[:, 0], p[:, 1])
    p = p[(r >= config.scan_min_range) & (r <= config.scan_max_range)]
    if len(p) == 0:
        raise FieldlocError(Code.SCAN_NO_GROUND, f"no scan points within {config.scan_min_range:g}-"
                                                 f"{config.scan_max_range:g} m to find the ground in")
    # the lowest point of each column
    ij = np.floor(p[:, :2] / config.scan_cell).astype(np.int64)
    key = (ij[:, 0] - ij[:, 0].min()) * (ij[:, 1].max() - ij[:, 1].min() + 1) + ij[:, 1] - ij[:, 1].min()
    order = np.lexsort((p[:, 2], key))
    first = np.unique(key[order], return_index=True)[1]
    low = p[order[first]]
    # rounds of a least-squares plane z = a x + b y + c over the columns near the current one, from the median
    keep = np.abs(low[:, 2] - np.median(low[:, 2])) <= config.scan_start_band
    normal, offset = np.array([0.0, 0.0, 1.0]), 0.0
    for tolerance in np.geomspace(config.scan_start_band, config.scan_band, config.scan_rounds):
        if keep.sum() < config.scan_min_columns:
            break
        A = np.c_[low[keep, :2], np.ones(keep.sum())]
        (a, b, c), *_ = np.linalg.lstsq(A, low[keep, 2], rcond=None)
        normal = np.array([-a, -b, 1.0]) / np.sqrt(a * a + b * b + 1.0)
        offset = c / np.sqrt(a * a + b * b + 1.0)  # the plane: normal . p = offset
        keep = np.abs(low @ normal - offset) <= tolerance
    tilt = np.degrees(np.arccos(min(normal[2], 1.0)))
    if keep.sum() < config.scan_min_columns or tilt > config.scan_max_tilt_deg:
        raise FieldlocError(Code.SCAN_NO_GROUND, f"no ground plane in the scan: {int(keep.sum())} of {len(low)} "
                                                 f"columns on the best plane (need {config.scan_min_columns}), tilted "
                                                 f"{tilt:.1f} deg (at most {config.scan_max_tilt_deg:g})")
    pitch, roll = np.arcsin(-normal[0]), np.arctan2(normal[1], normal[2])
    return rpy_matrix(roll, pitch, 0.0), float(-offset)


def pose_on_ground(ground: GroundMap, x: float, y: float, yaw: float, R_level: np.ndarray,
                   height: float) -> np.ndarray:
    """T_map_lidar (4, 4) at (x, y) on the map's ground: z = ground z + height (m), rotation Rz(yaw) @ R_level."""
    z = ground.height_at(np.array([[x, y]]))[0]
    if not np.isfinite(z):
        raise FieldlocError(Code.POSE_OFF_GROUND, f"({x:.2f}, {y:.2f}) is not on the map's ground")
    T = np.eye(4)
    T[:3, :3] = rpy_matrix(0.0, 0.0, yaw) @ R_level
    T[:3, 3] = (x, y, z + height)
    return T


def relocalisation_ground(points_map: np.ndarray, config: GroundConfig) -> GroundMap | None:
    """The map's ground map, for relocalisation; None (logged) for a map without ground: a lost track is then not
    relocalised and robots need an initial pose (the service and the offline runs alike)."""
    try:
        return GroundMap.from_points(points_map, config)
    except FieldlocError as e:
        log.warning("%s: relocalisation is off, robots need an initial pose", e)
        return None
