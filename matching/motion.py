"""Planar motion models of Probabilistic Robotics (Ch. 5): densities, samplers, odometry and velocity models.

Poses are planar (x, y, theta) in metres and radians in the world (map) frame; angles are normalised to
[-pi, pi). The "seeds' convention" holds throughout: the second argument of prob_* and sample_* is a standard
deviation. Each algorithm box is one function with the book's names; the `_vec` form beside it broadcasts.
"""

import math
from collections.abc import Callable

import numpy as np

from .codes import Code
from .config import MotionConfig
from .errors import FieldlocError

ProbFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
SampleFn = Callable[[np.ndarray, np.random.Generator], np.ndarray]

_SQRT6 = math.sqrt(6.0)


def normalize_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Angle(s) in radians wrapped to [-pi, pi); keeps a Python float a float."""
    wrapped = np.mod(np.asarray(a, dtype=float) + np.pi, 2.0 * np.pi) - np.pi
    return float(wrapped) if np.ndim(wrapped) == 0 else wrapped


def _std(b: np.ndarray | float) -> np.ndarray:
    b = np.asarray(b, dtype=float)
    if np.any(b < 0) or not np.all(np.isfinite(b)):
        raise FieldlocError(Code.MOTION_BAD_INPUT, f"a standard deviation must be finite and >= 0, got {b}")
    return b


def _out(p: np.ndarray) -> np.ndarray | float:
    return float(p) if np.ndim(p) == 0 else p


# --- densities (Table 5.2), broadcasting; b = 0 gives the Dirac limit (0 off a = 0, inf at a = 0) ---------------


def prob_normal_distribution(a: np.ndarray | float, b: np.ndarray | float) -> np.ndarray | float:
    """Zero-mean normal density at a with standard deviation b: exp(-a^2 / (2 b^2)) / sqrt(2 pi b^2)."""
    a, b = np.asarray(a, dtype=float), _std(b)
    with np.errstate(divide="ignore", invalid="ignore"):
        p = np.exp(-(a**2) / (2.0 * b**2)) / np.sqrt(2.0 * np.pi * b**2)
    return _out(np.where(b > 0, p, np.where(a == 0, np.inf, 0.0)))


def prob_triangular_distribution(a: np.ndarray | float, b: np.ndarray | float) -> np.ndarray | float:
    """Zero-mean triangular density at a with standard deviation b: max(0, 1/(sqrt(6) b) - |a|/(6 b^2))."""
    a, b = np.asarray(a, dtype=float), _std(b)
    with np.errstate(divide="ignore", invalid="ignore"):
        p = np.maximum(0.0, 1.0 / (_SQRT6 * b) - np.abs(a) / (6.0 * b**2))
    return _out(np.where(b > 0, p, np.where(a == 0, np.inf, 0.0)))


# --- samplers (Table 5.4): the book's constructions, and numpy's generators with the same moments ---------------


def sample_normal_distribution(b: np.ndarray | float, rng: np.random.Generator) -> np.ndarray | float:
    """Zero-mean, std-b sample by the book's 0.5 * sum of 12 rand(-b, b); b may be an array (one sample each)."""
    b = _std(b)
    u = rng.uniform(-1.0, 1.0, size=(12,) + b.shape)
    return _out(0.5 * b * u.sum(axis=0))


def sample_triangular_distribution(b: np.ndarray | float, rng: np.random.Generator) -> np.ndarray | float:
    """Zero-mean, std-b sample by the book's sqrt(6)/2 * (rand(-b, b) + rand(-b, b)); b may be an array."""
    b = _std(b)
    u = rng.uniform(-1.0, 1.0, size=(2,) + b.shape)
    return _out(_SQRT6 / 2.0 * b * (u[0] + u[1]))


def sample_normal_distribution_vec(b: np.ndarray | float, rng: np.random.Generator) -> np.ndarray | float:
    """Zero-mean normal samples of std b (any shape, one sample per element) from numpy's generator."""
    b = _std(b)
    return _out(b * rng.standard_normal(b.shape))


def sample_triangular_distribution_vec(b: np.ndarray | float, rng: np.random.Generator) -> np.ndarray | float:
    """Zero-mean triangular samples of std b (support +-sqrt(6) b, any shape) from numpy's generator."""
    b = _std(b)
    return _out(_SQRT6 * b * rng.triangular(-1.0, 0.0, 1.0, size=b.shape))


# --- odometry motion model (Tables 5.5 and 5.6) -----------------------------------------------------------------


def _alphas(alpha: np.ndarray, n: int) -> np.ndarray:
    alpha = np.asarray(alpha, dtype=float)
    if alpha.shape != (n,) or np.any(alpha < 0) or not np.all(np.isfinite(alpha)):
        raise FieldlocError(Code.MOTION_BAD_INPUT, f"alpha must be {n} finite values >= 0, got {alpha}")
    return alpha


def _poses(x: np.ndarray, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.ndim not in (1, 2) or x.shape[-1] != 3 or not np.all(np.isfinite(x)):
        raise FieldlocError(Code.MOTION_BAD_INPUT, f"{name} must be (3,) or (N, 3) finite (x, y, theta), got {x.shape}")
    return x


def odometry_deltas(x_prev: np.ndarray, x: np.ndarray, spot_turn_below: float = 0.0,
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(delta_rot1, delta_trans, delta_rot2) in rad, m, rad of the move x_prev -> x, poses (..., 3) (x, y, theta).

    A move shorter than spot_turn_below (m) is taken as a turn on the spot (delta_rot1 = 0): the direction of a
    few millimetres of travel is noise, and would otherwise count as rotation."""
    x_prev, x = np.asarray(x_prev, dtype=float), np.asarray(x, dtype=float)
    dx, dy = x[..., 0] - x_prev[..., 0], x[..., 1] - x_prev[..., 1]
    delta_trans = np.hypot(dx, dy)
    delta_rot1 = np.where(delta_trans < spot_turn_below, 0.0, normalize_angle(np.arctan2(dy, dx) - x_prev[..., 2]))
    delta_rot2 = normalize_angle(x[..., 2] - x_prev[..., 2] - delta_rot1)
    return delta_rot1, delta_trans, delta_rot2


def motion_model_odometry(
    x: np.ndarray, x_prev: np.ndarray, u: tuple[np.ndarray, np.ndarray], alpha: np.ndarray,
    prob: ProbFn = prob_normal_distribution,
) -> float:
    """p(x | u, x_prev), Table 5.5: x, x_prev (3,) world poses; u = (xbar_prev, xbar) odometry poses (3,) each."""
    alpha1, alpha2, alpha3, alpha4 = _alphas(alpha, 4)
    xbar_prev, xbar = (np.asarray(p, dtype=float) for p in u)
    delta_rot1 = math.atan2(xbar[1] - xbar_prev[1], xbar[0] - xbar_prev[0]) - xbar_prev[2]
    delta_trans = math.hypot(xbar_prev[0] - xbar[0], xbar_prev[1] - xbar[1])
    delta_rot2 = xbar[2] - xbar_prev[2] - delta_rot1
    delta_rot1_hat = math.atan2(x[1] - x_prev[1], x[0] - x_prev[0]) - x_prev[2]
    delta_trans_hat = math.hypot(x_prev[0] - x[0], x_prev[1] - x[1])
    delta_rot2_hat = x[2] - x_prev[2] - delta_rot1_hat
    delta_rot1, delta_rot2 = normalize_angle(delta_rot1), normalize_angle(delta_rot2)
    delta_rot1_hat, delta_rot2_hat = normalize_angle(delta_rot1_hat), normalize_angle(delta_rot2_hat)
    p1 = prob(normalize_angle(delta_rot1 - delta_rot1_hat), alpha1 * abs(delta_rot1_hat) + alpha2 * delta_trans_hat)
    p2 = prob(delta_trans - delta_trans_hat,
              alpha3 * delta_trans_hat + alpha4 * (abs(delta_rot1_hat) + abs(delta_rot2_hat)))
    p3 = prob(normalize_angle(delta_rot2 - delta_rot2_hat), alpha1 * abs(delta_rot2_hat) + alpha2 * delta_trans_hat)
    return float(p1 * p2 * p3)


def motion_model_odometry_vec(
    x: np.ndarray, x_prev: np.ndarray, u: tuple[np.ndarray, np.ndarray], alpha: np.ndarray,
    prob: ProbFn = prob_normal_distribution,
) -> np.ndarray:
    """motion_model_odometry over many hypotheses: x, x_prev (N, 3) or (3,) broadcast; returns (N,) densities."""
    alpha1, alpha2, alpha3, alpha4 = _alphas(alpha, 4)
    x, x_prev = np.atleast_2d(_poses(x, "x")), np.atleast_2d(_poses(x_prev, "x_prev"))
    delta_rot1, delta_trans, delta_rot2 = odometry_deltas(*u)
    delta_rot1_hat, delta_trans_hat, delta_rot2_hat = odometry_deltas(x_prev, x)
    p1 = prob(normalize_angle(delta_rot1 - delta_rot1_hat), alpha1 * np.abs(delta_rot1_hat) + alpha2 * delta_trans_hat)
    p2 = prob(delta_trans - delta_trans_hat,
              alpha3 * delta_trans_hat + alpha4 * (np.abs(delta_rot1_hat) + np.abs(delta_rot2_hat)))
    p3 = prob(normalize_angle(delta_rot2 - delta_rot2_hat), alpha1 * np.abs(delta_rot2_hat) + alpha2 * delta_trans_hat)
    return np.asarray(p1 * p2 * p3, dtype=float)


def sample_motion_model_odometry(
    u: tuple[np.ndarray, np.ndarray], x: np.ndarray, alpha: np.ndarray, rng: np.random.Generator,
    n: int | None = None, sample: SampleFn = sample_normal_distribution_vec,
) -> np.ndarray:
    """Table 5.6 for a particle set: x (3,) or (N, 3) world poses, u = (xbar_prev, xbar); returns (N, 3) poses.

    With x (3,) and n given, draws n samples from the one pose; with x (3,) and n None, one sample (1, 3).
    """
    alpha1, alpha2, alpha3, alpha4 = _alphas(alpha, 4)
    x = np.atleast_2d(_poses(x, "x"))
    if n is not None:
        if x.shape[0] not in (1, n):
            raise FieldlocError(Code.MOTION_BAD_INPUT, f"n={n} but x holds {x.shape[0]} particles")
        x = np.broadcast_to(x, (n, 3))
    delta_rot1, delta_trans, delta_rot2 = (float(d) for d in odometry_deltas(*u))
    ones = np.ones(x.shape[0])
    delta_rot1_hat = delta_rot1 - sample((alpha1 * abs(delta_rot1) + alpha2 * delta_trans) * ones, rng)
    delta_trans_hat = delta_trans - sample(
        (alpha3 * delta_trans + alpha4 * (abs(delta_rot1) + abs(delta_rot2))) * ones, rng)
    delta_rot2_hat = delta_rot2 - sample((alpha1 * abs(delta_rot2) + alpha2 * delta_trans) * ones, rng)
    theta = x[:, 2]
    return np.stack([
        x[:, 0] + delta_trans_hat * np.cos(theta + delta_rot1_hat),
        x[:, 1] + delta_trans_hat * np.sin(theta + delta_rot1_hat),
        normalize_angle(theta + delta_rot1_hat + delta_rot2_hat),
    ], axis=1)


def odometry_increment_covariance(
    delta_rot1: float, delta_trans: float, delta_rot2: float, alpha: np.ndarray,
) -> np.ndarray:
    """(3, 3) covariance of the increment (x m, y m, yaw rad) in the previous pose's frame, first order.

    The rot1/trans/rot2 noise of Table 5.6 (standard deviations as there) pushed through
    (trans cos rot1, trans sin rot1, rot1 + rot2).
    """
    alpha1, alpha2, alpha3, alpha4 = _alphas(alpha, 4)
    sigma_rot1 = alpha1 * abs(delta_rot1) + alpha2 * delta_trans
    sigma_trans = alpha3 * delta_trans + alpha4 * (abs(delta_rot1) + abs(delta_rot2))
    sigma_rot2 = alpha1 * abs(delta_rot2) + alpha2 * delta_trans
    c, s = math.cos(delta_rot1), math.sin(delta_rot1)
    J = np.array([
        [-delta_trans * s, c, 0.0],
        [delta_trans * c, s, 0.0],
        [1.0, 0.0, 1.0],
    ])
    return J @ np.diag([sigma_rot1**2, sigma_trans**2, sigma_rot2**2]) @ J.T


def planar_increment_pose3_covariance(
    cov_increment: np.ndarray, delta_yaw: float, sigma_z: float, sigma_roll_pitch: float,
) -> np.ndarray:
    """(6, 6) covariance in GTSAM's Pose3 tangent (rx, ry, rz, x, y, z), right perturbation, of a planar increment.

    cov_increment (3, 3) is of (x, y, yaw) in the previous frame; the tangent's translation is in the end frame of
    the increment, hence the rotation by -delta_yaw. z (m) and roll/pitch (rad) get the given independent sigmas.
    """
    cov_increment = np.asarray(cov_increment, dtype=float)
    if cov_increment.shape != (3, 3):
        raise FieldlocError(Code.MOTION_BAD_INPUT, f"cov_increment must be (3, 3), got {cov_increment.shape}")
    c, s = math.cos(delta_yaw), math.sin(delta_yaw)
    # rows: tangent (rx, ry, rz, x, y, z); columns: (x, y, yaw, z, roll, pitch)
    J = np.zeros((6, 6))
    J[2, 2] = 1.0
    J[3, 0], J[3, 1], J[4, 0], J[4, 1] = c, s, -s, c
    J[5, 3], J[0, 4], J[1, 5] = 1.0, 1.0, 1.0
    cov = np.zeros((6, 6))
    cov[:3, :3] = cov_increment
    cov[3:, 3:] = np.diag([sigma_z**2, sigma_roll_pitch**2, sigma_roll_pitch**2])
    return J @ cov @ J.T


# --- velocity motion model (Tables 5.1 and 5.3); noise terms are variances, std = their square root -------------


def _velocity_stds(v: float | np.ndarray, w: float | np.ndarray, alpha: np.ndarray) -> tuple:
    alpha1, alpha2, alpha3, alpha4, alpha5, alpha6 = _alphas(alpha, 6)
    v2, w2 = np.square(v), np.square(w)
    return (np.sqrt(alpha1 * v2 + alpha2 * w2), np.sqrt(alpha3 * v2 + alpha4 * w2), np.sqrt(alpha5 * v2 + alpha6 * w2))


def _arc_from_poses(x_prev: np.ndarray, x: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(v_hat m/s, w_hat rad/s, gamma_hat rad/s) of the circular arc from x_prev (tangent to its heading) to x.

    Written in x_prev's frame with the signed curvature kappa = 1/r* instead of the book's centre (x*, y*): the same
    arc, with the straight line as the limit kappa = 0 and v_hat signed correctly for right turns (the book's
    errata). delta_theta in (-pi, pi] is the heading change along the arc.
    """
    theta = x_prev[..., 2]
    dx, dy = x[..., 0] - x_prev[..., 0], x[..., 1] - x_prev[..., 1]
    forward = np.cos(theta) * dx + np.sin(theta) * dy
    left = -np.sin(theta) * dx + np.cos(theta) * dy
    chord2 = forward**2 + left**2
    kappa = np.divide(2.0 * left, chord2, out=np.zeros_like(chord2), where=chord2 > 0)
    delta_theta = np.arctan2(kappa * forward, 1.0 - kappa * left)
    half = delta_theta / 2.0
    # arc length = chord along the arc's mid heading / sinc(delta_theta / 2); sinc >= 2/pi here, so no division by 0
    arc_length = (forward * np.cos(half) + left * np.sin(half)) / np.sinc(half / np.pi)
    v_hat = arc_length / dt
    w_hat = delta_theta / dt
    gamma_hat = normalize_angle(x[..., 2] - theta - delta_theta) / dt
    return v_hat, w_hat, gamma_hat


def _dt(dt: float) -> float:
    if not (np.isfinite(dt) and dt > 0):
        raise FieldlocError(Code.MOTION_BAD_INPUT, f"dt must be > 0 seconds, got {dt}")
    return float(dt)


def motion_model_velocity(
    x: np.ndarray, x_prev: np.ndarray, u: tuple[float, float], dt: float, alpha: np.ndarray,
    prob: ProbFn = prob_normal_distribution,
) -> float:
    """p(x | u, x_prev), Table 5.1: x, x_prev (3,) world poses, u = (v m/s, w rad/s) held for dt seconds."""
    v, w = float(u[0]), float(u[1])
    v_hat, w_hat, gamma_hat = _arc_from_poses(_poses(x_prev, "x_prev"), _poses(x, "x"), _dt(dt))
    sigma_v, sigma_w, sigma_gamma = _velocity_stds(v, w, alpha)
    return float(prob(v - v_hat, sigma_v) * prob(w - w_hat, sigma_w) * prob(gamma_hat, sigma_gamma))


def motion_model_velocity_vec(
    x: np.ndarray, x_prev: np.ndarray, u: tuple[float, float], dt: float, alpha: np.ndarray,
    prob: ProbFn = prob_normal_distribution,
) -> np.ndarray:
    """motion_model_velocity over many hypotheses: x, x_prev (N, 3) or (3,) broadcast; u = (v, w) and dt scalars
    or (N,) (one command and interval per hypothesis); returns (N,) densities."""
    x, x_prev = np.atleast_2d(_poses(x, "x")), np.atleast_2d(_poses(x_prev, "x_prev"))
    x, x_prev = np.broadcast_arrays(x, x_prev)
    v, w = np.asarray(u[0], dtype=float), np.asarray(u[1], dtype=float)
    dt = np.asarray(dt, dtype=float)
    if not np.all(np.isfinite(dt) & (dt > 0)):
        raise FieldlocError(Code.MOTION_BAD_INPUT, "dt must be > 0 seconds")
    v_hat, w_hat, gamma_hat = _arc_from_poses(x_prev, x, dt)
    sigma_v, sigma_w, sigma_gamma = _velocity_stds(v, w, alpha)
    return np.asarray(prob(v - v_hat, sigma_v) * prob(w - w_hat, sigma_w) * prob(gamma_hat, sigma_gamma))


def sample_motion_model_velocity(
    u: tuple[float, float], x: np.ndarray, dt: float, alpha: np.ndarray, rng: np.random.Generator,
    n: int | None = None, sample: SampleFn = sample_normal_distribution_vec,
) -> np.ndarray:
    """Table 5.3 for a particle set: x (3,) or (N, 3) world poses, u = (v m/s, w rad/s) for dt s; returns (N, 3).

    The arc x - v/w sin(theta) + v/w sin(theta + w dt) is evaluated as v dt cos(theta + w dt / 2) sinc(w dt / 2),
    identical for w != 0 and the straight line for w = 0.
    """
    dt = _dt(dt)
    x = np.atleast_2d(_poses(x, "x"))
    if n is not None:
        if x.shape[0] not in (1, n):
            raise FieldlocError(Code.MOTION_BAD_INPUT, f"n={n} but x holds {x.shape[0]} particles")
        x = np.broadcast_to(x, (n, 3))
    v, w = float(u[0]), float(u[1])
    sigma_v, sigma_w, sigma_gamma = _velocity_stds(v, w, alpha)
    ones = np.ones(x.shape[0])
    v_hat = v + sample(sigma_v * ones, rng)
    w_hat = w + sample(sigma_w * ones, rng)
    gamma_hat = sample(sigma_gamma * ones, rng)
    theta = x[:, 2]
    turn = w_hat * dt
    chord = v_hat * dt * np.sinc(turn / (2.0 * np.pi))
    return np.stack([
        x[:, 0] + chord * np.cos(theta + turn / 2.0),
        x[:, 1] + chord * np.sin(theta + turn / 2.0),
        normalize_angle(theta + turn + gamma_hat * dt),
    ], axis=1)


def integrate_velocity(commands: np.ndarray, x0: np.ndarray, times: np.ndarray,
                       scale: tuple[float, float] = (1.0, 1.0)) -> np.ndarray:
    """Dead reckoning: poses (K, 3) at `times` (sorted, s) from x0 (3,) at commands[0, 0], integrating velocity
    commands (N, 3) (time, v m/s, w rad/s; each held until the next row, the last one held on) as exact arcs,
    after multiplying v and w by `scale`. Times before the first command get x0."""
    commands = np.asarray(commands, dtype=np.float64)
    t, v, w = commands[:, 0], commands[:, 1] * scale[0], commands[:, 2] * scale[1]
    times = np.asarray(times, dtype=np.float64)
    # the pose at each command time, then a partial arc from the last command before each query time
    dt = np.diff(t)
    theta = x0[2] + np.concatenate([[0.0], np.cumsum(w[:-1] * dt)])
    turn = w[:-1] * dt
    chord = v[:-1] * dt * np.sinc(turn / (2.0 * np.pi))
    x = x0[0] + np.concatenate([[0.0], np.cumsum(chord * np.cos(theta[:-1] + turn / 2.0))])
    y = x0[1] + np.concatenate([[0.0], np.cumsum(chord * np.sin(theta[:-1] + turn / 2.0))])
    j = np.clip(np.searchsorted(t, times, side="right") - 1, 0, len(t) - 1)
    h = np.maximum(times - t[j], 0.0)
    turn_q = w[j] * h
    chord_q = v[j] * h * np.sinc(turn_q / (2.0 * np.pi))
    return np.column_stack([x[j] + chord_q * np.cos(theta[j] + turn_q / 2.0),
                            y[j] + chord_q * np.sin(theta[j] + turn_q / 2.0),
                            normalize_angle(theta[j] + turn_q)])


def increment_covariance(T_increment: np.ndarray, dt: float, motion: MotionConfig) -> np.ndarray:
    """(6, 6) covariance (GTSAM tangent order) of an odometry increment T_prev_cur (4, 4): the odometry model's
    alpha1..4 on its planar part (see odometry_deltas for short moves), a floor growing with the
    interval dt (s), and motion.sigma_z / sigma_roll_pitch on the rest."""
    dyaw = math.atan2(T_increment[1, 0], T_increment[0, 0])
    rot1, trans, rot2 = (float(d) for d in odometry_deltas(np.zeros(3), np.array(
        [T_increment[0, 3], T_increment[1, 3], dyaw]), motion.spot_turn_below))
    cov = odometry_increment_covariance(rot1, trans, rot2, np.asarray(motion.odometry_alpha))
    cov += np.diag([motion.floor_sigma_xy**2, motion.floor_sigma_xy**2, motion.floor_sigma_yaw**2]) * max(dt, 0.0)
    return planar_increment_pose3_covariance(cov, dyaw, motion.sigma_z, motion.sigma_roll_pitch)
