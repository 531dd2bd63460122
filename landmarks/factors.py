"""The smoother's custom factors: a range-bearing sighting of a known landmark with a per-landmark error bias, and
the Gauss-Markov link between consecutive biases of one landmark.

A sighting predicts, from the pose T_map_base (gtsam.Pose3, right perturbation, tangent (rx, ry, rz, x, y, z)) and
the landmark's map position m: q = R^T (m - t) in the base frame, bearing = atan2(q_y, q_x), and either the
horizontal range hypot(q_x, q_y) (no elevation measured: a planar robot seeing vertical tubes or poles) or the 3D
range |q| with elevation atan2(q_z, hypot(q_x, q_y)). The bias b = (range, bearing) adds to the prediction; with
`relative` the range bias is a fraction of the range instead (range * (1 + b_range): a scale error, which is what
a range measured from an apparent size has).
"""

import math

import numpy as np
import gtsam

from fieldloc.matching.motion import normalize_angle
from fieldloc.matching.se3 import skew


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def sighting_error(T: np.ndarray, bias: np.ndarray, m: np.ndarray, z: np.ndarray,
                   relative: bool = False, lever: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
    """Residual prediction - z ((2,) range, bearing or (3,) adding elevation) and its Jacobians (D, 6) in the
    pose's tangent and (D, 2) in the bias. With `lever` (2,) (planar only) the sensor sits at that (x, y) in the
    base frame; the fourth return value is then the (2, 2) Jacobian in it."""
    R, t = T[:3, :3], T[:3, 3]
    q = R.T @ (m - t)
    if len(z) == 2:  # the planar case, written out in scalars (it runs in every factor evaluation)
        qx, qy, qz = float(q[0]), float(q[1]), float(q[2])
        if lever is not None:  # seen from the sensor: the rotation's lever is still about the base origin
            cx, cy = qx - float(lever[0]), qy - float(lever[1])
        else:
            cx, cy = qx, qy
        h2 = cx * cx + cy * cy
        h = math.sqrt(h2)
        ar, ab = cx / h, cy / h  # d range / d q (x, y)
        bx, by = -cy / h2, cx / h2  # d bearing / d q
        scale = 1.0 + float(bias[0]) if relative else 1.0
        # dq/dxi = [skew(q), -I]: rows of skew(q) are (0, -qz, qy), (qz, 0, -qx)
        J = np.array([[scale * ab * qz, scale * (-ar * qz), scale * (ar * qy - ab * qx),
                       -scale * ar, -scale * ab, 0.0],
                      [by * qz, -bx * qz, bx * qy - by * qx, -bx, -by, 0.0]])
        rng = h * scale if relative else h + float(bias[0])
        residual = np.array([rng - z[0], _wrap(math.atan2(cy, cx) + float(bias[1]) - z[1])])
        J_bias = np.array([[h if relative else 1.0, 0.0], [0.0, 1.0]])
        if lever is not None:
            return residual, J, J_bias, np.array([[-scale * ar, -scale * ab], [-bx, -by]])
        return residual, J, J_bias
    dq = np.hstack([skew(q), -np.eye(3)])  # q(T Exp(xi)) = Exp(-w) (q - v) to first order
    h2 = q[0] ** 2 + q[1] ** 2
    h = np.sqrt(h2)
    bearing = np.arctan2(q[1], q[0])
    d_bearing = np.array([-q[1], q[0], 0.0]) / h2
    r2 = h2 + q[2] ** 2
    r = np.sqrt(r2)
    prediction = np.array([r, bearing, np.arctan2(q[2], h)])
    dz_dq = np.vstack([q / r, d_bearing, np.array([-q[0] * q[2] / h, -q[1] * q[2] / h, h]) / r2])
    J_bias = np.zeros((len(z), 2))
    J_bias[0, 0] = J_bias[1, 1] = 1.0
    if relative:
        dz_dq[0] *= 1.0 + bias[0]
        J_bias[0, 0] = r
        prediction[0] = r * (1.0 + bias[0])
        bias = np.array([0.0, bias[1]])
    residual = prediction - z
    residual[:2] += bias
    residual[1:] = normalize_angle(residual[1:])
    return residual, dz_dq @ dq, J_bias


def sighting_factor(noise: gtsam.noiseModel.Base, pose_key: int, bias_key: int | None, m: np.ndarray,
                    z: np.ndarray, relative: bool = False, offset_key: int | None = None,
                    common_key: int | None = None, lever_key: int | None = None,
                    fast_key: int | None = None, slope_key: int | None = None,
                    landmark_key: int | None = None) -> gtsam.CustomFactor:
    """A sighting of the landmark at m; its error bias is the sum of the states bias_key (the landmark's),
    offset_key (the sensor's constant offset) and common_key (the error shared by every landmark seen at this
    time) and fast_key (that instant's own common error), each left out when None (zero); lever_key (planar only)
    is the sensor's (x, y) in the base frame; slope_key (a (1,) state s) adds s times the measured bearing to the
    range bias (the sensor's own dependence of its range error on the bearing); landmark_key, when given, is the
    landmark's position as a state (a Point3; m is then unused)."""
    m, z = np.asarray(m, dtype=np.float64), np.asarray(z, dtype=np.float64)
    biases = [k for k in (bias_key, offset_key, common_key, fast_key) if k is not None]
    keys = [pose_key] + biases + [k for k in (lever_key, slope_key, landmark_key) if k is not None]
    nb = len(biases)

    def error(factor: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        T = values.atPose3(pose_key).matrix()
        position = m if landmark_key is None else values.atPoint3(landmark_key)
        bias = np.zeros(2)
        for k in biases:
            bias = bias + values.atVector(k)
        if slope_key is not None:
            bias[0] += values.atVector(slope_key)[0] * z[1]
        if lever_key is None:
            residual, J_pose, J_bias = sighting_error(T, bias, position, z, relative)
        else:
            residual, J_pose, J_bias, J_lever = sighting_error(T, bias, position, z, relative,
                                                               values.atVector(lever_key))
        if jacobians is not None:
            jacobians[0] = J_pose
            for i in range(1, nb + 1):
                jacobians[i] = J_bias
            i = nb + 1
            if lever_key is not None:
                jacobians[i] = J_lever
                i += 1
            if slope_key is not None:
                jacobians[i] = J_bias[:, :1] * z[1]
                i += 1
            if landmark_key is not None:  # q = R^T (m - t): d/dm is R^T where d/d(body translation) is -I
                jacobians[i] = -J_pose[:, 3:] @ T[:3, :3].T
        return residual

    return gtsam.CustomFactor(noise, keys, error)


def bias_link_factor(previous_key: int, key: int, phi: np.ndarray, sigma_correlated: np.ndarray
                     ) -> gtsam.LinearContainerFactor:
    """b_k = phi * b_(k-1) + w, w ~ N(0, sigma_correlated^2 (1 - phi^2)) per component (Gauss-Markov). The link is
    linear in the states, so it is a linear factor held as a nonlinear one (evaluated by GTSAM, no Python call)."""
    phi = np.asarray(phi, dtype=np.float64)
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.maximum(sigma_correlated * np.sqrt(1.0 - phi**2), 1e-9))
    linear = gtsam.JacobianFactor(previous_key, -np.diag(phi), key, np.eye(2), np.zeros(2), noise)
    zero = gtsam.Values()  # the linearisation point: both states at zero, where the linear factor is exact
    zero.insert(previous_key, np.zeros(2))
    zero.insert(key, np.zeros(2))
    return gtsam.LinearContainerFactor(linear, zero)
