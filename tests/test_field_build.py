"""The field build against brute force: every stored node's vector, every unstored node beyond truncation."""

import time

import numpy as np
import pytest

from fieldloc.matching.config import FieldConfig, FieldLevel
from fieldloc.matching.field import LikelihoodField, surface_vector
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
    stored = grid.node_vectors().reshape(-1, 3)
    kinds, axes, anchors = surface_shapes(points, CONFIG)
    dist, nearest = _nearest(nodes, anchors)  # the field is built from the points moved onto their surfaces
    within = dist < grid.truncation
    # a node holds a vector exactly where a map point is within the truncation (to rounding at the boundary)
    edge = np.abs(dist - grid.truncation) < 1e-6
    assert np.array_equal(np.isfinite(stored[:, 0])[~edge], within[~edge])
    # and that vector is the nearest point's surface vector, to the 10-bit quantisation (half a step)
    expected = np.array([surface_vector(*(nodes[i] - anchors[k]), kinds[k], *axes[k], CONFIG.surface_radius)
                         for i, k in zip(np.flatnonzero(within & ~edge), nearest[within & ~edge])])
    step = grid.truncation / 511
    assert np.abs(stored[within & ~edge] - expected).max() <= step / 2 + 1e-9
    assert within.mean() > 0.2 and (kinds == 2).mean() > 0.5  # not vacuous: mostly planes (they cross)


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
