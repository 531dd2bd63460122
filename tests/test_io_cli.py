"""Readers, bad input, and the CLI end to end on a small dataset made from real KITTI scans at run time."""

import json
import shutil

import laspy
import numpy as np
import pytest

from fieldloc.matching.cloud import read_points, write_pcd
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.o3d import o3d
from fieldloc.matching.preprocess import clean_and_crop, voxel_downsample, voxel_points
from fieldloc.service.datasets.kitti import open_dataset, read_kitti_poses

from conftest import fieldloc, plane_points


def test_readers_agree(tmp_path):
    points = plane_points(300).astype(np.float32)
    write_pcd(tmp_path / "a.pcd", points)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    o3d.io.write_point_cloud(str(tmp_path / "a.ply"), cloud)
    np.c_[points, np.zeros(len(points), np.float32)].astype(np.float32).tofile(tmp_path / "a.bin")
    las = laspy.create(point_format=0, file_version="1.2")
    las.header.scales = [0.001] * 3
    las.header.offsets = [0, 0, 0]
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    las.write(tmp_path / "a.laz")
    for name, tol in (("a.pcd", 0), ("a.ply", 1e-6), ("a.bin", 0), ("a.laz", 6e-4)):
        assert np.allclose(read_points(tmp_path / name), points, atol=tol + 1e-7), name


def test_truncated_pcd_and_unknown_format(tmp_path):
    write_pcd(tmp_path / "a.pcd", plane_points(300))
    data = (tmp_path / "a.pcd").read_bytes()
    (tmp_path / "cut.pcd").write_bytes(data[: len(data) - 100])
    with pytest.raises(FieldlocError, match="cut.pcd: truncated PCD") as e:
        read_points(tmp_path / "cut.pcd")
    assert e.value.code == "CLOUD_UNREADABLE"
    with pytest.raises(FieldlocError, match="a.xyz"):
        read_points(tmp_path / "a.xyz")


def test_nonfinite_dropped_and_counted_and_empty_scan():
    points = np.array([[5, 0, 0], [np.nan, 1, 1], [np.inf, 0, 0], [0.5, 0, 0], [0, 6, 0]], np.float32)
    pre = clean_and_crop(points, 1.0, 80.0)
    assert pre.dropped_nonfinite == 2 and len(pre.points) == 2
    with pytest.raises(FieldlocError) as e:
        clean_and_crop(np.array([[0.5, 0, 0], [np.nan, 0, 0]], np.float32), 1.0, 80.0, name="s.laz")
    assert e.value.code == "SCAN_EMPTY" and "s.laz" in e.value.message


def test_voxel_downsample_centroids():
    points = np.array([[0.1, 0.1, 0.1], [0.3, 0.3, 0.3], [1.5, 0.2, 0.2]], np.float32)
    out = voxel_downsample(points, 1.0)
    assert len(out) == 2 and np.allclose(sorted(out[:, 0]), [0.2, 1.5])


def test_voxel_points_nearest_the_centroid():
    # voxel (0, 0, 0): an L of three points, centroid (0.3, 0.3, 0.1) on neither leg; its nearest point is (0.1,
    # 0.1, 0.1) at 0.283 m (the others 0.5 and 0.5); voxel (1, 0, 0): a single point
    points = np.array([[0.1, 0.1, 0.1], [0.7, 0.1, 0.1], [1.5, 0.2, 0.2], [0.1, 0.7, 0.1]], np.float32)
    out, counts = voxel_points(points, 1.0, "nearest")
    centroids, centroid_counts = voxel_points(points, 1.0, "centroid")
    assert np.allclose(centroids, [[0.3, 0.3, 0.1], [1.5, 0.2, 0.2]]) and counts.tolist() == [3, 1]
    assert np.array_equal(out, points[[0, 2]]) and np.array_equal(counts, centroid_counts)
    assert out.dtype == points.dtype


def test_query_points_take_a_planar_voxels_centroid():
    """`surface`: a voxel of points on a plane (noisy across it) is its centroid, on the plane with the noise
    averaged; a corner's voxel (two faces) is its point nearest the centroid; query_points weighs the corner's by
    matcher.edge_weight. The planarity test's closed-form eigenvalues equal numpy's."""
    from fieldloc.matching.config import MatcherConfig
    from fieldloc.matching.preprocess import query_points
    from fieldloc.matching.voxels import _two_smallest_eigenvalues

    rng = np.random.default_rng(1)
    flat = np.c_[rng.uniform(0.05, 0.95, (50, 2)), 0.5 + rng.normal(0, 0.005, 50)]
    corner = np.concatenate([np.c_[rng.uniform(1.05, 1.95, 25), rng.uniform(0.05, 0.95, 25), np.full(25, 0.05)],
                             np.c_[np.full(25, 1.05), rng.uniform(0.05, 0.95, (25, 2))]])
    points = np.concatenate([flat, corner]).astype(np.float32)
    out, counts, planar = voxel_points(points, 1.0, "surface", planar=True)
    assert planar.tolist() == [True, False] and counts.tolist() == [50, 50]
    assert np.allclose(out[0], flat.mean(axis=0), atol=1e-6) and any(np.array_equal(out[1], p) for p in points[50:])
    q, w = query_points(points, MatcherConfig(edge_weight=0.25))
    assert np.array_equal(q, out) and w.tolist() == [50.0, 12.5]
    for _ in range(200):
        a = rng.normal(size=(3, 3)) * rng.uniform(0.001, 2, 3)
        c = a @ a.T
        assert np.allclose(_two_smallest_eigenvalues(c[0, 0], c[0, 1], c[0, 2], c[1, 1], c[1, 2], c[2, 2]),
                           np.linalg.eigvalsh(c)[:2], rtol=0, atol=1e-9 * np.abs(c).max())


@pytest.mark.slow
def test_poses_mismatch(kitti12, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(kitti12, bad)
    (bad / "poses.txt").write_text("\n".join((kitti12 / "poses.txt").read_text().splitlines()[:5]) + "\n")
    with pytest.raises(FieldlocError) as e:
        open_dataset(bad)
    assert e.value.code == "POSES_MISMATCH"
    r = fieldloc("map", "build", bad, "-o", tmp_path / "m.pcd")
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "poses.txt: 5 poses for 12 scans" in r.stderr
    assert not (tmp_path / "m.pcd").exists()


@pytest.mark.slow
def test_cli_map_field_localize(kitti12, tmp_path):
    assert fieldloc("--version").stdout.startswith("fieldloc ")
    map_file = tmp_path / "map.pcd"
    r = fieldloc("map", "build", kitti12, "--every", "2", "--offset", "0", "--voxel", "0.2", "-o", map_file)
    assert r.returncode == 0, r.stderr
    assert len(read_points(map_file)) > 50_000
    r = fieldloc("field", "build", map_file)
    assert r.returncode == 0 and "built" in r.stdout, r.stderr
    r = fieldloc("field", "build", map_file)
    assert "loaded" in r.stdout
    traj = tmp_path / "traj.txt"
    r = fieldloc("localize", kitti12, "--map", map_file, "--every", "2", "--offset", "1", "-o", traj)
    assert r.returncode == 0, r.stderr
    est = read_kitti_poses(traj)
    gt = read_kitti_poses(kitti12 / "poses.txt")[1::2]
    assert len(est) == 6
    assert max(np.linalg.norm(a[:3, 3] - b[:3, 3]) for a, b in zip(est, gt)) < 0.25
    r = fieldloc("localize", kitti12, "--map", tmp_path / "none.pcd", "-o", tmp_path / "t2.txt")
    assert r.returncode == 2 and "none.pcd" in r.stderr and not (tmp_path / "t2.txt").exists()


@pytest.mark.slow
def test_cli_empty_map_and_bad_config(tmp_path):
    write_pcd(tmp_path / "empty.pcd", np.zeros((0, 3)))
    r = fieldloc("field", "build", tmp_path / "empty.pcd")
    assert r.returncode == 2 and "MAP_EMPTY" in r.stderr
    (tmp_path / "c.yaml").write_text("matcher: {nope: 1}\n")
    r = fieldloc("field", "build", tmp_path / "empty.pcd", "--config", tmp_path / "c.yaml")
    assert r.returncode == 2 and "matcher.nope: unknown key" in r.stderr


@pytest.mark.slow
def test_cli_bench_smoke(kitti12, tmp_path):
    out = tmp_path / "bench.json"
    r = fieldloc("bench", kitti12, "--limit", "3", "--peers", "small_vgicp", "--json", out)
    assert r.returncode == 0, r.stderr
    result = json.loads(out.read_text())
    assert result["queries_scored"] == 3 and set(result["methods"]) == {"fieldloc", "small_vgicp"}
    p1, p2 = result["methods"]["fieldloc"]["p1"], result["methods"]["fieldloc"]["p2"]
    assert p1["success_rate"] == 1.0 and p1["failed"] == [] and not p2["diverged"]
    # real KITTI scans: errors at the ground truth's own noise level
    assert p1["median_trans_m"] < 0.1 and p1["median_rot_deg"] < 0.3 and p2["ate_rmse_m"] < 0.15
    assert result["field"]["bytes"] > 0 and result["map"]["points"] > 0


@pytest.mark.slow
def test_cli_demo_synthetic():
    r = fieldloc("demo", "--scans", "16")
    assert r.returncode == 0, r.stderr
    summary = [line for line in r.stdout.splitlines() if line.startswith("summary")][0]
    ate = float(summary.split("ATE RMSE ")[1].split()[0])
    assert ate < 0.2


def test_kitti_odometry_layout(tmp_path):
    """sequences/NN/velodyne/*.bin with calib.txt's Tr and poses/NN.txt (camera poses) beside sequences/."""
    seq = tmp_path / "sequences" / "07"
    (seq / "velodyne").mkdir(parents=True)
    (tmp_path / "poses").mkdir()
    rng = np.random.default_rng(0)
    clouds = [rng.normal(0, 10, (50, 4)).astype(np.float32) for _ in range(3)]
    for k, c in enumerate(clouds):
        c.tofile(seq / "velodyne" / f"{k:06d}.bin")
    Tr = np.array([[0, -1, 0, 0.1], [0, 0, -1, -0.05], [1, 0, 0, -0.3], [0, 0, 0, 1.0]])  # velodyne -> camera 0
    (seq / "calib.txt").write_text("P0: " + " ".join(["0"] * 12) + "\nTr: " + " ".join(map(str, Tr[:3].ravel())) + "\n")
    cam = [np.eye(4), np.eye(4), np.eye(4)]
    cam[1][2, 3], cam[2][2, 3] = 1.0, 2.0  # the camera drives along its z (forward)
    (tmp_path / "poses" / "07.txt").write_text("".join(" ".join(map(str, T[:3].ravel())) + "\n" for T in cam))
    (seq / "times.txt").write_text("0.0\n0.1\n0.2\n")
    ds = open_dataset(seq)
    assert len(ds) == 3 and ds.stamp(2) == pytest.approx(0.2)
    np.testing.assert_allclose(ds.scan(1), clouds[1][:, :3])
    np.testing.assert_allclose(ds.poses[2][:3, 3], [2.0, 0.0, 0.0], atol=1e-12)  # forward is the velodyne's x
    (seq / "calib.txt").write_text("P0: 1 2 3\n")
    with pytest.raises(FieldlocError) as e:
        open_dataset(seq)
    assert e.value.code == "CALIB_INVALID" and "calib.txt" in e.value.message


def test_atomic_write_mode_follows_umask(tmp_path):
    """The renamed temporary file gets the mode a plain open() would (mkstemp makes it 0600)."""
    import os

    from fieldloc.matching.atomic import atomic_write_text

    atomic_write_text(tmp_path / "a.txt", "x\n")
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o666 & ~umask
    assert (tmp_path / "a.txt").read_text() == "x\n" and len(list(tmp_path.iterdir())) == 1
