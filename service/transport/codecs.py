"""The wire contract: ROS 2 CDR (rosbags) of sensor_msgs/PointCloud2 and geometry_msgs/PoseWithCovarianceStamped,
the JSON of status and landmark messages, key expressions, and the one covariance conversion to ROS order."""

import json
import math
import re
import struct
from dataclasses import dataclass

import numpy as np
from rosbags.typesys import Stores, get_typestore

from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError

TYPESTORE = get_typestore(Stores.ROS2_HUMBLE)
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
POSE_WITH_COVARIANCE_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
_T = TYPESTORE.types
_FLOAT32 = 7
_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}  # PointField datatypes
TIME_FIELDS = ("t", "time", "timestamp")  # the first present is the per-point time
ROBOT_ID = re.compile(r"[A-Za-z0-9_-]+")
RESERVED_IDS = {"map", "robots"}


def check_robot_id(robot: str) -> str:
    """A robot id as the contract allows it ([A-Za-z0-9_-]+, not `map` or `robots`), else ROBOT_ID_INVALID."""
    if not ROBOT_ID.fullmatch(robot) or robot in RESERVED_IDS:
        raise FieldlocError(Code.ROBOT_ID_INVALID, f"robot id {robot!r}: expected [A-Za-z0-9_-]+, not map or robots")
    return robot


def key(prefix: str, robot: str, topic: str) -> str:
    """The key expression `<prefix>/<robot>/<topic>`."""
    return f"{prefix}/{robot}/{topic}"


def stamp_to_time(stamp: float) -> tuple[int, int]:
    """(sec, nanosec) of a stamp in seconds, as builtin_interfaces/Time holds it."""
    sec = math.floor(stamp)
    nanosec = int(round((stamp - sec) * 1e9))
    return (sec + 1, 0) if nanosec >= 1_000_000_000 else (sec, nanosec)


def time_to_stamp(sec: int, nanosec: int) -> float:
    """Seconds of a builtin_interfaces/Time."""
    return sec + nanosec * 1e-9


def peek_stamp(payload: bytes) -> float | None:
    """The header stamp of a little-endian CDR message with a std_msgs/Header first (PointCloud2, pose), read
    without decoding the rest: for answering an input whose decoding failed elsewhere. None if it has none."""
    if len(payload) < 12 or payload[0] != 0 or payload[1] != 1:
        return None
    sec, nanosec = struct.unpack_from("<iI", payload, 4)
    return time_to_stamp(sec, nanosec)


def _header(sec: int, nanosec: int, frame_id: str):
    return _T["std_msgs/msg/Header"](_T["builtin_interfaces/msg/Time"](sec, nanosec), frame_id)


def _deserialize(payload: bytes, typename: str, name: str):
    # the encapsulation header: 00 01 is CDR little-endian, the only one the contract allows
    if len(payload) < 4 or payload[0] != 0 or payload[1] != 1:
        raise FieldlocError(Code.DECODE_FAILED, f"{name}: not little-endian ROS 2 CDR (header {payload[:4].hex()})")
    try:
        return TYPESTORE.deserialize_cdr(payload, typename)
    except Exception as e:  # rosbags raises struct, index, value and assertion errors on truncated input
        raise FieldlocError(Code.DECODE_FAILED, f"{name}: not a {typename} ({type(e).__name__}: {e})") from None


class _Stamped:
    """`stamp` in seconds from a decoded message's exact header stamp (sec, nanosec)."""

    @property
    def stamp(self) -> float:
        return time_to_stamp(self.sec, self.nanosec)


# ---- PointCloud2 ----

@dataclass
class Scan(_Stamped):
    """A decoded scan: points (N, 3) float32 in the lidar frame, per-point times (N,) float64 s or None, and the
    header stamp both exact (sec, nanosec) and in seconds."""

    points: np.ndarray
    times: np.ndarray | None
    sec: int
    nanosec: int
    frame_id: str


def encode_scan(points: np.ndarray, stamp: float | tuple[int, int], times: np.ndarray | None = None,
                frame_id: str = "lidar") -> bytes:
    """CDR of a PointCloud2 (height 1): float32 x, y, z and, with `times` (N,) s, a float64 field `t`."""
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")] + ([("t", "<f8")] if times is not None else [])
    record = np.empty(len(points), dtype=np.dtype(fields))
    record["x"], record["y"], record["z"] = points.T
    if times is not None:
        record["t"] = np.asarray(times, dtype=np.float64).reshape(len(points))
    PointField = _T["sensor_msgs/msg/PointField"]
    point_fields = [PointField(n, record.dtype.fields[n][1], 7 if n != "t" else 8, 1) for n in record.dtype.names]
    sec, nanosec = stamp if isinstance(stamp, tuple) else stamp_to_time(stamp)
    step = record.dtype.itemsize
    msg = _T[POINTCLOUD2](_header(sec, nanosec, frame_id), 1, len(points), point_fields, False, step,
                          step * len(points), record.view(np.uint8).reshape(-1), True)
    return bytes(TYPESTORE.serialize_cdr(msg, POINTCLOUD2))


def decode_scan(payload: bytes, name: str = "scan", max_points: int = 500_000) -> Scan:
    """A PointCloud2 from its CDR: float32 x, y, z required, any point_step, field order, row padding and extra
    fields; integer time fields are taken as nanoseconds. Bad input raises FieldlocError with a stable code."""
    msg = _deserialize(payload, POINTCLOUD2, name)
    n = msg.width * msg.height
    if n == 0:
        raise FieldlocError(Code.SCAN_EMPTY, f"{name}: the PointCloud2 has no points")
    if n > max_points:
        raise FieldlocError(Code.SCAN_TOO_LARGE, f"{name}: {n} points, limit {max_points}")
    fields = {f.name: f for f in msg.fields}
    for c in "xyz":
        f = fields.get(c)
        if f is None or f.datatype != _FLOAT32 or f.count != 1:
            raise FieldlocError(Code.SCAN_FIELDS, f"{name}: needs a float32 field {c!r}, fields are "
                                               f"{[(f.name, f.datatype) for f in msg.fields]}")
    time_field = next((t for t in TIME_FIELDS if t in fields and fields[t].datatype in _DTYPES
                       and fields[t].count == 1), None)
    used = [fields[c] for c in ("x", "y", "z", time_field) if c is not None]
    row_bytes = msg.width * msg.point_step
    if (any(f.offset + np.dtype(_DTYPES[f.datatype]).itemsize > msg.point_step for f in used)
            or msg.row_step < row_bytes or len(msg.data) != msg.row_step * msg.height):
        raise FieldlocError(Code.SCAN_SIZE, f"{name}: {len(msg.data)} data bytes, fields at offsets "
                                         f"{[f.offset for f in used]} do not fit height {msg.height}, width "
                                         f"{msg.width}, point_step {msg.point_step}, row_step {msg.row_step}")
    order = ">" if msg.is_bigendian else "<"
    dtype = np.dtype({"names": [f.name for f in used], "formats": [order + _DTYPES[f.datatype] for f in used],
                      "offsets": [f.offset for f in used], "itemsize": msg.point_step})
    data = msg.data if msg.row_step == row_bytes else msg.data.reshape(msg.height, msg.row_step)[:, :row_bytes]
    record = np.frombuffer(np.ascontiguousarray(data), dtype=dtype, count=n)
    points = np.empty((n, 3), dtype=np.float32)
    points[:, 0], points[:, 1], points[:, 2] = record["x"], record["y"], record["z"]
    finite = np.isfinite(points)
    finite = np.ones(n, bool) if finite.all() else finite.all(axis=1)  # the usual all-finite case is fast
    bad = n - int(np.count_nonzero(finite))
    if bad == n or (bad and msg.is_dense):
        raise FieldlocError(Code.SCAN_NONFINITE, f"{name}: {bad} of {n} points are NaN/Inf"
                                              + (" (is_dense is set)" if bad < n else ""))
    times = None
    if time_field is not None:
        times = record[time_field].astype(np.float64)
        if fields[time_field].datatype not in (_FLOAT32, 8):
            times *= 1e-9  # integer times are nanoseconds (Ouster's `t`)
        if not np.isfinite(times[finite]).all():
            raise FieldlocError(Code.SCAN_TIMES, f"{name}: NaN/Inf in the time field {time_field!r}")
    return Scan(points, times, msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id)


# ---- PoseWithCovarianceStamped ----

def covariance_to_ros(R_map_base: np.ndarray, covariance: np.ndarray) -> np.ndarray:
    """fieldloc's (6, 6) covariance of T_map_base (GTSAM order rx, ry, rz, x, y, z, right perturbation, body frame)
    -> ROS's (x, y, z, rotation about the map's X, Y, Z): J Σ Jᵀ with J = [[0, R], [R, 0]] (first order)."""
    J = np.zeros((6, 6))
    J[:3, 3:] = J[3:, :3] = R_map_base
    return J @ np.asarray(covariance, dtype=np.float64) @ J.T


def covariance_from_ros(R_map_base: np.ndarray, covariance_ros: np.ndarray) -> np.ndarray:
    """The inverse of covariance_to_ros: J is orthogonal and J(R)ᵀ = J(Rᵀ)."""
    return covariance_to_ros(np.asarray(R_map_base).T, covariance_ros)


@dataclass
class Pose(_Stamped):
    """A decoded PoseWithCovarianceStamped: T (4, 4) of the frame in `frame_id`, covariance (6, 6) in ROS order."""

    T: np.ndarray
    covariance: np.ndarray
    sec: int
    nanosec: int
    frame_id: str


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """(x, y, z, w) of the rotation matrix R (3, 3), unit norm: scipy's Rotation.from_matrix (Markley's method, a
    matrix not orthogonal within 1e-12 first replaced by its nearest rotation), in numpy so the client needs no
    scipy."""
    R = np.asarray(R, dtype=np.float64)
    if np.linalg.det(R) <= 0:
        raise ValueError(f"non-positive determinant (not a rotation): {R}")
    if not np.allclose(R @ R.T, np.eye(3), rtol=1e-5, atol=1e-12):
        U, _, Vt = np.linalg.svd(R)
        R = U @ Vt
    trace = R[0, 0] + R[1, 1] + R[2, 2]
    choice = int(np.argmax([R[0, 0], R[1, 1], R[2, 2], trace]))
    q = np.empty(4)
    if choice == 3:
        q[:] = R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1], 1 + trace
    else:
        i, j, k = choice, (choice + 1) % 3, (choice + 2) % 3
        q[i] = 1 - trace + 2 * R[i, i]
        q[j] = R[j, i] + R[i, j]
        q[k] = R[k, i] + R[i, k]
        q[3] = R[k, j] - R[j, k]
    return q / np.linalg.norm(q)


def matrix_from_quat(quat: np.ndarray) -> np.ndarray:
    """The rotation matrix (3, 3) of the quaternion (x, y, z, w), normalised first: scipy's Rotation.from_quat
    followed by as_matrix."""
    x, y, z, w = np.asarray(quat, dtype=np.float64) / np.linalg.norm(quat)
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    return np.array([[x2 - y2 - z2 + w2, 2 * (xy - zw), 2 * (xz + yw)],
                     [2 * (xy + zw), -x2 + y2 - z2 + w2, 2 * (yz - xw)],
                     [2 * (xz - yw), 2 * (yz + xw), -x2 - y2 + z2 + w2]])


def encode_pose(T_map_base: np.ndarray, covariance_ros: np.ndarray, stamp: float | tuple[int, int],
                frame_id: str = "map") -> bytes:
    """CDR of a PoseWithCovarianceStamped; covariance_ros (6, 6) is written row-major in ROS order."""
    T = np.asarray(T_map_base, dtype=np.float64)
    qx, qy, qz, qw = quat_from_matrix(T[:3, :3])
    sec, nanosec = stamp if isinstance(stamp, tuple) else stamp_to_time(stamp)
    pose = _T["geometry_msgs/msg/Pose"](_T["geometry_msgs/msg/Point"](*T[:3, 3]),
                                         _T["geometry_msgs/msg/Quaternion"](qx, qy, qz, qw))
    msg = _T[POSE_WITH_COVARIANCE_STAMPED](
        _header(sec, nanosec, frame_id),
        _T["geometry_msgs/msg/PoseWithCovariance"](pose, np.asarray(covariance_ros, dtype=np.float64).reshape(36)))
    return bytes(TYPESTORE.serialize_cdr(msg, POSE_WITH_COVARIANCE_STAMPED))


def decode_pose(payload: bytes, name: str = "pose") -> Pose:
    """A PoseWithCovarianceStamped from its CDR; non-finite values or a zero quaternion are POSE_INVALID."""
    msg = _deserialize(payload, POSE_WITH_COVARIANCE_STAMPED, name)
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    xyz, quat = np.array([p.x, p.y, p.z]), np.array([q.x, q.y, q.z, q.w])
    covariance = np.asarray(msg.pose.covariance, dtype=np.float64).reshape(6, 6)
    if not (np.isfinite(xyz).all() and np.isfinite(quat).all() and np.isfinite(covariance).all()):
        raise FieldlocError(Code.POSE_INVALID, f"{name}: NaN/Inf in the pose or covariance")
    norm = math.hypot(*quat)  # no overflow for a huge component
    if abs(norm - 1.0) > 1e-3:
        raise FieldlocError(Code.POSE_INVALID, f"{name}: quaternion norm {norm:.6g}, expected 1")
    T = np.eye(4)
    T[:3, :3] = matrix_from_quat(quat)
    T[:3, 3] = xyz
    return Pose(T, covariance, msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id)


# ---- JSON: status, landmarks, queryables ----

def encode_json(value) -> bytes:
    """UTF-8 JSON of a status, landmark message or queryable reply."""
    return json.dumps(value, allow_nan=False).encode()


def decode_json(payload: bytes, code: str, name: str):
    """Parse UTF-8 JSON; malformed input (nesting deeper than the parser's recursion limit too) raises
    FieldlocError(code)."""
    try:
        return json.loads(bytes(payload).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise FieldlocError(code, f"{name}: malformed JSON ({e})") from None
    except RecursionError:
        raise FieldlocError(code, f"{name}: JSON nested too deeply") from None


def encode_landmarks(stamp: float, observations: list[dict]) -> bytes:
    """The landmarks JSON: {"stamp": s, "observations": [{"id", "range", "bearing", "elevation"?, "sigma_range",
    "sigma_bearing"}]} (base frame; bearing CCW from x forward, elevation up positive; m and rad)."""
    return encode_json({"stamp": float(stamp), "observations": list(observations)})
