"""Global localisation by branch and bound: the bound never below the score inside its box, the true pose found
in a simulated street and on real KITTI scans, an ambiguous world refused, and `fieldloc relocalize`'s errors."""

import sys

import numpy as np
import pytest

from fieldloc.matching import kernels
from fieldloc.matching.cloud import write_pcd
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.field import LikelihoodField
from fieldloc.matching.ground import GroundMap
from fieldloc.matching.maps import merge_scans
from fieldloc.matching.matcher import ScanMatcher
from fieldloc.matching.se3 import inverse, pose_error, pose_from_xyzrpy, rpy_matrix, transform_points
from fieldloc.matching.search import BoundGrids, Quadtree, bound_grids, box_bounds, global_search
from fieldloc.service.config import Config
from fieldloc.service.datasets.kitti import open_dataset

from conftest import KITTI

CONFIG = Config()


def box(cx: float, cy: float, sx: float, sy: float, sz: float, step: float = 0.2) -> np.ndarray:
    """Points 0.2 m apart on the four sides and the top of a box standing on z = 0."""
    u = lambda a, b: np.arange(a, b + 1e-9, step)  # noqa: E731
    x0, x1, y0, y1 = cx - sx / 2, cx + sx / 2, cy - sy / 2, cy + sy / 2
    xs, ys, zs = u(x0, x1), u(y0, y1), u(0.2, sz)
    sides = [np.c_[np.repeat(xs, len(zs)), np.full(len(xs) * len(zs), y), np.tile(zs, len(xs))] for y in (y0, y1)]
    sides += [np.c_[np.full(len(ys) * len(zs), x), np.repeat(ys, len(zs)), np.tile(zs, len(ys))] for x in (x0, x1)]
    top = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    return np.concatenate(sides + [np.c_[top, np.full(len(top), sz)]])


def ground_plane(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    g = np.mgrid[x0:x1:0.2, y0:y1:0.2].reshape(2, -1).T
    return np.c_[g, 0.01 * g[:, 0]]  # a 1 % slope


def box_world(seed: int) -> np.ndarray:
    """A 100 x 40 m yard with 30 boxes of random size and place (0.5-4 m high), none within 3 m of y = 0."""
    rng = np.random.default_rng(seed)
    parts = [ground_plane(0, 100, -20, 20)]
    for _ in range(30):
        cx, cy = rng.uniform(2, 98), rng.choice([-1, 1]) * rng.uniform(4, 18)
        parts.append(box(cx, cy, *rng.uniform(1, 5, 2), rng.uniform(0.5, 4)) + [0, 0, 0.01 * cx])
    return np.concatenate(parts)


def periodic_world(period: float = 20.0, copies: int = 10) -> np.ndarray:
    """A street whose three boxes a side repeat every `period` m: every copy's surroundings look alike."""
    parts = [ground_plane(0, period * copies, -15, 15)]
    for k in range(copies):
        for cx, cy, sx, sy, sz in ((3, 8, 2, 3, 3), (11, 10, 4, 2, 1.5), (16, -9, 3, 3, 2.5), (6, -7, 1, 1, 4)):
            parts.append(box(k * period + cx, cy, sx, sy, sz) + [0, 0, 0.01 * (k * period + cx)])
    return np.concatenate(parts)


def point_scan(world: np.ndarray, T_map_lidar: np.ndarray, radius: float = 30.0, seed: int = 0) -> np.ndarray:
    """A scan-like sample (lidar frame, 2 cm noise) of the world points within `radius` m of the lidar."""
    near = world[np.linalg.norm(world[:, :2] - T_map_lidar[:2, 3], axis=1) < radius]
    near = near + np.random.default_rng(seed).normal(0, 0.02, near.shape)
    return transform_points(inverse(T_map_lidar), near).astype(np.float32)


@pytest.fixture(scope="module")
def yard():
    world = box_world(3)
    field = LikelihoodField.build(world, CONFIG.field)
    return world, field, GroundMap.from_points(world, CONFIG.ground)


def test_the_bound_is_never_below_the_score_at_any_pose_in_its_box(yard):
    world, field, ground = yard
    grid = field.levels[CONFIG.relocalize.level]
    rng = np.random.default_rng(0)
    points = point_scan(world, pose_from_xyzrpy(50, 0, 1.7, 0, 0, 0)).astype(np.float64)
    points = np.ascontiguousarray(points[rng.choice(len(points), 300, replace=False)])
    model = CONFIG.model
    leaf, heights = 1.5, 3
    bounds = BoundGrids(grid, CONFIG, leaf, heights)
    for h in range(heights + 1):
        size = leaf * 2**h
        for _ in range(40):
            x0, y0 = rng.uniform(-10, 100, 2)  # anywhere, also half off the map
            zlo = rng.uniform(-1, 3)
            zhi = zlo + rng.uniform(0, 2)
            yaw = rng.uniform(-np.pi, np.pi)
            q = np.ascontiguousarray(points @ rpy_matrix(0, 0, yaw).T)
            b = box_bounds(q, np.array([x0]), np.array([y0]), np.array([zlo]), np.array([zhi]), bounds.pooled[h],
                           grid.origin, 1 / grid.resolution, bounds.pad, bounds.floor_value)[0]
            t = np.c_[rng.uniform(x0, x0 + size, 60), rng.uniform(y0, y0 + size, 60), rng.uniform(zlo, zhi, 60)]
            t[:4] = [[x0, y0, zlo], [x0 + size, y0 + size, zhi], [x0, y0 + size, zhi], [x0 + size, y0, zlo]]
            s = kernels.scores(q, np.repeat(np.eye(3)[None], 60, 0), np.ascontiguousarray(t), grid.args(),
                               grid.sigma_hit, model.z_hit, model.z_rand / model.z_max)
            assert b >= s.max(), (h, b, s.max())
    # the pooling is what makes it a bound: a 48 m box around the scan's true place, bounded by the grid pooled
    # for one leaf (1.5 m), falls below the score at the true translation inside it
    violations = 0
    for _ in range(20):
        x0, y0 = 50 - rng.uniform(10, 30), -rng.uniform(10, 30)
        b = box_bounds(points, np.array([x0]), np.array([y0]), np.array([1.7]), np.array([1.7]), bounds.pooled[0],
                       grid.origin, 1 / grid.resolution, bounds.pad, bounds.floor_value)[0]
        s = kernels.scores(points, np.eye(3)[None], np.array([[50.0, 0.0, 1.7]]), grid.args(), grid.sigma_hit,
                           model.z_hit, model.z_rand / model.z_max)
        violations += s[0] > b
    assert violations >= 15


def test_quadtree_boxes_cover_their_leaves_ground_range(yard):
    _, _, ground = yard
    tree = Quadtree(ground, 2.0, 3, False)
    for h in range(1, 4):
        lo, hi, valid = tree.lo[h], tree.hi[h], tree.valid[h]
        n = 2**h
        z = tree.z.reshape(lo.shape[0], n, lo.shape[1], n)
        assert np.array_equal(valid, np.isfinite(z).any(axis=(1, 3)))
        assert (lo[valid] <= np.where(np.isnan(z), np.inf, z).min(axis=(1, 3))[valid]).all()
        assert (hi[valid] >= np.where(np.isnan(z), -np.inf, z).max(axis=(1, 3))[valid]).all()
    T = pose_from_xyzrpy(50, 0, 0, 0, 0, 0)
    near = Quadtree(ground, 2.0, 3, False, (T, 10.0))
    centres = ground.origin + (np.argwhere(np.isfinite(near.z)) + 0.5) * 2.0
    assert len(centres) > 50 and np.linalg.norm(centres - [50, 0], axis=1).max() <= 10.0


def test_the_search_level_must_be_a_distance_level(yard):
    _, field, ground = yard
    for level in (3, 4):  # the surface level, and none
        with pytest.raises(FieldlocError) as e:
            bound_grids(field, ground, Config.model_validate({"relocalize": {"level": level}}))
        assert e.value.code == "CONFIG_INVALID" and "relocalize.level" in e.value.message


def test_yard_found_with_no_prior_and_near_a_pose(yard):
    world, field, ground = yard
    matcher = ScanMatcher(field, CONFIG.matcher, CONFIG.model)
    T_true = pose_from_xyzrpy(37.3, 1.1, 0.373 + 1.8, 0.0, 0.0, np.radians(123.0))
    scan = point_scan(world, T_true)
    result = global_search(field, ground, scan, matcher, CONFIG)
    meters, degrees = pose_error(T_true, result.candidates[0].T_map_lidar)
    assert result.accepted, result.reason
    assert meters < 0.1 and degrees < 0.5
    near = global_search(field, ground, scan, matcher, CONFIG,
                         near=(pose_from_xyzrpy(45, 5, 0, 0, 0, 0), 15.0))
    assert near.accepted and pose_error(T_true, near.candidates[0].T_map_lidar)[0] < 0.1
    assert all(np.hypot(*(k.T_leaf[:2, 3] - [45, 5])) <= 15.0 for k in near.candidates)


def test_a_repeated_street_is_ambiguous_and_refused():
    world = periodic_world()
    field = LikelihoodField.build(world, CONFIG.field)
    ground = GroundMap.from_points(world, CONFIG.ground)
    T_true = pose_from_xyzrpy(101.0, 0.5, 1.01 + 1.8, 0.0, 0.0, np.radians(10.0))
    result = global_search(field, ground, point_scan(world, T_true, radius=25.0), ScanMatcher(
        field, CONFIG.matcher, CONFIG.model), CONFIG)
    assert not result.accepted and result.reason.startswith("ambiguous"), result.reason
    # the places it weighed are copies of the true one, a period apart
    offsets = sorted(round((k.T_map_lidar[0, 3] - T_true[0, 3]) / 20.0) for k in result.candidates[:2])
    assert len(result.candidates) >= 2 and len(set(offsets)) == 2
    assert all(pose_error(T_true, k.T_map_lidar)[1] < 1.0 for k in result.candidates[:2])


@pytest.mark.slow
def test_simulated_street_found_with_no_prior():
    from fieldloc.service.datasets.synthetic import simulate_dataset

    scans, poses = simulate_dataset(31, seed=0, spacing=2.0)
    world = merge_scans(zip(scans[::2], poses[::2]), 0.2, 1.5, 80.0)
    field = LikelihoodField.build(world, CONFIG.field)
    ground = GroundMap.from_points(world, CONFIG.ground)
    matcher = ScanMatcher(field, CONFIG.matcher, CONFIG.model)
    for i in (5, 15, 25):
        result = global_search(field, ground, scans[i], matcher, CONFIG)
        meters, degrees = pose_error(poses[i], result.candidates[0].T_map_lidar)
        assert result.accepted, (i, result.reason)
        assert meters < 0.2 and degrees < 1.0, (i, meters, degrees)


@pytest.mark.skipif(not KITTI.is_dir(), reason="shared KITTI key frames not present")
def test_real_kitti_scans_found_in_a_map_of_their_neighbours(kitti12):
    ds = open_dataset(kitti12)
    world = merge_scans(((ds.scan(i), ds.poses[i]) for i in range(0, 12, 2)), 0.2, 1.5, 80.0)
    field = LikelihoodField.build(world, CONFIG.field)
    ground = GroundMap.from_points(world, CONFIG.ground)
    matcher = ScanMatcher(field, CONFIG.matcher, CONFIG.model)
    for i in (3, 7):
        result = global_search(field, ground, ds.scan(i), matcher, CONFIG)
        meters, degrees = pose_error(ds.poses[i], result.candidates[0].T_map_lidar)
        assert result.accepted, (i, result.reason)
        assert meters < 0.5 and degrees < 2.0, (i, meters, degrees)


def _main(monkeypatch, capsys, *args) -> tuple[int, str, str]:
    from fieldloc.service.cli import main

    monkeypatch.setattr(sys, "argv", ["fieldloc", *map(str, args)])
    with pytest.raises(SystemExit) as e:
        main()
    out = capsys.readouterr()
    return e.value.code, out.out, out.err


@pytest.mark.slow
def test_relocalize_cli_prints_candidates_and_refuses_bad_input(tmp_path, monkeypatch, capsys, yard):
    world, _, _ = yard
    root = tmp_path / "ds"
    (root / "scans").mkdir(parents=True)
    T = pose_from_xyzrpy(61.7, -1.2, 0.617 + 1.8, 0.0, 0.0, np.radians(-40.0))
    write_pcd(root / "scans" / "000000.pcd", point_scan(world, T))
    sphere = np.random.default_rng(0).normal(size=(5000, 3))
    write_pcd(root / "scans" / "000001.pcd", 10 * sphere / np.linalg.norm(sphere, axis=1, keepdims=True))
    (root / "poses.txt").write_text("\n".join(" ".join(f"{v:.9f}" for v in P[:3].ravel()) for P in (T, T)) + "\n")
    write_pcd(tmp_path / "map.pcd", world)
    code, out, err = _main(monkeypatch, capsys, "relocalize", root, "--map", tmp_path / "map.pcd", "--scan", 0)
    assert code in (0, None), err
    lines = out.splitlines()
    assert lines[0] == "scan 0" and lines[1].split()[:3] == ["rank", "x", "y"] and "err_m" in lines[1]
    first = lines[2].split()
    assert first[0] == "1" and abs(float(first[1]) - 61.7) < 0.1 and float(first[-2]) < 0.1
    assert lines[-1].startswith("accepted:")
    code, out, err = _main(monkeypatch, capsys, "relocalize", root, "--map", tmp_path / "map.pcd", "--scan", 0,
                           "--scan", 0)
    assert code in (0, None) and out.splitlines()[-1].endswith("accepted within 0.5 m and 2 deg: 2 of 2"), out

    wall = np.c_[np.random.default_rng(1).uniform(0, 20, (4000, 1)), np.zeros((4000, 1)),
                 np.random.default_rng(2).uniform(0, 5, (4000, 1))]
    write_pcd(tmp_path / "wall.pcd", wall)
    cases = [(("--scan", 2), "SCAN_INDEX"), (("--scan", -1), "SCAN_INDEX"), (("--scan", 1), "SCAN_NO_GROUND"),
             (("--scan", 0, "--near", "1 2 3"), "NEAR_INVALID"), (("--scan", 0, "--radius", "5"), "NEAR_INVALID"),
             (("--scan", 0, "--near", "-50 2 3 0 0 0", "--radius", "5"), "SEARCH_EMPTY")]
    for extra, code_name in cases:
        code, _, err = _main(monkeypatch, capsys, "relocalize", root, "--map", tmp_path / "map.pcd", *extra)
        assert code == 2 and code_name in err and len(err.strip().splitlines()) == 1, (extra, err)
    for map_file, code_name in ((tmp_path / "missing.pcd", "MAP_UNREADABLE"), (tmp_path / "wall.pcd", "MAP_NO_GROUND")):
        code, _, err = _main(monkeypatch, capsys, "relocalize", root, "--map", map_file, "--scan", 0)
        assert code == 2 and code_name in err, err
