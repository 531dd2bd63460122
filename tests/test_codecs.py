"""The wire contract: PointCloud2 and PoseWithCovarianceStamped built and read with rosbags independently of the
codecs, bad scans with their codes, and the covariance conversion against sampled perturbations."""

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.se3 import inverse, pose_from_xyzrpy, se3_exp, se3_log, so3_log
from fieldloc.service.transport.codecs import (
    check_robot_id,
    covariance_from_ros,
    covariance_to_ros,
    decode_json,
    decode_pose,
    decode_scan,
    encode_pose,
    encode_scan,
    matrix_from_quat,
    quat_from_matrix,
)
from fieldloc.service.transport.track import lidar_to_base

ts = get_typestore(Stores.ROS2_HUMBLE)
PointField = ts.types["sensor_msgs/msg/PointField"]
F32, U16, U32, F64 = 7, 4, 6, 8


def cloud(fields, dtype, records, height=1, row_pad=0, dense=True, sec=12, nanosec=345_678_901, bigendian=False,
          data=None):
    """CDR of a PointCloud2 made with rosbags alone: `records` a structured array of `dtype`, rows padded."""
    width = len(records) // height
    rows = records.view(np.uint8).reshape(height, width * dtype.itemsize)
    rows = np.concatenate([rows, np.zeros((height, row_pad), np.uint8)], axis=1)
    msg = ts.types["sensor_msgs/msg/PointCloud2"](
        ts.types["std_msgs/msg/Header"](ts.types["builtin_interfaces/msg/Time"](sec, nanosec), "velodyne"),
        height, width, [PointField(n, o, t, 1) for n, o, t in fields], bigendian, dtype.itemsize,
        rows.shape[1], rows.reshape(-1) if data is None else data, dense)
    return bytes(ts.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))


# an Ouster/Velodyne-like layout: intensity first, a uint16 ring, x y z after, a float32 time, padding to 32 bytes
LAYOUT = np.dtype({"names": ["intensity", "ring", "x", "y", "z", "time"],
                   "formats": ["<f4", "<u2", "<f4", "<f4", "<f4", "<f4"], "offsets": [0, 4, 8, 12, 16, 20],
                   "itemsize": 32})
FIELDS = [("intensity", 0, F32), ("ring", 4, U16), ("x", 8, F32), ("y", 12, F32), ("z", 16, F32), ("time", 20, F32)]


def records(n=40, seed=0):
    rng = np.random.default_rng(seed)
    r = np.zeros(n, LAYOUT)
    for c in "xyz":
        r[c] = rng.uniform(-20, 20, n)
    r["intensity"], r["ring"], r["time"] = rng.uniform(0, 1, n), np.arange(n) % 64, np.linspace(0, 0.1, n)
    return r


def test_pointcloud2_any_layout_rows_and_time_field():
    r = records(40)
    scan = decode_scan(cloud(FIELDS, LAYOUT, r, height=4, row_pad=8, dense=True))
    assert scan.points.dtype == np.float32 and scan.points.shape == (40, 3)
    assert np.array_equal(scan.points, np.c_[r["x"], r["y"], r["z"]])
    assert np.allclose(scan.times, r["time"]) and scan.times.dtype == np.float64
    assert (scan.sec, scan.nanosec, scan.frame_id) == (12, 345_678_901, "velodyne")
    # big-endian data (is_bigendian) and an Ouster uint32 nanosecond `t`
    be = np.dtype({"names": ["x", "y", "z", "t"], "formats": [">f4", ">f4", ">f4", ">u4"],
                   "offsets": [0, 4, 8, 12], "itemsize": 16})
    rb = np.zeros(5, be)
    rb["x"], rb["y"], rb["z"], rb["t"] = [1, 2, 3, 4, 5], 2.5, -1, [0, 1_000, 2_000_000, 3, 50_000_000]
    scan = decode_scan(cloud([("x", 0, F32), ("y", 4, F32), ("z", 8, F32), ("t", 12, U32)], be, rb, bigendian=True))
    assert np.allclose(scan.points[:, 0], [1, 2, 3, 4, 5]) and np.allclose(scan.points[:, 1], 2.5)
    assert np.allclose(scan.times, [0, 1e-6, 2e-3, 3e-9, 0.05])


def test_encode_scan_read_by_rosbags():
    points = np.random.default_rng(1).normal(0, 10, (30, 3)).astype(np.float32)
    times = np.linspace(100.0, 100.1, 30)
    msg = ts.deserialize_cdr(encode_scan(points, (1_700_000_000, 999_999_999), times), "sensor_msgs/msg/PointCloud2")
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_700_000_000, 999_999_999)
    assert [(f.name, f.datatype, f.count) for f in msg.fields] == [("x", F32, 1), ("y", F32, 1), ("z", F32, 1),
                                                                  ("t", F64, 1)]
    assert msg.width * msg.height == 30 and msg.row_step == msg.point_step * 30 and not msg.is_bigendian
    rec = np.frombuffer(msg.data.tobytes(), np.dtype({"names": ["x", "y", "z", "t"], "formats": ["<f4"] * 3 + ["<f8"],
                                                      "offsets": [f.offset for f in msg.fields],
                                                      "itemsize": msg.point_step}))
    assert np.array_equal(np.c_[rec["x"], rec["y"], rec["z"]], points) and np.array_equal(rec["t"], times)


def bad(code, payload, **kw):
    with pytest.raises(FieldlocError) as e:
        decode_scan(payload, name="r1/scan", **kw)
    assert e.value.code == code and "r1/scan" in e.value.message, e.value
    return e.value


def test_bad_scans_have_stable_codes():
    r = records(40)
    good = cloud(FIELDS, LAYOUT, r)
    bad("DECODE_FAILED", b"\x00\x01\x00\x00not a cloud")
    bad("DECODE_FAILED", good[: len(good) // 2])
    bad("DECODE_FAILED", b"\x00\x00\x00\x00" + good[4:])  # big-endian CDR encapsulation
    bad("DECODE_FAILED", b"")
    no_z = [f for f in FIELDS if f[0] != "z"]
    bad("SCAN_FIELDS", cloud(no_z, LAYOUT, r))
    z_f64 = [(n, o, F64 if n == "z" else t) for n, o, t in FIELDS]
    bad("SCAN_FIELDS", cloud(z_f64, LAYOUT, r))
    bad("SCAN_SIZE", cloud(FIELDS, LAYOUT, r, data=np.zeros(40 * 32 - 1, np.uint8)))  # data shorter than stated
    beyond = [(n, 30 if n == "y" else o, t) for n, o, t in FIELDS]  # y would run past point_step
    bad("SCAN_SIZE", cloud(beyond, LAYOUT, r))
    nan = r.copy()
    nan["x"] = np.nan
    bad("SCAN_NONFINITE", cloud(FIELDS, LAYOUT, nan, dense=False))
    some = r.copy()
    some["y"][3] = np.inf
    assert "is_dense" in bad("SCAN_NONFINITE", cloud(FIELDS, LAYOUT, some, dense=True)).message
    assert np.isinf(decode_scan(cloud(FIELDS, LAYOUT, some, dense=False)).points[3, 1])  # the tracker drops it
    bad("SCAN_EMPTY", cloud(FIELDS, LAYOUT, r[:0]))
    bad("SCAN_TOO_LARGE", good, max_points=39)
    assert len(decode_scan(good, max_points=40).points) == 40


def test_pose_read_by_rosbags_and_back():
    T = pose_from_xyzrpy(1.5, -2.0, 0.3, 0.1, -0.2, 2.5)
    cov = np.arange(36, dtype=float).reshape(6, 6)
    msg = ts.deserialize_cdr(encode_pose(T, cov, (1_700_000_123, 5)), "geometry_msgs/msg/PoseWithCovarianceStamped")
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (1_700_000_123, 5, "map")
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    assert np.allclose([p.x, p.y, p.z], [1.5, -2.0, 0.3])
    x, y, z, w = q.x, q.y, q.z, q.w  # the rotation matrix of a unit quaternion, written out
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    assert np.allclose(R, T[:3, :3]) and np.array_equal(msg.pose.covariance, np.arange(36.0))  # row-major
    back = decode_pose(encode_pose(T, cov, 3.25))
    assert np.allclose(back.T, T) and np.array_equal(back.covariance, cov) and (back.sec, back.nanosec) == (3, 250_000_000)
    for broken in (b"\x00\x01\x00\x00\x01", encode_pose(T, cov, 1.0)[:-8]):
        with pytest.raises(FieldlocError) as e:
            decode_pose(broken)
        assert e.value.code == "DECODE_FAILED"
    nan_T = T.copy()
    nan_T[0, 3] = np.nan
    with pytest.raises(FieldlocError) as e:
        decode_pose(encode_pose(nan_T, cov, 1.0))
    assert e.value.code == "POSE_INVALID"


def random_covariance(rng, sigmas):
    A = rng.normal(0, 1, (6, 6))
    Q, _ = np.linalg.qr(A)
    return Q @ np.diag(np.asarray(sigmas) ** 2) @ Q.T


def test_covariance_to_ros_matches_sampled_perturbations():
    """GTSAM order, right perturbation T Exp(xi) -> ROS order: map-frame translation, rotation about map axes."""
    rng = np.random.default_rng(3)
    T = pose_from_xyzrpy(10.0, -4.0, 1.0, 0.2, -0.1, 2.0)
    cov = random_covariance(rng, [0.004, 0.006, 0.01, 0.02, 0.05, 0.03])
    xi = rng.multivariate_normal(np.zeros(6), cov, 40_000)
    samples = []
    for x in xi:
        Tp = T @ se3_exp(x)
        samples.append(np.r_[Tp[:3, 3] - T[:3, 3], so3_log(Tp[:3, :3] @ T[:3, :3].T)])
    sampled = np.cov(np.array(samples).T)
    ros = covariance_to_ros(T[:3, :3], cov)
    scale = np.sqrt(np.outer(np.diag(ros), np.diag(ros)))
    assert np.abs(sampled - ros).max() / scale.max() < 0.03
    assert np.abs((sampled - ros) / scale).max() < 0.05  # each entry, relative to its variances
    # the naive reorder alone (no rotation into the map frame) is visibly wrong here
    naive = np.block([[cov[3:, 3:], cov[3:, :3]], [cov[:3, 3:], cov[:3, :3]]])
    assert np.abs((sampled - naive) / scale).max() > 0.3
    assert np.allclose(covariance_from_ros(T[:3, :3], ros), cov)


@pytest.mark.slow
def test_lidar_to_base_matches_sampled_perturbations():
    rng = np.random.default_rng(4)
    T_map_lidar = pose_from_xyzrpy(3.0, 1.0, 1.8, 0.05, 0.02, 0.7)
    T_base_lidar = pose_from_xyzrpy(1.2, 0.0, 1.5, 0.0, 0.03, np.radians(90))
    cov = random_covariance(rng, [0.005, 0.005, 0.01, 0.03, 0.02, 0.02])
    T_map_base, cov_base = lidar_to_base(T_map_lidar, cov, T_base_lidar)
    assert np.allclose(T_map_base @ T_base_lidar, T_map_lidar)
    xi = rng.multivariate_normal(np.zeros(6), cov, 30_000)
    sampled = np.cov(np.array([se3_log(inverse(T_map_base) @ T_map_lidar @ se3_exp(x) @ inverse(T_base_lidar))
                               for x in xi]).T)
    scale = np.sqrt(np.outer(np.diag(cov_base), np.diag(cov_base)))
    assert np.abs((sampled - cov_base) / scale).max() < 0.05
    T_back, cov_back = lidar_to_base(T_map_base, cov_base, inverse(T_base_lidar))
    assert np.allclose(T_back, T_map_lidar) and np.allclose(cov_back, cov)


def test_json_and_robot_ids():
    assert decode_json(b'{"stamp": 1.5, "observations": []}', "LANDMARKS_INVALID", "x") == {"stamp": 1.5,
                                                                                          "observations": []}
    for payload in (b"{not json", b"\xff\xfe", b""):
        with pytest.raises(FieldlocError) as e:
            decode_json(payload, "LANDMARKS_INVALID", "r1/landmarks")
        assert e.value.code == "LANDMARKS_INVALID" and "r1/landmarks" in e.value.message
    assert check_robot_id("robot_7-B") == "robot_7-B"
    for robot in ("map", "robots", "a.b", "a b", "", "r/1"):
        with pytest.raises(FieldlocError) as e:
            check_robot_id(robot)
        assert e.value.code == "ROBOT_ID_INVALID"


def test_quaternions_are_scipys_bit_for_bit():
    """The codecs' numpy quaternion conversion gives scipy Rotation's numbers exactly (the wire's bytes as before):
    random rotations, nearly orthogonal matrices (scipy's nearest rotation), each of Markley's four cases."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(7)
    matrices = [Rotation.random(random_state=k).as_matrix() for k in range(500)]
    matrices += [R + rng.normal(0, 1e-7, (3, 3)) for R in matrices[:100]]
    matrices += [np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])]
    for R in matrices:
        assert np.array_equal(quat_from_matrix(R), Rotation.from_matrix(R).as_quat()), R
    for q in rng.normal(size=(500, 4)) * rng.uniform(0.5, 2.0, (500, 1)):
        assert np.array_equal(matrix_from_quat(q), Rotation.from_quat(q).as_matrix()), q
