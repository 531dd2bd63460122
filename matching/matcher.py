"""Gradient scan matching on SE(3): Levenberg-Marquardt on the endpoint model, IRLS weights, coarse to fine."""

from dataclasses import dataclass

import numpy as np

from . import kernels
from .config import MatcherConfig, ModelConfig, RecoveryConfig
from .correlation import correlated_scale
from .field import FieldGrid, LikelihoodField
from .learn import bin_index, incidence_deg


@dataclass
class MatchResult:
    """What a caller needs to judge a match; H and covariance in the tangent (rx, ry, rz, x, y, z) of T_map_lidar."""

    T_map_lidar: np.ndarray
    converged: bool
    iterations: int
    score: float  # log-likelihood per query point at the finest level's distances, the endpoint model at report_sigma
    inlier_fraction: float  # query points within inlier_sigmas * report_sigma of the map, finest level
    num_points: int
    H: np.ndarray  # (6, 6) information of the finest level (Gauss-Newton, IRLS weights)
    covariance: np.ndarray  # (6, 6) inverse of H times covariance_scale
    covariance_scale: float  # the residuals' size and spatial correlation against H's independent sigma_hit
    min_eigenvalue: float  # smallest eigenvalue of H: small means a degenerate direction
    degenerate_direction: np.ndarray  # (6,) its eigenvector
    fallback: bool = False  # the surface level had too little to hold on to: the coarser level's pose and H


class ScanMatcher:
    """Registers a downsampled scan against a likelihood field, from coarse to fine levels."""

    def __init__(self, field: LikelihoodField, matcher: MatcherConfig, model: ModelConfig):
        self.field = field
        self.config = matcher
        self.model = model

    def _model(self, grid: FieldGrid) -> tuple:
        """The kernels' model tuple at a level (`kernels.normal_equations`)."""
        c, m = self.config, self.model
        return (grid.sigma_hit, m.z_hit, m.z_rand / m.z_max, c.inlier_sigmas * grid.sigma_hit, c.point_weight,
                c.thickness**2)

    def _refine(self, grid: FieldGrid, points: np.ndarray, weights: np.ndarray, T: np.ndarray):
        """Levenberg-Marquardt at one level; returns (T, cost, inliers, H, converged, iterations, index). A coarse
        level stops at a step coarser by the square of its resolution's ratio to the finest (the finer levels
        refine it)."""
        c = self.config
        min_step = c.min_step * (grid.resolution / self.field.levels[-1].resolution) ** 2
        return kernels.levenberg_marquardt(points, weights, T, grid.args(), self._model(grid), c.max_iterations,
                                           c.lambda_init, min_step, c.rounds, c.early_stride, c.threads)

    def stride(self, grid: FieldGrid) -> int:
        """A coarse level needs fewer points: it uses every k-th query point, k = resolution / coarse_spacing."""
        return max(1, int(grid.resolution / self.config.coarse_spacing))

    def match(self, points_lidar: np.ndarray, T_map_lidar_init: np.ndarray,
              counts: np.ndarray | None = None) -> MatchResult:
        """Register query points (N, 3, lidar frame, one per voxel) starting from T_map_lidar_init.

        `counts` (N,) are the raw points behind each query point: it weighs counts ** count_weight_power
        (normalised to mean 1), partway back to the textbook model where every beam counts.
        """
        points = np.ascontiguousarray(points_lidar, dtype=np.float64)
        power = self.config.count_weight_power
        weights = np.ones(len(points)) if counts is None else np.asarray(counts, float) ** power
        weights /= weights.mean()
        T = np.asarray(T_map_lidar_init, dtype=np.float64)
        iterations, coarser = 0, None
        for grid in self.field.levels:
            k = self.stride(grid)
            if self.model.by_angle and grid is self.field.levels[-1]:
                weights = weights * self.angle_weights(grid, points, T)
            T_level, _, _, H_level, converged, its, index = self._refine(grid, np.ascontiguousarray(points[::k]),
                                                                         np.ascontiguousarray(weights[::k]), T)
            iterations += its
            if grid.surface and coarser is not None and self.unsupported(grid, points[::k], index, T_level):
                break  # keep the coarser level's pose: the surfaces do not support a refinement
            coarser = (grid, T_level, H_level, converged, index if len(index) == len(points) else None)
            T = T_level
        fallback = coarser[0] is not self.field.levels[-1]
        grid, T, H, converged, index = coarser
        finest = self.field.levels[-1]
        none = np.empty(0, dtype=np.int64)
        R, t = T[:3, :3].copy(), T[:3, 3].copy()
        d, g, w = kernels.residuals(points, weights, none if index is None else index, R, t, grid.args(),
                                    self._model(grid))
        scale = self.covariance_scale(grid, points, d, g, w, T)
        if grid is not finest:  # the report is the finest level's, wherever the pose came from
            d = kernels.residuals(points, weights, none, R, t, finest.args(), self._model(finest))[0]
        score, inliers = self.report(d, weights, finest.truncation)
        eigenvalues, eigenvectors = np.linalg.eigh(H)
        return MatchResult(T, converged, iterations, score, inliers, len(points), H, np.linalg.pinv(H) * scale, scale,
                           float(eigenvalues[0]), eigenvectors[:, 0], fallback)

    def unsupported(self, grid: FieldGrid, points: np.ndarray, index: np.ndarray, T: np.ndarray) -> bool:
        """Whether a surface level's refinement had too little to hold on to: fewer than matcher.min_surface_points
        query points held to a plane or a line within the level's truncation (a scan of few points, a map too sparse
        for surfaces where the scan sees it)."""
        if len(index) != len(points):
            return False
        d, _, w = kernels.residuals(np.ascontiguousarray(points), np.ones(len(points)), index, T[:3, :3].copy(),
                                    T[:3, 3].copy(), grid.args(), self._model(grid)[:4] + (0.0, 0.0))
        return int(np.count_nonzero((w > 0.0) & (d < grid.truncation))) < self.config.min_surface_points

    def report(self, d: np.ndarray, weights: np.ndarray, truncation: float) -> tuple[float, float]:
        """(score, inlier fraction) of a match from its points' finest-level distances d (N,): the endpoint model's
        log-likelihood at matcher.report_sigma (z_rand alone at the truncation: no surface there), weighted mean
        over the points, and the fraction within inlier_sigmas of it (and inside the truncation). Fixed terms,
        whatever the levels' sigmas:
        the recovery checks' thresholds are in them."""
        sigma, model = self.config.report_sigma, self.model
        hit = model.z_hit * np.exp(-0.5 * (d / sigma) ** 2) / (sigma * np.sqrt(2 * np.pi)) * (d < truncation)
        n = max(len(d), 1)
        return (float(np.sum(weights * np.log(hit + model.z_rand / model.z_max)) / n),
                float(np.count_nonzero(d < min(self.config.inlier_sigmas * sigma, truncation)) / n))

    def angle_weights(self, grid: FieldGrid, points_lidar: np.ndarray, T_map_lidar: np.ndarray) -> np.ndarray:
        """The angle-dependent endpoint model (model.by_angle) as weights (N,) on the query points at a level:
        (sigma_hit / sigma of the point's angle-of-incidence bin)^2, the angle between the beam and the level's
        gradient at T_map_lidar, taken half a node back along the beam (on the surface the gradient vanishes); 1
        where it vanishes there too (no surface within the truncation). Weighing a residual d / sigma_hit by
        (sigma_hit / sigma)^2 gives the hit term's normal equations of d / sigma (its responsibility stays
        sigma_hit's)."""
        R, t = T_map_lidar[:3, :3], T_map_lidar[:3, 3]
        u = points_lidar @ R.T
        u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-9)
        _, g = grid.distance(points_lidar @ R.T + t - 0.5 * grid.resolution * u)
        k = bin_index(incidence_deg(u, g), [0.0] + [b.up_to_deg for b in self.model.by_angle])
        sigma = np.array([b.sigma_hit for b in self.model.by_angle])
        return np.where(k >= 0, (grid.sigma_hit / sigma[np.maximum(k, 0)]) ** 2, 1.0)

    def covariance_scale(self, grid: FieldGrid, points_lidar: np.ndarray, d: np.ndarray, g: np.ndarray,
                         w: np.ndarray, T_map_lidar: np.ndarray) -> float:
        """The factor on H^-1 that the residuals at T_map_lidar call for (`correlated_scale`): each point's
        residual vector (distance d times its gradient g, map frame) weighed by its IRLS weight w
        (`kernels.residuals`, as H weighs it), and the residuals of points within about
        matcher.residual_correlation_m counted as correlated."""
        points_map = points_lidar @ T_map_lidar[:3, :3].T + T_map_lidar[:3, 3]
        return float(correlated_scale(points_map, d[:, None] * g, w, grid.sigma_hit,
                                      self.config.residual_correlation_m, self.config.correlation_cell))


def match_failure(match: MatchResult, c: RecoveryConfig) -> str | None:
    """Why a match cannot be TRACKING (the recovery section's checks), or None when it passes."""
    if match.inlier_fraction < c.track_inlier_fraction:
        return f"inlier fraction {match.inlier_fraction:.2f} < {c.track_inlier_fraction}"
    if match.score < c.track_min_score:
        return f"score {match.score:.2f} < {c.track_min_score}"
    sigma = float(np.sqrt(max(np.linalg.eigvalsh(match.covariance[3:, 3:])[-1], 0.0)))
    if not sigma <= c.track_max_sigma_m:
        return f"position sigma {sigma:.2f} m > {c.track_max_sigma_m} m"
    return None
