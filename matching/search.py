"""Global localisation without a prior: branch and bound over (x, y, yaw) on a coarse level of the field.

Real-time correlative scan matching (Olson 2009; Cartographer's fast correlative matcher) in 2.5D: the scan is
levelled by its own ground (`ground.level_scan`) and stood on the map's ground, so only x, y and yaw are searched.
Yaw is discretised; for each yaw the translations form a quadtree of boxes over the ground map's cells. A leaf is
one pose, scored exactly by the endpoint model (`kernels.scores`, the level's trilinear field). A box's bound sums,
per scan point, the largest per-node score log(z_hit N(d; sigma) + z_rand / z_max) over every grid node the point's
trilinear lookup can touch while the translation ranges over the box and z over the ground's range in it: the
field's node scores max-pooled over the box's extent (precomputed per quadtree height). Trilinear interpolation of
distances never goes below its smallest corner and the model falls with distance, so no pose in the box scores
above the bound. Best-first order then pops leaves in exact score order: the distinct places are enumerated best
first, refined by the gradient matcher and accepted only when the best clearly beats the runner-up.
"""

import heapq
import math
import time
from dataclasses import dataclass

import numba as nb
import numpy as np

from . import kernels, lookup
from .codes import Code
from .config import MatchingConfig
from .errors import FieldlocError
from .field import FieldGrid, LikelihoodField
from .ground import GroundMap, level_scan
from .matcher import MatchResult, ScanMatcher, match_failure
from .preprocess import clean_and_crop, query_points, voxel_points
from .se3 import pose_error, rpy_matrix


@dataclass
class Candidate:
    """A place the search found: the refined pose T_map_lidar, its match's score (log-likelihood per point, finest
    level), the leaf's coarse score (per point, search level) and the leaf pose the refinement started from."""

    T_map_lidar: np.ndarray
    score: float
    coarse_score: float
    T_leaf: np.ndarray
    match: MatchResult


@dataclass
class SearchResult:
    """Candidates best first (refined score), whether the best is accepted and why (or why not), and seconds."""

    candidates: list[Candidate]
    accepted: bool
    reason: str
    seconds: float
    nodes: int = 0  # boxes and leaves whose bound or score was computed


@nb.njit(cache=True)
def _box_bound(points, x0, y0, zlo, zhi, pooled, origin, inv_res, pad, floor_value):
    """Upper bound of the endpoint score of `points` (N, 3, yaw applied, levelled) translated anywhere in the box
    [x0, x0 + size] x [y0, y0 + size] x [zlo, zhi]: per point the pooled node score of the window starting at the
    first node its lookup can touch (pooled[i + pad] = max over nodes i .. i + w - 1, w covering the box's extent
    and the lookup's second corner), maximised over the z nodes it can touch; `floor_value`, the score at the
    truncation, off the grid."""
    nx, ny, nz = pooled.shape
    s = 0.0
    for k in range(points.shape[0]):
        i = int(math.floor((points[k, 0] + x0 - origin[0]) * inv_res)) + pad
        j = int(math.floor((points[k, 1] + y0 - origin[1]) * inv_res)) + pad
        if i < 0 or j < 0 or i >= nx or j >= ny:
            s += floor_value
            continue
        k0 = max(int(math.floor((points[k, 2] + zlo - origin[2]) * inv_res)), 0)
        k1 = min(int(math.floor((points[k, 2] + zhi - origin[2]) * inv_res)) + 1, nz - 1)
        best = floor_value
        for q in range(k0, k1 + 1):
            best = max(best, pooled[i, j, q])
        s += best
    return s


@nb.njit(cache=True)
def box_bounds(points, x0, y0, zlo, zhi, pooled, origin, inv_res, pad, floor_value):
    """`_box_bound` of M boxes (x0, y0, zlo, zhi: (M,))."""
    out = np.empty(x0.shape[0])
    for b in range(x0.shape[0]):
        out[b] = _box_bound(points, x0[b], y0[b], zlo[b], zhi[b], pooled, origin, inv_res, pad, floor_value)
    return out


@nb.njit(cache=True)
def _leaf_score(points, tx, ty, tz, origin, inv_res, block_index, blocks, trunc, norm, sigma, c_rand):
    """The endpoint model's log-likelihood of `points` (N, 3, yaw applied, levelled) translated by t: as
    kernels.scores, on the search level's trilinear field."""
    s = 0.0
    for k in range(points.shape[0]):
        d = lookup.level_distance(points[k, 0] + tx, points[k, 1] + ty, points[k, 2] + tz, origin, inv_res,
                                   block_index, blocks, trunc)
        s += math.log(norm * math.exp(-0.5 * (d / sigma) ** 2) + c_rand)
    return s


STOPS = ["every leaf enumerated", "the rest is below the window", "enough places found", "node budget spent"]


@nb.njit(cache=True)
def branch_and_bound(keys, yaw_of, ix_of, iy_of, top, rotated, yaws, pooled, lo, hi, valid, leaf_z, tree_origin,
                     leaf, height, origin, inv_res, pad, floor_value, block_index, blocks, trunc, sigma, z_hit,
                     c_rand, window, max_found, max_nodes, distinct_m, distinct_rad):
    """Best-first branch and bound from the top boxes (keys: their bounds): a popped box is split into its four
    children, bounded by `_box_bound` or, below height 1, scored exactly as leaves; a popped leaf is the best
    left anywhere and is kept when it is more than distinct_m or distinct_rad from every kept one. Stops when the
    best key left is `window` below the first leaf, after `max_found` places or `max_nodes` nodes. Returns the
    kept leaves [(score, yaw index, ix, iy)], the stop's index in STOPS and the nodes computed."""
    heap = [(-keys[0], yaw_of[0], top, ix_of[0], iy_of[0])]
    for q in range(1, keys.shape[0]):
        heap.append((-keys[q], yaw_of[q], top, ix_of[q], iy_of[q]))
    heapq.heapify(heap)
    found = [(0.0, 0, 0, 0)]
    found.pop()
    norm = z_hit / (sigma * math.sqrt(2.0 * math.pi))
    nodes = 0
    while len(heap) > 0:
        neg, yaw, h, ix, iy = heapq.heappop(heap)
        key = -neg
        if len(found) > 0 and key < found[0][0] - window:
            return found, 1, nodes
        if nodes > max_nodes:
            return found, 3, nodes
        if h < 0:
            x, y = (ix + 0.5) * leaf, (iy + 0.5) * leaf
            new = True
            for f in found:
                dyaw = abs((yaws[yaw] - yaws[f[1]] + math.pi) % (2.0 * math.pi) - math.pi)
                if math.hypot(x - (f[2] + 0.5) * leaf, y - (f[3] + 0.5) * leaf) <= distinct_m and dyaw <= distinct_rad:
                    new = False
                    break
            if new:
                found.append((key, yaw, ix, iy))
                if len(found) >= max_found:
                    return found, 2, nodes
            continue
        points = rotated[yaw]
        size = leaf * 2 ** (h - 1)
        for a in range(2):
            for b in range(2):
                cx, cy = 2 * ix + a, 2 * iy + b
                if not valid[h - 1][cx, cy]:
                    continue
                nodes += 1
                if h == 1:
                    v = _leaf_score(points, tree_origin[0] + (cx + 0.5) * leaf, tree_origin[1] + (cy + 0.5) * leaf,
                                    leaf_z[cx, cy] + height, origin, inv_res, block_index, blocks, trunc, norm,
                                    sigma, c_rand)
                    heapq.heappush(heap, (-v, yaw, -1, cx, cy))
                else:
                    v = _box_bound(points, tree_origin[0] + cx * size, tree_origin[1] + cy * size,
                                   lo[h - 1][cx, cy] + height, hi[h - 1][cx, cy] + height, pooled[h - 1], origin,
                                   inv_res, pad, floor_value)
                    heapq.heappush(heap, (-v, yaw, h - 1, cx, cy))
    return found, 0, nodes


def _sliding_max(a: np.ndarray, w: int, axis: int) -> np.ndarray:
    """out[i] = max(a[i], ..., a[i + w - 1]) along `axis` (the window cut at the array's end), by doubling."""
    out, span = a.copy(), 1
    while span < w:
        step = min(span, w - span)  # windows of span and step overlap into one of span + step
        head = [slice(None)] * a.ndim
        tail = [slice(None)] * a.ndim
        head[axis], tail[axis] = slice(0, a.shape[axis] - step), slice(step, None)
        out[tuple(head)] = np.maximum(out[tuple(head)], out[tuple(tail)])
        span += step
    return out


class BoundGrids:
    """The search level's node scores max-pooled over each quadtree height's box extent (x, y; padded with the
    truncation's score), built once per field and leaf size."""

    def __init__(self, grid: FieldGrid, config: MatchingConfig, leaf: float, heights: int):
        model = config.model
        B = grid.blocks.shape[1]
        nb_ = np.array(grid.block_index.shape)
        d = np.full(tuple(nb_ * B), grid.truncation)
        bx, by, bz = np.nonzero(grid.block_index >= 0)
        blocks = grid.blocks[grid.block_index[bx, by, bz]].astype(np.float64) * (grid.truncation / 65535.0)
        view = d.reshape(nb_[0], B, nb_[1], B, nb_[2], B).transpose(0, 2, 4, 1, 3, 5)
        view[bx, by, bz] = blocks
        self.floor_value = float(node_score(np.array([grid.truncation]), grid.sigma_hit, model)[0])
        # float32, rounded up: the bound never below the float64 score
        scores = np.nextafter(node_score(d, grid.sigma_hit, model).astype(np.float32), np.float32(np.inf))
        self.windows = [int(math.ceil(2**h * leaf / grid.resolution - 1e-9)) + 2 for h in range(heights + 1)]
        self.pad = self.windows[-1]
        padded = np.full((d.shape[0] + 2 * self.pad, d.shape[1] + 2 * self.pad, d.shape[2]),
                         np.float32(self.floor_value), dtype=np.float32)
        padded[self.pad:-self.pad, self.pad:-self.pad] = scores
        self.pooled = [_sliding_max(_sliding_max(padded, w, 0), w, 1) for w in self.windows]
        self.grid = grid

    @property
    def nbytes(self) -> int:
        return sum(p.nbytes for p in self.pooled)


def node_score(d: np.ndarray, sigma: float, model) -> np.ndarray:
    """The endpoint model's per-point log-likelihood log(z_hit N(d; sigma) + z_rand / z_max) at distances d (m)."""
    norm = model.z_hit / (sigma * math.sqrt(2.0 * math.pi))
    return np.log(norm * np.exp(-0.5 * (d / sigma) ** 2) + model.z_rand / model.z_max)


class Quadtree:
    """Translation boxes over the ground map: leaves of `leaf` m with their centres' ground z (NaN: no leaf there),
    and per height h the boxes of 2^h x 2^h leaves with the ground's z range over them (their cells and one cell
    around: `height_at` interpolates between cell centres)."""

    def __init__(self, ground: GroundMap, leaf: float, heights: int, use_free: bool,
                 near: tuple[np.ndarray, float] | None = None):
        self.leaf, self.origin, c = leaf, ground.origin, ground.cell
        n = 2**heights
        extent = np.array(ground.height.shape) * c
        nlx, nly = (np.ceil(extent / (leaf * n)).astype(int) * n)
        ij = np.stack(np.meshgrid(np.arange(nlx), np.arange(nly), indexing="ij"), axis=-1).reshape(-1, 2)
        centres = self.origin + (ij + 0.5) * leaf
        z = ground.height_at(centres)
        if use_free:
            z[~ground.is_free(centres)] = np.nan
        if near is not None:
            T, radius = near
            z[np.hypot(*(centres - T[:2, 3]).T) > radius] = np.nan
        # the cells a leaf box overlaps, one more on each side
        first = np.floor(ij * leaf / c).astype(int) - 1
        last = np.floor(((ij + 1) * leaf - 1e-9) / c).astype(int) + 1
        lo, hi = np.full(len(ij), np.inf), np.full(len(ij), -np.inf)
        height = np.pad(ground.height, 1 + int(math.ceil(leaf / c)), constant_values=np.nan)
        pad = 1 + int(math.ceil(leaf / c))
        for di in range(int((last - first)[:, 0].max()) + 1):
            for dj in range(int((last - first)[:, 1].max()) + 1):
                i = np.minimum(first[:, 0] + di, last[:, 0]) + pad
                j = np.minimum(first[:, 1] + dj, last[:, 1]) + pad
                v = height[np.clip(i, 0, height.shape[0] - 1), np.clip(j, 0, height.shape[1] - 1)]
                lo, hi = np.fmin(lo, v), np.fmax(hi, v)
        valid = np.isfinite(z)
        lo, hi = np.fmin(lo, z), np.fmax(hi, z)
        self.z = z.reshape(nlx, nly)
        self.valid = [valid.reshape(nlx, nly)]
        self.lo = [np.where(valid, lo, np.inf).reshape(nlx, nly)]
        self.hi = [np.where(valid, hi, -np.inf).reshape(nlx, nly)]
        for _ in range(heights):
            self.lo.append(self.lo[-1].reshape(self.lo[-1].shape[0] // 2, 2, -1, 2).min(axis=(1, 3)))
            self.hi.append(self.hi[-1].reshape(self.hi[-1].shape[0] // 2, 2, -1, 2).max(axis=(1, 3)))
            self.valid.append(self.valid[-1].reshape(self.valid[-1].shape[0] // 2, 2, -1, 2).any(axis=(1, 3)))

    def corner(self, h: int, ix: np.ndarray, iy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The x, y (m) of boxes' low corners at height h."""
        size = self.leaf * 2**h
        return self.origin[0] + ix * size, self.origin[1] + iy * size


def yaw_step(points_levelled: np.ndarray, resolution: float, config) -> float:
    """The yaw step (rad): turning by it moves the scan's points at its `yaw_range_percentile` range by about one
    node of the search level (Olson's rule), at most max_yaw_step_deg."""
    r = np.percentile(np.hypot(points_levelled[:, 0], points_levelled[:, 1]), config.yaw_range_percentile)
    return min(resolution / max(r, resolution), math.radians(config.max_yaw_step_deg))


def _distinct(T_a: np.ndarray, T_b: np.ndarray, config) -> bool:
    meters, degrees = pose_error(T_a, T_b)
    return meters > config.distinct_m or degrees > config.distinct_deg


def global_search(field: LikelihoodField, ground: GroundMap, points_lidar: np.ndarray, matcher: ScanMatcher,
                  config: MatchingConfig, near: tuple[np.ndarray, float] | None = None, bounds: BoundGrids | None = None,
                  name: str = "scan") -> SearchResult:
    """Localise a raw scan (N, 3, lidar frame) in the map with no prior (or within `near` = (T_map_lidar, radius
    m) of a pose): branch and bound over x, y, yaw on the ground, the best distinct places refined coarse to fine.
    `bounds` (from `bound_grids`) may be passed to reuse them across scans."""
    t0 = time.perf_counter()
    c = config.relocalize
    pre = config.preprocess
    cleaned = clean_and_crop(points_lidar, pre.min_range, pre.max_range, name).points
    R_level, height = level_scan(cleaned, config.ground)
    bounds = bounds or bound_grids(field, ground, config)
    grid = bounds.grid
    levelled = voxel_points((cleaned.astype(np.float64) @ R_level.T), c.point_voxel, "nearest")[0]
    levelled = levelled[levelled[:, 2] > c.above_ground - height]  # the ground's points tell no place from another
    if len(levelled) < 10:
        raise FieldlocError(Code.SCAN_FLAT, f"{name}: {len(levelled)} points stand above the ground; nothing to "
                                            "search with")
    levelled = np.ascontiguousarray(levelled[::max(1, -(-len(levelled) // c.max_points))], dtype=np.float64)
    tree = Quadtree(ground, c.leaf, c.heights, c.space == "free", near)
    if not tree.valid[-1].any():
        raise FieldlocError(Code.SEARCH_EMPTY, f"{name}: no {c.space} ground to search"
                                               + (f" within {near[1]:g} m of the given pose" if near else ""))
    step = yaw_step(levelled, grid.resolution, c)
    yaws = np.arange(int(math.ceil(2 * math.pi / step))) * (2 * math.pi / math.ceil(2 * math.pi / step))
    rotated = [np.ascontiguousarray(levelled @ rpy_matrix(0.0, 0.0, a).T) for a in yaws]
    rotations = [rpy_matrix(0.0, 0.0, a) @ R_level for a in yaws]
    origin, inv_res = grid.origin, 1.0 / grid.resolution
    n_points = len(levelled)

    def bound(yaw: int, h: int, ix: np.ndarray, iy: np.ndarray) -> np.ndarray:
        x0, y0 = tree.corner(h, ix, iy)
        return box_bounds(rotated[yaw], x0, y0, tree.lo[h][ix, iy] + height, tree.hi[h][ix, iy] + height,
                          bounds.pooled[h], origin, inv_res, bounds.pad, bounds.floor_value)

    def leaf_pose(yaw: int, ix: int, iy: int) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = rotations[yaw]
        T[:3, 3] = (tree.origin[0] + (ix + 0.5) * tree.leaf, tree.origin[1] + (iy + 0.5) * tree.leaf,
                    tree.z[ix, iy] + height)
        return T

    rotated = np.ascontiguousarray(np.stack(rotated))
    top = c.heights
    tix, tiy = np.nonzero(tree.valid[top])
    keys = np.concatenate([bound(yaw, top, tix, tiy) for yaw in range(len(yaws))])
    found, stop, nodes = branch_and_bound(
        keys, np.repeat(np.arange(len(yaws)), len(tix)), np.tile(tix, len(yaws)), np.tile(tiy, len(yaws)), top,
        rotated, yaws, nb.typed.List(bounds.pooled[:top + 1]), nb.typed.List(tree.lo), nb.typed.List(tree.hi),
        nb.typed.List(tree.valid), tree.z, tree.origin, tree.leaf, height, origin, inv_res, bounds.pad,
        bounds.floor_value, grid.block_index, grid.blocks, grid.truncation, grid.sigma_hit, config.model.z_hit,
        config.model.z_rand / config.model.z_max, c.window * n_points, c.max_candidates, c.max_nodes,
        c.distinct_m, math.radians(c.distinct_deg))
    nodes += len(keys)
    found = [(score, leaf_pose(yaw, ix, iy)) for score, yaw, ix, iy in found]
    return _refine(found, cleaned, matcher, config, n_points, STOPS[stop], t0, nodes)


def bound_grids(field: LikelihoodField, ground: GroundMap, config: MatchingConfig) -> BoundGrids:
    """The pooled bound grids of the search level for this ground map's leaf size."""
    c = config.relocalize
    if not c.level < len(field.levels) or field.levels[c.level].surface:
        raise FieldlocError(Code.CONFIG_INVALID, f"relocalize.level {c.level}: the search needs one of the field's "
                                                 f"distance levels (0..{len(field.levels) - 1}, not the surface one)")
    return BoundGrids(field.levels[c.level], config, c.leaf, c.heights)


def _refine(found: list, cleaned: np.ndarray, matcher: ScanMatcher, config: MatchingConfig, n_points: int,
            stop_reason: str, t0: float, nodes: int) -> SearchResult:
    """Match each found place coarse to fine, merge those that converge together, rank by the match's score and
    decide: accepted when the best passes the checks and beats the runner-up by the margin."""
    c = config.relocalize
    mc = config.matcher
    query, counts = query_points(cleaned, mc)
    candidates: list[Candidate] = []
    for coarse, T_leaf in found:
        m = matcher.match(query, T_leaf, counts)
        candidates.append(Candidate(m.T_map_lidar, m.score, coarse / n_points, T_leaf, m))
    candidates.sort(key=lambda k: -k.score)
    merged: list[Candidate] = []
    for k in candidates:
        if all(_distinct(k.T_map_lidar, other.T_map_lidar, c) for other in merged):
            merged.append(k)
    if not merged:
        return SearchResult([], False, "no leaf on the ground scored", time.perf_counter() - t0, nodes)
    best = merged[0]
    if stop_reason == STOPS[3]:
        accepted, reason = False, f"the node budget ({c.max_nodes}) ran out before the search finished"
    elif (failure := match_failure(best.match, config.recovery)) is not None:
        accepted, reason = False, f"best match fails the checks: {failure}"
    elif len(merged) > 1 and best.score - merged[1].score < c.accept_margin:
        accepted, reason = False, (f"ambiguous: the runner-up scores {best.score - merged[1].score:.3f} below the "
                                   f"best per point (margin {c.accept_margin:g})")
    else:
        gap = (f"runner-up {best.score - merged[1].score:.3f} per point below" if len(merged) > 1 else
               "no other place within the window" if len(found) == 1 else "the other places converged to it")
        accepted, reason = True, f"{gap}; {best.match.inlier_fraction:.2f} inliers; search: {stop_reason}"
    return SearchResult(merged, accepted, reason, time.perf_counter() - t0, nodes)
