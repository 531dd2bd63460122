"""Landmark detection model (Probabilistic Robotics, Table 6.4 with a false-positive mixture) and data association.

A landmark observation z = (range m, bearing rad[, elevation rad]) is in the robot's base frame: bearing is the
azimuth about z, counter-clockwise from x forward; elevation up positive. The pose x = (x, y, theta) is planar in
the map frame at height 0; landmark positions m are (2,) or (3,) in the map frame, metres.
"""

import math
from dataclasses import dataclass

import numpy as np

from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.motion import normalize_angle, prob_normal_distribution


def _check_mixture(z_det: float, z_fp: float, r_max: float) -> None:
    if z_det < 0 or z_fp < 0 or abs(z_det + z_fp - 1.0) > 1e-9:
        raise FieldlocError(Code.DETECTION_BAD_PARAMS, f"z_det + z_fp must be 1 with both >= 0, got {z_det}, {z_fp}")
    if not r_max > 0:
        raise FieldlocError(Code.DETECTION_BAD_PARAMS, f"r_max must be > 0 m, got {r_max}")


def landmark_detection_model(
    z: np.ndarray, x: np.ndarray, m: np.ndarray, eps_d: float, eps_alpha: float, z_det: float, z_fp: float,
    r_max: float, eps_elev: float | None = None,
) -> float:
    """p(z | x, m): z (2,) range/bearing or (3,) with elevation (then m is 3D and eps_elev is needed).

    p_det = prob(d_hat - d, eps_d) prob(alpha_hat - alpha, eps_alpha) [prob(elev_hat - elev, eps_elev)];
    p = z_det p_det + z_fp uniform(z), uniform over [0, r_max] x [-pi, pi) [x [-pi/2, pi/2]].
    """
    _check_mixture(z_det, z_fp, r_max)
    z, x, m = (np.asarray(a, dtype=float) for a in (z, x, m))
    with_elevation = z.shape == (3,)
    if z.shape not in ((2,), (3,)) or x.shape != (3,) or m.shape not in ((2,), (3,)) or (with_elevation and (
            m.shape != (3,) or eps_elev is None)):
        raise FieldlocError(Code.DETECTION_BAD_INPUT, f"z {z.shape}, x {x.shape}, m {m.shape}, eps_elev {eps_elev}: "
                            "z is (2,) or (3,) with m (3,) and eps_elev, x is (3,)")
    d, alpha = z[0], z[1]
    dx, dy = m[0] - x[0], m[1] - x[1]
    dz = m[2] if with_elevation else 0.0
    d_hat = math.sqrt(dx * dx + dy * dy + dz * dz)
    alpha_hat = math.atan2(dy, dx) - x[2]
    p_det = prob_normal_distribution(d_hat - d, eps_d) * prob_normal_distribution(
        normalize_angle(alpha_hat - alpha), eps_alpha)
    uniform = 1.0 / r_max / (2.0 * math.pi) if 0.0 <= d <= r_max else 0.0
    if with_elevation:
        elev = z[2]
        elev_hat = math.atan2(dz, math.hypot(dx, dy))
        p_det *= prob_normal_distribution(elev_hat - elev, eps_elev)
        uniform = uniform / math.pi if -math.pi / 2 <= elev <= math.pi / 2 else 0.0
    return float(z_det * p_det + z_fp * uniform)


def predict_range_bearing(x: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Expected observations (K, 2) (range m, bearing rad) of landmarks m (K, 2), or (K, 3) adding elevation for
    m (K, 3), from the planar pose x = (x, y, theta); bearings in [-pi, pi)."""
    x, m = np.asarray(x, dtype=float), np.atleast_2d(np.asarray(m, dtype=float))
    if x.shape != (3,) or m.ndim != 2 or m.shape[1] not in (2, 3):
        raise FieldlocError(Code.DETECTION_BAD_INPUT, f"x must be (3,) and m (K, 2|3), got {x.shape}, {m.shape}")
    dx, dy = m[:, 0] - x[0], m[:, 1] - x[1]
    horizontal = np.hypot(dx, dy)
    bearing = normalize_angle(np.arctan2(dy, dx) - x[2])
    if m.shape[1] == 2:
        return np.stack([horizontal, bearing], axis=1)
    dz = m[:, 2]
    return np.stack([np.hypot(horizontal, dz), bearing, np.arctan2(dz, horizontal)], axis=1)


def range_bearing_jacobian(x: np.ndarray, m: np.ndarray) -> np.ndarray:
    """(K, D, 3) derivative of predict_range_bearing (D = 2 or 3) with respect to the pose (x m, y m, theta rad)."""
    x, m = np.asarray(x, dtype=float), np.atleast_2d(np.asarray(m, dtype=float))
    predict_range_bearing(x, m)  # validates shapes
    dx, dy = m[:, 0] - x[0], m[:, 1] - x[1]
    q = dx**2 + dy**2
    q = np.where(q > 0, q, np.finfo(float).tiny)
    horizontal = np.sqrt(q)
    K, D = m.shape
    H = np.zeros((K, D, 3))
    H[:, 1, 0], H[:, 1, 1], H[:, 1, 2] = dy / q, -dx / q, -1.0
    if D == 2:
        H[:, 0, 0], H[:, 0, 1] = -dx / horizontal, -dy / horizontal
        return H
    dz = m[:, 2]
    r2 = q + dz**2
    r = np.sqrt(r2)
    H[:, 0, 0], H[:, 0, 1] = -dx / r, -dy / r
    # elevation = atan2(dz, horizontal): d/dhorizontal = -dz / r^2, d horizontal / d(x, y) = -(dx, dy) / horizontal
    H[:, 2, 0], H[:, 2, 1] = dz * dx / (r2 * horizontal), dz * dy / (r2 * horizontal)
    return H


def landmark_detection_model_vec(
    z: np.ndarray, x: np.ndarray, m: np.ndarray, eps_d: float, eps_alpha: float, z_det: float, z_fp: float,
    r_max: float, eps_elev: float | None = None,
) -> np.ndarray:
    """landmark_detection_model for K observations z (K, 2|3) of landmarks m (K, 2|3) from one pose x (3,): (K,)."""
    _check_mixture(z_det, z_fp, r_max)
    z = np.atleast_2d(np.asarray(z, dtype=float))
    m = np.atleast_2d(np.asarray(m, dtype=float))
    D = z.shape[1]
    if z.ndim != 2 or D not in (2, 3) or m.shape[0] != z.shape[0] or (D == 3 and (m.shape[1] != 3 or eps_elev is None)):
        raise FieldlocError(Code.DETECTION_BAD_INPUT, f"z {z.shape}, m {m.shape}, eps_elev {eps_elev}: z is (K, 2) or "
                            "(K, 3) with m (K, 3) and eps_elev")
    z_hat = predict_range_bearing(x, m if D == 3 else m[:, :2])
    d, alpha = z[:, 0], z[:, 1]
    p_det = prob_normal_distribution(z_hat[:, 0] - d, eps_d) * prob_normal_distribution(
        normalize_angle(z_hat[:, 1] - alpha), eps_alpha)
    uniform = np.where((d >= 0) & (d <= r_max), 1.0 / r_max / (2.0 * np.pi), 0.0)
    if D == 3:
        elev = z[:, 2]
        p_det = p_det * prob_normal_distribution(z_hat[:, 2] - elev, eps_elev)
        uniform = np.where(np.abs(elev) <= np.pi / 2, uniform / np.pi, 0.0)
    return z_det * p_det + z_fp * uniform


# --- nearest-neighbour data association with a chi-square gate and an ambiguity test ----------------------------


@dataclass(frozen=True)
class Association:
    """The outcome for one observation: `index` into the candidates (-1 unless status is "matched"), `d2` the
    squared Mahalanobis distance of the nearest candidate (inf if none), `status` "matched", "gate" or "ambiguous"."""

    index: int
    d2: float
    status: str
    second_d2: float = math.inf


def mahalanobis_distances(
    z: np.ndarray, predicted: np.ndarray, S: np.ndarray, angle_dims: tuple[int, ...] = (1,),
) -> tuple[np.ndarray, np.ndarray]:
    """Squared Mahalanobis distances (M, K) of observations z (M, D) to predictions (K, D) under innovation
    covariances S (K, D, D) or one (D, D); angle components (default the bearing) are wrapped. Also returns the
    log-determinants (K,) of S."""
    z = np.atleast_2d(np.asarray(z, dtype=float))
    predicted = np.atleast_2d(np.asarray(predicted, dtype=float))
    K, D = predicted.shape
    S = np.asarray(S, dtype=float)
    if S.shape == (D, D):
        S = np.broadcast_to(S, (K, D, D))
    if z.ndim != 2 or z.shape[1] != D or S.shape != (K, D, D):
        raise FieldlocError(Code.ASSOCIATION_BAD_INPUT, f"z {z.shape}, predicted {predicted.shape}, S {S.shape}: "
                            "z (M, D), predicted (K, D), S (K, D, D) or (D, D)")
    try:
        L = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        raise FieldlocError(Code.ASSOCIATION_BAD_INPUT, "every innovation covariance S must be positive definite")
    logdet = 2.0 * np.sum(np.log(np.diagonal(L, axis1=1, axis2=2)), axis=1)
    nu = z[:, None, :] - predicted[None, :, :]
    for k in angle_dims:
        nu[..., k] = normalize_angle(nu[..., k])
    S_inv = np.linalg.inv(S)
    return np.einsum("mki,kij,mkj->mk", nu, S_inv, nu), logdet


def _associate_row(d2: np.ndarray, logdet: np.ndarray, gate_chi2: float, ambiguity_ratio: float) -> Association:
    if d2.size == 0:
        return Association(-1, math.inf, "gate")
    # rank by Gaussian likelihood, -2 log N(nu; 0, S_k) = d2 + log det S_k (+ const), so wide S do not win by size
    cost = d2 + logdet
    order = np.argsort(np.where(d2 <= gate_chi2, cost, np.inf), kind="stable")
    best = int(order[0])
    if d2[best] > gate_chi2:
        return Association(-1, float(d2.min()), "gate")
    if order.size > 1 and d2[order[1]] <= gate_chi2:
        second = int(order[1])
        # likelihood of the runner-up relative to the best: exp(-(cost_2 - cost_1) / 2)
        if math.exp(-(cost[second] - cost[best]) / 2.0) >= ambiguity_ratio:
            return Association(-1, float(d2[best]), "ambiguous", float(d2[second]))
        return Association(best, float(d2[best]), "matched", float(d2[second]))
    return Association(best, float(d2[best]), "matched")


def _check_association(gate_chi2: float, ambiguity_ratio: float) -> None:
    if not gate_chi2 > 0 or not 0 < ambiguity_ratio <= 1:
        raise FieldlocError(Code.ASSOCIATION_BAD_PARAMS,
                            f"gate_chi2 must be > 0 and ambiguity_ratio in (0, 1], got {gate_chi2}, {ambiguity_ratio}")


def mahalanobis_associate(
    z: np.ndarray, predicted: np.ndarray, S: np.ndarray, gate_chi2: float, ambiguity_ratio: float,
    angle_dims: tuple[int, ...] = (1,),
) -> Association:
    """Nearest neighbour of one observation z (D,) among predictions (K, D) with innovation covariances S.

    Candidates outside the chi-square gate (d2 > gate_chi2) are ignored; the nearest is the most likely. If the
    runner-up is also gated and at least ambiguity_ratio (0..1] times as likely, the observation is "ambiguous".
    """
    _check_association(gate_chi2, ambiguity_ratio)
    z = np.asarray(z, dtype=float)
    if z.ndim != 1:
        raise FieldlocError(Code.ASSOCIATION_BAD_INPUT, f"z must be one observation (D,), got {z.shape}")
    d2, logdet = mahalanobis_distances(z[None, :], predicted, S, angle_dims)
    return _associate_row(d2[0], logdet, gate_chi2, ambiguity_ratio)


def mahalanobis_associate_many(
    z: np.ndarray, predicted: np.ndarray, S: np.ndarray, gate_chi2: float, ambiguity_ratio: float,
    angle_dims: tuple[int, ...] = (1,),
) -> list[Association]:
    """mahalanobis_associate for M observations z (M, D) at once (each independently), one Association each."""
    _check_association(gate_chi2, ambiguity_ratio)
    d2, logdet = mahalanobis_distances(z, predicted, S, angle_dims)
    return [_associate_row(row, logdet, gate_chi2, ambiguity_ratio) for row in d2]
