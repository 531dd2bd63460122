"""The field's distance against the exact geometric distance: near planes, edges and corners of a map at random
grid offsets and angles; lines and isolated points; the gradient against finite differences; bad maps."""

import numpy as np
import pytest

from fieldloc.matching.config import FieldConfig
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.field import LikelihoodField
from fieldloc.matching.se3 import pose_from_xyzrpy
from fieldloc.matching.surface import LINE, POINT, surface_shapes

CONFIG = FieldConfig()  # the default levels; the tests read the finest (0.2 m, sigma 0.05: truncation 0.25 m)
REACH = 0.2  # m, the query points lie within this of a surface: inside the finest level's truncation
SIDE = 6.0  # m, the corner's faces are SIDE x SIDE


def _corner(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Points on three perpendicular square faces meeting at a corner (a floor and two walls, 0.1 m jittered
    spacing, 2 mm noise), turned and moved at random so that no face lies along the grid; and T_map_corner."""
    rng = np.random.default_rng(seed)
    g = np.arange(0.05, SIDE, 0.1)
    u, v = (a.ravel() + rng.uniform(-0.03, 0.03, a.size) for a in np.meshgrid(g, g))
    zero = np.zeros_like(u)
    faces = np.concatenate([np.c_[u, v, zero], np.c_[zero, u, v], np.c_[u, zero, v]])
    faces += rng.normal(0.0, 0.002, faces.shape)
    T = pose_from_xyzrpy(*rng.uniform(-50, 50, 3), *rng.uniform(-np.pi, np.pi, 3))
    return faces @ T[:3, :3].T + T[:3, 3], T


def _exact(q: np.ndarray) -> np.ndarray:
    """Distance from corner-frame points (N, 3) to the union of the three faces [0, SIDE]^2."""
    c = np.clip(q, 0.0, SIDE)
    out = np.full(len(q), np.inf)
    for axis in range(3):
        foot = c.copy()
        foot[:, axis] = 0.0
        out = np.minimum(out, np.linalg.norm(q - foot, axis=1))
    return out


@pytest.fixture(scope="module", params=[0, 1, 2])
def corner(request):
    points, T = _corner(request.param)
    return LikelihoodField.build(points, CONFIG).levels[-1], T, np.random.default_rng(request.param + 10)


def _to_map(T, q):
    return q @ T[:3, :3].T + T[:3, 3]


def test_distance_is_exact_near_planes(corner):
    grid, T, rng = corner
    # points within REACH of a face (either side), 1 m or more from its edges (and so from the other faces)
    q = np.c_[rng.uniform(1.0, SIDE - 1.0, (3000, 2)), rng.uniform(-REACH, REACH, 3000)]
    d, _ = grid.distance(_to_map(T, q))
    err = d - _exact(q)
    # the map points carry 2 mm of noise: the distance follows them to a fraction of that, without bias; a plane
    # fitted across an edge a metre off can reach in where a cell's corners name it (its disc): about one point in a
    # hundred, most of them off the surface
    near = np.abs(q[:, 2]) < 0.05
    assert abs(err.mean()) < 0.0005 and np.median(np.abs(err)) < 0.0005 and np.percentile(np.abs(err), 99) < 0.008
    assert np.percentile(np.abs(err[near]), 99) < 0.002 and np.abs(err).max() < 0.08


def test_distance_is_bounded_near_edges_and_corners(corner):
    grid, T, rng = corner
    # points within 0.5 m of the corner's edges (outside and inside the corner), up to REACH from a face
    q = rng.uniform(-REACH, 0.5, (3000, 3))
    q[:, 0] = rng.uniform(-REACH, SIDE, 3000)
    d, _ = grid.distance(_to_map(T, q))
    exact = _exact(q)
    near = exact < REACH
    err = (d - exact)[near]
    assert near.sum() > 1000
    # along the edges the map points' neighbourhoods hold two faces: no plane, their distance is to the points
    # themselves (0.1 m apart), which the matcher weighs by matcher.point_weight
    assert np.abs(err).max() < 0.2 and np.median(np.abs(err)) < 0.02


def test_gradient_matches_finite_differences_near_a_corner(corner):
    grid, T, rng = corner
    q = rng.uniform(-REACH, 1.5, (300, 3))
    q[np.arange(300), rng.integers(0, 3, 300)] = rng.uniform(-REACH, REACH, 300)  # within REACH of a face
    p = _to_map(T, q)
    d, g = grid.distance(p)
    h = 1e-6
    numeric = np.stack([(grid.distance(p + h * e)[0] - grid.distance(p - h * e)[0]) / (2 * h) for e in np.eye(3)], 1)
    # the field is continuous, its gradient jumps across cell faces: a few of 300 central differences straddle one
    ok = np.all(np.abs(g - numeric) < 1e-4, axis=1)
    assert ok.mean() > 0.97 and (d < grid.truncation).mean() > 0.9


def test_a_scan_line_is_a_line_and_isolated_points_are_points():
    t = np.arange(0.0, 20.0, 0.1)
    line = np.c_[t, 0.5 * t, np.full_like(t, 2.0)] + (3.3, -7.1, 0.0)
    isolated = np.array([[40.0, 40.0, 5.0], [47.0, 40.0, 5.0], [40.0, 47.0, 9.0]])
    points = np.concatenate([line, isolated])
    kinds = surface_shapes(points, CONFIG)[0]
    assert np.all(kinds[10:-13] == LINE) and np.all(kinds[-3:] == POINT)
    grid = LikelihoodField.build(points, CONFIG).levels[-1]
    rng = np.random.default_rng(7)
    # around the line's middle: the distance to the line itself, not to its samples 0.1 m apart
    s = rng.uniform(5.0, 15.0, 500)
    direction = np.array([1.0, 0.5, 0.0]) / np.sqrt(1.25)
    off = rng.normal(size=(500, 3))
    off -= (off @ direction)[:, None] * direction
    off *= (rng.uniform(0.0, REACH, 500) / np.linalg.norm(off, axis=1))[:, None]
    p = np.c_[s, 0.5 * s, np.full_like(s, 2.0)] + (3.3, -7.1, 0.0) + off
    d, _ = grid.distance(p)
    assert np.abs(d - np.linalg.norm(off, axis=1)).max() < 0.003
    # around an isolated point: the Euclidean distance to it
    q = isolated[0] + rng.uniform(-0.14, 0.14, (500, 3))  # within the truncation
    d, _ = grid.distance(q)
    assert np.abs(d - np.linalg.norm(q - isolated[0], axis=1)).max() < 0.003


def test_non_finite_map_points_are_an_error():
    points = np.random.default_rng(0).uniform(0, 5, (100, 3))
    points[17, 1] = np.nan
    with pytest.raises(FieldlocError) as e:
        LikelihoodField.build(points, CONFIG)
    assert e.value.code == "MAP_INVALID" and "index 17" in str(e.value)


@pytest.mark.slow
@pytest.mark.parametrize("yaw", [0.0, 17.0])
def test_matcher_recovers_simulated_poses(yaw):
    """Noise-free scans of the simulated street (facades off the grid by `yaw`, kerbs, poles, trees, a slope),
    2 m apart over 118 m, the map of the even scans: each odd scan of the middle (40 m or more of map on either
    side), matched from a start 0.4 m and 3 deg off, lands on its exact pose to 5 mm (median), none beyond 15 mm."""
    from fieldloc.matching.maps import merge_scans
    from fieldloc.matching.matcher import ScanMatcher
    from fieldloc.matching.preprocess import voxel_points
    from fieldloc.matching.se3 import pose_error
    from fieldloc.service.config import Config
    from fieldloc.service.datasets.synthetic import simulate_dataset

    scans, poses = simulate_dataset(60, spacing=2.0, noise_sigma=0.0, yaw=np.radians(yaw))
    cfg = Config()
    map_points = merge_scans(zip(scans[0::2], poses[0::2]), cfg.map.voxel, cfg.preprocess.min_range,
                             cfg.preprocess.max_range)
    matcher = ScanMatcher(LikelihoodField.build(map_points, cfg.field), cfg.matcher, cfg.model)
    errors = []
    for i in range(21, 40, 2):
        points = scans[i][np.linalg.norm(scans[i], axis=1) > cfg.preprocess.min_range]
        query, counts = voxel_points(points, cfg.matcher.query_voxel, cfg.matcher.query_point)
        start = poses[i] @ pose_from_xyzrpy(0.3, -0.25, 0.05, 0.005, -0.005, np.radians(3.0))
        result = matcher.match(query, start, counts)
        assert result.converged
        errors.append(pose_error(poses[i], result.T_map_lidar))
    trans, rot = np.array(errors).T
    assert np.median(trans) < 0.005 and trans.max() < 0.015 and np.median(rot) < 0.05
