"""The ground map (heights, free cells, sampling) and a scan's own ground plane, on synthetic data with exact
answers."""

import numpy as np
import pytest

from fieldloc.matching.config import GroundConfig
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.ground import GroundMap, level_scan, pose_on_ground
from fieldloc.matching.se3 import rotation_angle_deg, rpy_matrix

CONFIG = GroundConfig()


def slope(xy: np.ndarray) -> np.ndarray:
    return 0.05 * xy[:, 0] + 0.02 * xy[:, 1] + 1.0


def world(seed: int = 0, hole: bool = False) -> np.ndarray:
    """A 40 x 30 m plane of slope (5 %, 2 %), 0.2 m apart with 2 cm noise; a 4 x 3 x 1.5 m box on it at x 10..14,
    y 10..13 (its top and two sides); with `hole`, no ground under a roof at x 24..28, y 4..8, 1.6 m up."""
    rng = np.random.default_rng(seed)
    g = np.mgrid[0:40:0.2, 0:30:0.2].reshape(2, -1).T + 0.1
    if hole:
        g = g[~((g[:, 0] > 24) & (g[:, 0] < 28) & (g[:, 1] > 4) & (g[:, 1] < 8))]
    parts = [np.c_[g, slope(g) + rng.normal(0, 0.02, len(g))]]
    top = np.mgrid[10:14:0.2, 10:13:0.2].reshape(2, -1).T + 0.1
    parts.append(np.c_[top, slope(top) + 1.5])
    x = np.arange(10, 14, 0.2) + 0.1
    for z in np.arange(0.2, 1.5, 0.2):
        for y in (10.05, 12.95):
            side = np.c_[x, np.full(len(x), y)]
            parts.append(np.c_[side, slope(side) + z])
    if hole:
        roof = np.mgrid[24:28:0.2, 4:8:0.2].reshape(2, -1).T + 0.1
        parts.append(np.c_[roof, slope(roof) + 1.6])
    return np.concatenate(parts)


def cell_centres(ground: GroundMap) -> np.ndarray:
    ij = np.stack(np.meshgrid(*map(np.arange, ground.height.shape), indexing="ij"), axis=-1).reshape(-1, 2)
    return ground.origin + (ij + 0.5) * ground.cell


def test_heights_follow_the_slope_and_the_box_is_not_free():
    ground = GroundMap.from_points(world(), CONFIG)
    assert ground.height.shape == (40, 30) and np.allclose(ground.origin, 0.0)
    rng = np.random.default_rng(1)
    xy = rng.uniform([0.5, 0.5], [39.5, 29.5], (500, 2))
    error = ground.height_at(xy) - slope(xy)
    assert np.abs(error).max() < 0.03 and abs(np.median(error)) < 0.005
    centres = cell_centres(ground)
    in_box = (centres[:, 0] > 10) & (centres[:, 0] < 14) & (centres[:, 1] > 10) & (centres[:, 1] < 13)
    free = ground.is_free(centres)
    assert not free[in_box].any()
    assert free[~in_box].all()
    assert not ground.is_free(np.array([[-1.0, 5.0], [5.0, 31.0]])).any()  # outside the grid
    assert np.isnan(ground.height_at(np.array([[-1.0, 5.0], [41.0, 5.0]]))).all()


def test_a_raised_roof_over_no_ground_is_not_ground():
    ground = GroundMap.from_points(world(hole=True), CONFIG)
    centres = cell_centres(ground)
    under = (centres[:, 0] > 24) & (centres[:, 0] < 28) & (centres[:, 1] > 4) & (centres[:, 1] < 8)
    h = ground.height_at(centres)
    # the roof's cells are no ground at 1.6 m: they are empty or filled from the ground around, never the roof
    assert np.all(np.isnan(h[under]) | (np.abs(h[under] - slope(centres[under])) < 0.05))
    assert not ground.is_free(centres[under]).any()  # the roof stands in their clearance band


def test_holes_between_ground_are_filled_and_an_open_side_is_not():
    ground_points = world()
    # a 2 m hole in the plane (a blind disc): filled; the ground beyond x = 36 removed: not filled outward
    xy = ground_points[:, :2]
    hole = (np.abs(xy[:, 0] - 30) < 1) & (np.abs(xy[:, 1] - 20) < 1)
    ground = GroundMap.from_points(ground_points[~hole & (xy[:, 0] < 36)], CONFIG)
    filled = np.array([[29.5, 19.5], [30.5, 20.5]])
    assert np.abs(ground.height_at(filled) - slope(filled)).max() < 0.03
    assert ground.is_free(filled).all()
    assert ground.height.shape[0] == 36 and np.isfinite(ground.height[-1]).all()


def test_sample_free_is_uniform_over_free_cells_only():
    ground = GroundMap.from_points(world(), CONFIG)
    xy = ground.sample_free(20000, np.random.default_rng(0))
    assert xy.shape == (20000, 2) and ground.is_free(xy).all()
    i, j = np.floor((xy - ground.origin) / ground.cell).astype(int).T
    counts = np.bincount(i * ground.free.shape[1] + j, minlength=ground.free.size)[ground.free.ravel()]
    expected = 20000 / ground.free.sum()
    assert abs(counts.mean() - expected) < 1e-9 and counts.std() < 3 * np.sqrt(expected)
    assert len(np.unique(np.round(xy, 3), axis=0)) > 19000  # spread within the cells, not their centres


def lidar_scene(roll: float, pitch: float, height: float, seed: int = 0) -> np.ndarray:
    """Scan points (lidar frame) of a level ground `height` m below a lidar tilted by roll and pitch (rad), with
    a wall and a car-sized box standing on it, 2 cm noise."""
    rng = np.random.default_rng(seed)
    r, a = np.sqrt(rng.uniform(2**2, 40**2, 20000)), rng.uniform(0, 2 * np.pi, 20000)
    ground = np.c_[r * np.cos(a), r * np.sin(a), np.zeros_like(r)]
    wall = np.c_[rng.uniform(-20, 20, 5000), np.full(5000, 12.0), rng.uniform(0, 6, 5000)]
    box = np.c_[rng.uniform(5, 9, 2000), rng.uniform(-4, -2, 2000), rng.uniform(0, 1.5, 2000)]
    world_points = np.concatenate([ground, wall, box]) + rng.normal(0, 0.02, (27000, 3))
    R = rpy_matrix(roll, pitch, 0.7)  # the lidar's rotation in the world (yaw arbitrary)
    return ((world_points - [0, 0, height]) @ R).astype(np.float32)  # R^T (p - t), row-wise


@pytest.mark.parametrize("roll_deg, pitch_deg, height", [(0.0, 0.0, 1.73), (3.0, -2.0, 1.8), (-6.0, 4.5, 2.5)])
def test_level_scan_recovers_roll_pitch_and_height(roll_deg, pitch_deg, height):
    points = lidar_scene(np.radians(roll_deg), np.radians(pitch_deg), height)
    R, h = level_scan(points, CONFIG)
    assert abs(h - height) < 0.02
    R_true = rpy_matrix(np.radians(roll_deg), np.radians(pitch_deg), 0.0)  # yaw untouched
    assert rotation_angle_deg(R_true.T @ R) < 0.2
    assert abs(np.arctan2(R[1, 0], R[0, 0])) < 1e-9  # R is Ry Rx: no yaw of its own


def test_pose_on_ground_stands_the_levelled_lidar_on_the_map():
    ground = GroundMap.from_points(world(), CONFIG)
    R = rpy_matrix(0.02, -0.01, 0.0)
    T = pose_on_ground(ground, 20.3, 7.1, 1.2, R, 1.75)
    assert np.allclose(T[:3, :3], rpy_matrix(0.0, 0.0, 1.2) @ R)
    assert abs(T[2, 3] - (slope(np.array([[20.3, 7.1]]))[0] + 1.75)) < 0.03
    assert np.allclose(T[:2, 3], [20.3, 7.1]) and np.allclose(T[3], [0, 0, 0, 1])
    with pytest.raises(FieldlocError) as e:
        pose_on_ground(ground, -5.0, 7.1, 0.0, R, 1.75)
    assert e.value.code == "POSE_OFF_GROUND"


def test_no_ground_is_an_error():
    rng = np.random.default_rng(0)
    wall = np.c_[rng.uniform(0, 20, 5000), np.zeros(5000), rng.uniform(0, 5, 5000)]  # a wall, no ground
    with pytest.raises(FieldlocError) as e:
        GroundMap.from_points(wall, CONFIG)
    assert e.value.code == "MAP_NO_GROUND"
    with pytest.raises(FieldlocError) as e:
        GroundMap.from_points(np.empty((0, 3)), CONFIG)
    assert e.value.code == "MAP_NO_GROUND"
    # a scan of walls only (a lidar 30 deg tilted sees no ground it could take for level), and an empty one
    sphere = rng.normal(size=(20000, 3))
    sphere = 10 * sphere / np.linalg.norm(sphere, axis=1, keepdims=True)
    for scan in (sphere.astype(np.float32), np.empty((0, 3), np.float32),
                 lidar_scene(np.radians(30.0), 0.0, 1.8)):
        with pytest.raises(FieldlocError) as e:
            level_scan(scan, CONFIG)
        assert e.value.code == "SCAN_NO_GROUND"
    with pytest.raises(FieldlocError) as e:
        GroundMap(1.0, np.zeros(2), np.full((2, 2), np.nan), np.zeros((2, 2), bool)).sample_free(1, rng)
    assert e.value.code == "MAP_NO_FREE_SPACE"
