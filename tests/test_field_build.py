"""The field build against brute force: every stored node's surface, every unstored node beyond truncation."""

import time

import numpy as np
import pytest

from fieldloc.matching.config import FieldConfig, FieldLevel
from fieldloc.matching.field import FAR, LikelihoodField
from fieldloc.matching.surface import surface_shapes

# two surface levels, truncation 5 sigma, the finer one with sigma != resolution (its truncation is 8 nodes); the
# same two as distance levels
CONFIG = FieldConfig(levels=[FieldLevel(resolution=0.5, sigma_hit=0.5, surface=True),
                             FieldLevel(resolution=0.2, sigma_hit=0.25, surface=True)])
DISTANCE = FieldConfig(levels=[FieldLevel(resolution=0.5, sigma_hit=0.5), FieldLevel(resolution=0.2, sigma_hit=0.25)])


def _planes(n: int = 1500, seed: int = 0) -> np.ndarray:
    """Random points on a floor, a wall and a slanted plane (4 m across), with a little noise."""
    rng = np.random.default_rng(seed)
    u, v = rng.uniform(-2, 2, (2, n))
    k = n // 3
    floor = np.c_[u[:k], v[:k], np.zeros(k)]
    wall = np.c_[np.full(k, 1.5), u[k:2 * k], 1.0 + 0.5 * v[k:2 * k]]
    slant = np.c_[u[2 * k:], v[2 * k:], 0.3 * u[2 * k:] + 0.2 * v[2 * k:] + 1.0]
    return np.concatenate([floor, wall, slant]) + rng.normal(0, 0.01, (n, 3)) + (350.0, -120.0, 4.0)


def _nearest(nodes: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Brute-force distance from each node to the nearest point and that point's index (|a|^2 + |b|^2 - 2ab about
    the points' mean: a few 1e-7 m at worst, at zero distance)."""
    c = points.mean(axis=0)
    a, b = nodes - c, points - c
    out, index = np.empty(len(a)), np.empty(len(a), dtype=np.int64)
    for s in range(0, len(a), 2000):
        d2 = np.einsum("ij,ij->i", a[s:s + 2000], a[s:s + 2000])[:, None] + np.einsum("ij,ij->i", b, b) \
            - 2.0 * a[s:s + 2000] @ b.T
        index[s:s + 2000] = np.argmin(d2, axis=1)
        out[s:s + 2000] = np.sqrt(np.maximum(np.min(d2, axis=1), 0.0))
    return out, index


@pytest.fixture(scope="module")
def built():
    points = _planes()
    LikelihoodField.build(points[:50], CONFIG)  # load (or compile) the kernel outside the timing
    t = time.perf_counter()
    field = LikelihoodField.build(points, CONFIG)
    return points, field, time.perf_counter() - t


def test_build_is_fast(built):
    assert built[2] < 5.0


def _surface_distance(w: np.ndarray, kind: int, axis: np.ndarray, radius: float) -> np.ndarray:
    """|vector from the surface of a map point to points at offsets w (N, 3)|: its plane (normal `axis`) or line
    (direction `axis`) within `radius` of the point along it, else the point (the formula, written out apart)."""
    if kind == 2:
        across = w @ axis
        along = np.linalg.norm(w - across[:, None] * axis, axis=1)
        return np.hypot(across, np.maximum(along - radius, 0.0))
    if kind == 1:
        along = w @ axis
        return np.hypot(np.linalg.norm(w - along[:, None] * axis, axis=1), np.maximum(np.abs(along) - radius, 0.0))
    return np.linalg.norm(w, axis=1)


@pytest.mark.parametrize("level", [0, 1])
def test_stored_nodes_equal_brute_force(built, level):
    points, field, _ = built
    grid = field.levels[level]
    B = grid.blocks.shape[1]
    assert grid.truncation == pytest.approx(5 * grid.sigma_hit)
    bxyz = np.argwhere(grid.block_index >= 0)
    assert np.array_equal(grid.block_index[tuple(bxyz.T)], np.arange(len(grid.blocks)))  # x-major, dense ids
    local = np.argwhere(np.ones((B, B, B), dtype=bool))
    nodes = (bxyz[:, None, :] * B + local[None]).reshape(-1, 3) * grid.resolution + grid.origin
    named = grid.blocks.reshape(-1).astype(np.int64)
    kinds, axes, anchors, spread = surface_shapes(points, CONFIG)
    # the level keeps every map point's surface (in an order of its own): the same rows
    rows = np.c_[anchors - grid.origin, axes, kinds, spread].astype(np.float32)
    assert np.array_equal(np.unique(grid.surfaces, axis=0), np.unique(rows, axis=0))
    dist, _ = _nearest(nodes, anchors)  # the field is built from the points moved onto their surfaces
    within = dist < grid.truncation
    edge = np.abs(dist - grid.truncation) < 1e-6
    # a node names a surface exactly where a map point is within the truncation (to rounding at the boundary)
    assert np.array_equal((named != FAR)[~edge], within[~edge])
    # and that surface is the nearest to the node of those of the points within the truncation (squared, plus
    # 1e-3 of the point's squared distance: of coplanar discs, the nearer point's)
    check = np.flatnonzero(within & ~edge)[::7]
    surfaces = grid.surfaces.astype(np.float64)

    def score(w, kind, axis):
        return _surface_distance(w[None], kind, axis, CONFIG.surface_radius)[0] ** 2 + 1e-3 * (w @ w) * (kind != 0)

    for i in check:
        near = np.flatnonzero(np.linalg.norm(anchors - nodes[i], axis=1) < grid.truncation)
        best = min(score(nodes[i] - anchors[k], kinds[k], axes[k]) for k in near)
        row = surfaces[named[i]]
        assert score(nodes[i] - grid.origin - row[:3], int(row[6]), row[3:6]) == pytest.approx(best, abs=1e-5)
    assert within.mean() > 0.2 and (kinds == 2).mean() > 0.5 and len(check) > 100  # not vacuous: mostly planes


@pytest.mark.parametrize("level", [0, 1])
def test_distance_levels_equal_brute_force(built, level):
    points = surface_shapes(built[0], DISTANCE)[2]
    grid = LikelihoodField.build(built[0], DISTANCE).levels[level]
    assert not grid.surface and grid.blocks.dtype == np.uint16
    B = grid.blocks.shape[1]
    bxyz = np.argwhere(grid.block_index >= 0)
    local = np.argwhere(np.ones((B, B, B), dtype=bool))
    nodes = (bxyz[:, None, :] * B + local[None]).reshape(-1, 3) * grid.resolution + grid.origin
    stored = grid.blocks.reshape(-1).astype(np.float64) * (grid.truncation / 65535)
    exact = np.minimum(_nearest(nodes, points)[0], grid.truncation)
    # exact to the uint16 quantisation (half a step; a few um)
    assert np.abs(stored - exact).max() <= grid.truncation / 65535 / 2 + 1e-6
    assert (stored < grid.truncation).mean() > 0.2


@pytest.mark.parametrize("level", [0, 1])
def test_unstored_nodes_are_beyond_truncation(built, level):
    points, field, _ = built
    points = surface_shapes(points, CONFIG)[2]  # the field is built from the points moved onto their surfaces
    grid = field.levels[level]
    B = grid.blocks.shape[1]
    # every node of the index's box outside the stored blocks (nodes outside the box are farther still)
    missing = np.repeat(np.repeat(np.repeat(grid.block_index < 0, B, 0), B, 1), B, 2)
    nodes = np.argwhere(missing) * grid.resolution + grid.origin
    assert len(nodes) > 0
    assert _nearest(nodes, points)[0].min() >= grid.truncation - 1e-9
    # and the box leaves a margin of at least the truncation around the points
    assert np.all(points - grid.truncation > grid.origin)
    assert np.all(points + grid.truncation < grid.origin + np.array(grid.block_index.shape) * B * grid.resolution)
