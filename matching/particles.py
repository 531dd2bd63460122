"""Monte Carlo localisation over (x, y, yaw) on the map's drivable ground (Probabilistic Robotics Tables 8.2, 8.4).

Particles are drawn over the ground map's free cells (the map-consistent motion model: a particle moved into an
obstacle or off the ground gets no weight), moved by the odometry motion model (Table 5.6) with the planar part of
each odometry increment, weighted by the endpoint model on the field's coarsest level, and resampled by the
low-variance sampler (Table 4.4) into as many particles as KLD-sampling asks for. The height and roll / pitch of
every particle come from the ground: the scan levelled by its own ground, at its height above it.
"""

import math
from dataclasses import dataclass

import numpy as np

from . import kernels
from .config import MatchingConfig
from .field import LikelihoodField
from .ground import GroundMap
from .motion import normalize_angle, sample_motion_model_odometry


@dataclass
class ParticleSummary:
    """The particles' main mode: the weighted mean pose (x, y, yaw) of those within mcl.mode_xy_m and
    mcl.mode_yaw_deg of the likeliest particle, the share of the weight there, their spread (weighted standard
    deviations of x-y distance, m, and yaw, rad) and the particle count."""

    mean: np.ndarray
    mass: float
    spread_xy: float
    spread_yaw: float
    count: int


def low_variance_sampler(weights: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Table 4.4: n indices drawn with one random offset r in [0, 1/n) and the comb r + (m - 1) / n over the
    cumulative normalised weights."""
    c = np.cumsum(weights / weights.sum())
    u = rng.uniform(0.0, 1.0 / n) + np.arange(n) / n
    return np.minimum(np.searchsorted(c, u, side="right"), len(weights) - 1)


def kld_bound(k: np.ndarray | int, epsilon: float, z_quantile: float) -> np.ndarray:
    """Table 8.4's sample count for k occupied bins: (k - 1) / (2 eps) (1 - 2 / (9 (k - 1)) + sqrt(2 / (9 (k - 1)))
    z_(1-delta))^3 (the Wilson-Hilferty approximation of the chi-square quantile); 1 for a single bin."""
    k = np.maximum(np.asarray(k, dtype=float) - 1.0, 1e-12)
    a = 2.0 / (9.0 * k)
    return np.where(k < 1.0, 1.0, k / (2.0 * epsilon) * (1.0 - a + np.sqrt(a) * z_quantile) ** 3)


def planar_pose(T: np.ndarray) -> np.ndarray:
    """(x, y, yaw) of a 4x4 pose (yaw of its x axis in the map's x-y plane)."""
    return np.array([T[0, 3], T[1, 3], math.atan2(T[1, 0], T[0, 0])])


class ParticleFilter:
    """MCL with KLD-sampling over the ground map's free cells; `start` spreads the particles, `update` moves them by
    an odometry increment and weighs them by a scan."""

    def __init__(self, field: LikelihoodField, ground: GroundMap, config: MatchingConfig, seed: int = 0):
        self.field, self.ground, self.config = field, ground, config
        self.mcl = config.mcl
        self.rng = np.random.default_rng(seed)
        self.particles = np.empty((0, 3))
        self.log_weights = np.empty(0)
        self._mode = np.zeros(0, dtype=bool)  # the particles of the last summary's main mode

    def start(self, near: np.ndarray | None = None, radius: float = 0.0) -> None:
        """Particles over every free cell (uniform in position and yaw), or, given the pose `near` (4x4), over the
        free cells within `radius` m of its position (over every free cell if none is that near)."""
        if near is None:
            xy = self.ground.sample_free(self.mcl.particles_global, self.rng)
        else:
            n = self.mcl.particles_local
            d = np.sqrt(self.rng.uniform(0.0, 1.0, n)) * radius  # uniform over the disc, then the free draws kept
            a = self.rng.uniform(-math.pi, math.pi, n)
            xy = near[:2, 3] + np.stack([d * np.cos(a), d * np.sin(a)], axis=1)
            xy = xy[self.ground.is_free(xy)]
            if len(xy) == 0:
                xy = self.ground.sample_free(self.mcl.particles_global, self.rng)
        self.particles = np.column_stack([xy, self.rng.uniform(-math.pi, math.pi, len(xy))])
        self.log_weights = np.zeros(len(xy))

    def poses(self, particles: np.ndarray, R_level: np.ndarray, height: float) -> tuple[np.ndarray, np.ndarray]:
        """(Rs (K, 3, 3), ts (K, 3)) of T_map_lidar for particles (K, 3): Rz(yaw) R_level at the ground's height plus
        the lidar's `height` above it (NaN height off the ground)."""
        c, s = np.cos(particles[:, 2]), np.sin(particles[:, 2])
        Rz = np.zeros((len(particles), 3, 3))
        Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
        ts = np.column_stack([particles[:, :2], self.ground.height_at(particles[:, :2]) + height])
        return np.ascontiguousarray(Rz @ R_level), ts

    def weigh(self, points_lidar: np.ndarray, R_level: np.ndarray, height: float) -> None:
        """Add the scan's tempered endpoint log-likelihood (field's coarsest level) to every particle's log weight;
        particles off the free ground get none (-inf)."""
        grid, model = self.field.levels[0], self.config.model
        free = self.ground.is_free(self.particles[:, :2])
        scores = np.full(len(self.particles), -np.inf)
        if free.any():
            Rs, ts = self.poses(self.particles[free], R_level, height)
            scores[free] = kernels.scores(points_lidar, Rs, ts, grid.args(), grid.sigma_hit, model.z_hit,
                                          model.z_rand / model.z_max)
        self.log_weights = self.log_weights + self.mcl.likelihood_power * scores

    def resample(self) -> None:
        """Low-variance resampling into the KLD-sampling count: the particles drawn by weight, in the sampler's order,
        until their occupied bins (mcl.bin_xy_m, mcl.bin_yaw_deg) need no more (between particles_min and
        particles_max); the weights then equal."""
        w = np.exp(self.log_weights - self.log_weights.max())
        idx = low_variance_sampler(w, self.mcl.particles_max, self.rng)
        drawn = self.particles[self.rng.permutation(idx)]  # the comb is ordered: any prefix must be a fair sample
        bins = np.column_stack([np.floor(drawn[:, :2] / self.mcl.bin_xy_m),
                                np.floor(drawn[:, 2] / math.radians(self.mcl.bin_yaw_deg))]).astype(np.int64)
        _, first = np.unique(bins, axis=0, return_index=True)
        occupied = np.zeros(len(drawn), dtype=np.int64)
        occupied[first] = 1
        k = np.cumsum(occupied)  # bins occupied by the first m + 1 particles
        need = kld_bound(k, self.mcl.kld_epsilon, self.mcl.kld_z)
        enough = np.nonzero(np.arange(1, len(drawn) + 1) >= np.maximum(need, self.mcl.particles_min))[0]
        n = int(enough[0]) + 1 if len(enough) else len(drawn)
        self.particles, self.log_weights = drawn[:n], np.zeros(n)

    def move(self, increment: np.ndarray) -> None:
        """Move every particle by the planar part of an odometry increment T_prev_cur (4x4, lidar frame), sampled
        from the odometry motion model (config.motion.odometry_alpha)."""
        u = (np.zeros(3), planar_pose(increment))
        self.particles = sample_motion_model_odometry(u, self.particles, np.asarray(self.config.motion.odometry_alpha),
                                                      self.rng)

    def update(self, points_lidar: np.ndarray, R_level: np.ndarray, height: float,
               increment: np.ndarray | None = None) -> ParticleSummary:
        """One MCL step: resample (after the first scan), move by `increment` when given, weigh by the scan
        (points already sub-sampled, lidar frame); returns the weighted summary."""
        if increment is not None:
            self.resample()
            self.move(increment)
        self.weigh(np.ascontiguousarray(points_lidar, dtype=np.float64), R_level, height)
        if not np.isfinite(self.log_weights).any():  # every particle left the ground: start over
            self.start()
            self.weigh(np.ascontiguousarray(points_lidar, dtype=np.float64), R_level, height)
        return self.summary()

    def reject_mode(self) -> None:
        """The main mode of the last summary is not the place (its refined match failed the checks): its particles
        lose their weight (all of them lost: a fresh start over the map)."""
        self.log_weights[self._mode] = -np.inf
        if not np.isfinite(self.log_weights).any():
            self.start()

    def summary(self) -> ParticleSummary:
        w = np.exp(self.log_weights - self.log_weights.max())
        w /= w.sum()
        best = self.particles[np.argmax(w)]
        near = ((np.hypot(*(self.particles[:, :2] - best[:2]).T) < self.mcl.mode_xy_m)
                & (np.abs(normalize_angle(self.particles[:, 2] - best[2])) < math.radians(self.mcl.mode_yaw_deg)))
        self._mode = near
        p, w_mode = self.particles[near], w[near]
        mass = float(w_mode.sum())
        w_mode = w_mode / mass
        mean_xy = w_mode @ p[:, :2]
        yaw = best[2] + math.atan2(w_mode @ np.sin(p[:, 2] - best[2]), w_mode @ np.cos(p[:, 2] - best[2]))
        spread_xy = math.sqrt(w_mode @ np.sum((p[:, :2] - mean_xy) ** 2, axis=1))
        spread_yaw = math.sqrt(w_mode @ normalize_angle(p[:, 2] - yaw) ** 2)
        return ParticleSummary(np.array([*mean_xy, normalize_angle(yaw)]), mass, spread_xy, spread_yaw,
                               len(self.particles))
