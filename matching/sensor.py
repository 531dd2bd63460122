"""The endpoint (likelihood-field) sensor model: log p(z | x, m) = sum_k log(z_hit prob(dist_k, sigma_hit) + z_rand / z_max)."""

import math

import numpy as np

from . import kernels
from .config import ModelConfig
from .field import FieldGrid


def likelihood_field_range_finder_model(z: np.ndarray, T_map_lidar: np.ndarray, grid: FieldGrid, z_hit: float,
                                        z_rand: float, z_max: float) -> float:
    """The book's box, one endpoint at a time: log-likelihood of endpoints z (N, 3, lidar frame) at a pose.

    Max-range readings (range >= z_max) are skipped, as the model says.
    """
    log_q = 0.0
    for z_k in np.asarray(z, dtype=np.float64):
        if np.linalg.norm(z_k) >= z_max:
            continue
        x_z = T_map_lidar[:3, :3] @ z_k + T_map_lidar[:3, 3]
        dist = grid.distance(x_z[None])[0][0]
        prob = math.exp(-dist**2 / (2 * grid.sigma_hit**2)) / math.sqrt(2 * math.pi * grid.sigma_hit**2)
        log_q += math.log(z_hit * prob + z_rand / z_max)
    return log_q


def _within_range(points_lidar: np.ndarray, z_max: float) -> np.ndarray:
    points = np.asarray(points_lidar, dtype=np.float64)
    return np.ascontiguousarray(points[np.einsum("ij,ij->i", points, points) < z_max**2])


def endpoint_log_likelihoods(points_lidar: np.ndarray, T_map_lidar: np.ndarray, grid: FieldGrid,
                             model: ModelConfig) -> np.ndarray:
    """Log-likelihood of one scan (N, 3, lidar frame) at each of K poses T_map_lidar (K, 4, 4): (K,)."""
    T = np.asarray(T_map_lidar, dtype=np.float64).reshape(-1, 4, 4)
    points = _within_range(points_lidar, model.z_max)
    return kernels.scores(points, np.ascontiguousarray(T[:, :3, :3]), np.ascontiguousarray(T[:, :3, 3]),
                          grid.args(), grid.sigma_hit, model.z_hit, model.z_rand / model.z_max)


def endpoint_log_likelihood(points_lidar: np.ndarray, T_map_lidar: np.ndarray, grid: FieldGrid,
                            model: ModelConfig) -> float:
    """Log-likelihood of one scan (N, 3, lidar frame) at one pose T_map_lidar."""
    return float(endpoint_log_likelihoods(points_lidar, T_map_lidar, grid, model)[0])
