"""The smoother's custom factors: a range-bearing sighting of a known landmark with a per-landmark error bias, and
the Gauss-Markov link between consecutive biases of one landmark.

A sighting predicts, from the pose T_map_base (gtsam.Pose3, right perturbation, tangent (rx, ry, rz, x, y, z)) and
the landmark's map position m: q = R^T (m - t) in the base frame, bearing = atan2(q_y, q_x), and either the
horizontal range hypot(q_x, q_y) (no elevation measured: a planar robot seeing vertical tubes or poles) or the 3D
range |q| with elevation atan2(q_z, hypot(q_x, q_y)). The bias b = (range, bearing) adds to the prediction.
"""

import numpy as np
import gtsam

from fieldloc.matching.motion import normalize_angle
from fieldloc.matching.se3 import skew


def sighting_error(T: np.ndarray, bias: np.ndarray, m: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, ...]:
    """Residual prediction - z ((2,) range, bearing or (3,) adding elevation) and its Jacobians (D, 6) in the
    pose's tangent and (D, 2) in the bias."""
    R, t = T[:3, :3], T[:3, 3]
    q = R.T @ (m - t)
    dq = np.hstack([skew(q), -np.eye(3)])  # q(T Exp(xi)) = Exp(-w) (q - v) to first order
    h2 = q[0] ** 2 + q[1] ** 2
    h = np.sqrt(h2)
    bearing = np.arctan2(q[1], q[0])
    d_bearing = np.array([-q[1], q[0], 0.0]) / h2
    if len(z) == 2:
        prediction = np.array([h, bearing])
        dz_dq = np.vstack([np.array([q[0], q[1], 0.0]) / h, d_bearing])
    else:
        r2 = h2 + q[2] ** 2
        r = np.sqrt(r2)
        prediction = np.array([r, bearing, np.arctan2(q[2], h)])
        dz_dq = np.vstack([q / r, d_bearing, np.array([-q[0] * q[2] / h, -q[1] * q[2] / h, h]) / r2])
    residual = prediction - z
    residual[:2] += bias
    residual[1:] = normalize_angle(residual[1:])
    J_bias = np.zeros((len(z), 2))
    J_bias[0, 0] = J_bias[1, 1] = 1.0
    return residual, dz_dq @ dq, J_bias


def sighting_factor(noise: gtsam.noiseModel.Base, pose_key: int, bias_key: int | None, m: np.ndarray,
                    z: np.ndarray) -> gtsam.CustomFactor:
    """A sighting of the landmark at m; with bias_key None the bias is zero (white errors only)."""
    m, z = np.asarray(m, dtype=np.float64), np.asarray(z, dtype=np.float64)
    zero = np.zeros(2)

    def error(factor: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        T = values.atPose3(factor.keys()[0]).matrix()
        bias = zero if bias_key is None else values.atVector(factor.keys()[1])
        residual, J_pose, J_bias = sighting_error(T, bias, m, z)
        if jacobians is not None:
            jacobians[0] = J_pose
            if bias_key is not None:
                jacobians[1] = J_bias
        return residual

    keys = [pose_key] if bias_key is None else [pose_key, bias_key]
    return gtsam.CustomFactor(noise, keys, error)


def bias_link_factor(previous_key: int, key: int, phi: np.ndarray, sigma_correlated: np.ndarray) -> gtsam.CustomFactor:
    """b_k = phi * b_(k-1) + w, w ~ N(0, sigma_correlated^2 (1 - phi^2)) per component (Gauss-Markov)."""
    phi = np.asarray(phi, dtype=np.float64)
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.maximum(sigma_correlated * np.sqrt(1.0 - phi**2), 1e-9))

    def error(factor: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        previous, current = values.atVector(factor.keys()[0]), values.atVector(factor.keys()[1])
        if jacobians is not None:
            jacobians[0] = -np.diag(phi)
            jacobians[1] = np.eye(2)
        return current - phi * previous

    return gtsam.CustomFactor(noise, [previous_key, key], error)
