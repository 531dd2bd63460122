"""SE(3) helpers: 4x4 float64 poses T_a_b (p_a = T_a_b @ p_b), tangent (rx, ry, rz, x, y, z), T * Exp(xi)."""

from typing import Sequence

import numba as nb
import numpy as np

from .codes import Code
from .errors import FieldlocError


@nb.njit(cache=True)
def skew(v: np.ndarray) -> np.ndarray:
    """The 3x3 cross-product matrix [v]x."""
    out = np.zeros((3, 3))
    out[0, 1], out[0, 2], out[1, 2] = -v[2], v[1], -v[0]
    out[1, 0], out[2, 0], out[2, 1] = v[2], -v[1], v[0]
    return out


@nb.njit(cache=True)
def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector w (radians), Rodrigues' formula."""
    theta = np.sqrt(w[0] ** 2 + w[1] ** 2 + w[2] ** 2)
    K = skew(w)
    if theta < 1e-10:
        return np.eye(3) + K
    return np.eye(3) + np.sin(theta) / theta * K + (1.0 - np.cos(theta)) / theta**2 * (K @ K)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector of the rotation matrix R."""
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if theta < 1e-8:
        return 0.5 * v
    if np.pi - theta < 1e-6:
        # near pi: the axis is the column of R + I with the largest norm
        M = R + np.eye(3)
        axis = M[:, np.argmax(np.linalg.norm(M, axis=0))]
        return theta * axis / np.linalg.norm(axis)
    return theta / (2.0 * np.sin(theta)) * v


@nb.njit(cache=True)
def _left_jacobian(w: np.ndarray) -> np.ndarray:
    theta = np.sqrt(w[0] ** 2 + w[1] ** 2 + w[2] ** 2)
    K = skew(w)
    if theta < 1e-10:
        return np.eye(3) + 0.5 * K
    return (np.eye(3) + (1.0 - np.cos(theta)) / theta**2 * K
            + (theta - np.sin(theta)) / theta**3 * (K @ K))


@nb.njit(cache=True)
def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Exp of the tangent xi = (rx, ry, rz, x, y, z), as GTSAM's Pose3.Expmap (compiled: the matcher calls it)."""
    T = np.eye(4)
    w = np.ascontiguousarray(xi[:3])
    T[:3, :3] = so3_exp(w)
    T[:3, 3] = _left_jacobian(w) @ np.ascontiguousarray(xi[3:])
    return T


def se3_log(T: np.ndarray) -> np.ndarray:
    """Log of a pose, the inverse of se3_exp."""
    w = so3_log(T[:3, :3])
    return np.concatenate([w, np.linalg.solve(_left_jacobian(w), T[:3, 3])])


def inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform."""
    Ti = np.eye(4)
    Ti[:3, :3] = T[:3, :3].T
    Ti[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return Ti


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), angles in radians."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1.0]])
    Ry = np.array([[cp, 0, sp], [0, 1.0, 0], [-sp, 0, cp]])
    Rx = np.array([[1.0, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return Rz @ Ry @ Rx


def pose_from_xyzrpy(x: float, y: float, z: float, roll: float, pitch: float, yaw: float) -> np.ndarray:
    """4x4 pose from metres and radians, R = Rz(yaw) Ry(pitch) Rx(roll)."""
    T = np.eye(4)
    T[:3, :3] = rpy_matrix(roll, pitch, yaw)
    T[:3, 3] = (x, y, z)
    return T


def parse_initial_pose(pose: str | Sequence[float], option: str = "--initial-pose") -> np.ndarray:
    """T (4x4) from "x y z roll pitch yaw" or its six values (metres, degrees; R = Rz(yaw) Ry(pitch) Rx(roll))."""
    values = pose.split() if isinstance(pose, str) else pose
    try:
        x, y, z, roll, pitch, yaw = (float(v) for v in values)
    except (TypeError, ValueError):
        raise FieldlocError(Code.INITIAL_POSE_INVALID, f"{option} {pose!r}: expected 'x y z roll pitch yaw'") from None
    return pose_from_xyzrpy(x, y, z, *np.radians([roll, pitch, yaw]))


def xyzrpy(T: np.ndarray) -> tuple[float, float, float, float, float, float]:
    """(x, y, z, roll, pitch, yaw) of a pose, metres and radians, R = Rz(yaw) Ry(pitch) Rx(roll): the inverse of
    pose_from_xyzrpy (pitch within +-90 deg)."""
    R = T[:3, :3]
    return (float(T[0, 3]), float(T[1, 3]), float(T[2, 3]), float(np.arctan2(R[2, 1], R[2, 2])),
            float(np.arcsin(np.clip(-R[2, 0], -1.0, 1.0))), float(np.arctan2(R[1, 0], R[0, 0])))


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix, degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def pose_error(T_gt: np.ndarray, T_est: np.ndarray) -> tuple[float, float]:
    """(translation error in m, rotation error in degrees = angle of R_gt^T R_est)."""
    return (float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3])),
            rotation_angle_deg(T_gt[:3, :3].T @ T_est[:3, :3]))


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply T_a_b to points_b (N, 3); returns points_a in the dtype of the input."""
    return (points @ T[:3, :3].T.astype(points.dtype)) + T[:3, 3].astype(points.dtype)
