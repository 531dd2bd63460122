"""The odometry seed: KISS-ICP on the incoming scans, T_odom_lidar per scan."""

import os

import numpy as np
from kiss_icp.config import KISSConfig
from kiss_icp.kiss_icp import KissICP

from .config import OdometryConfig
from .se3 import se3_exp


class KissOdometry:
    """KISS-ICP through its Python API; a scan with per-point times is deskewed, one without is taken as is."""

    def __init__(self, config: OdometryConfig):
        kiss = KISSConfig()
        kiss.data.max_range = config.max_range
        kiss.data.min_range = config.min_range
        kiss.data.deskew = True  # KISS-ICP deskews only when times are given
        kiss.mapping.voxel_size = config.voxel_size
        kiss.mapping.max_points_per_voxel = config.max_points_per_voxel
        kiss.registration.max_num_threads = config.threads
        kiss.registration.max_num_iterations = config.max_iterations
        kiss.registration.convergence_criterion = config.convergence_criterion
        self._kiss = KissICP(kiss)
        self.scans = 0  # registered so far; from 2 on KISS-ICP has an increment (a velocity) of its own

    def register(self, points_lidar: np.ndarray, times: np.ndarray | None = None,
                 velocity: np.ndarray | None = None, gap: float | None = None) -> np.ndarray:
        """Add a scan (N, 3, lidar frame) with optional per-point times (N,) in seconds; returns T_odom_lidar,
        the lidar's pose in KISS-ICP's odometry frame. `velocity` (6,) (an se3_log tangent per second, in the last
        scan's lidar frame) with `gap` (s since the last scan) replaces KISS-ICP's own prediction, its last
        increment: the scan is predicted at exp(velocity gap) and deskewed by exp(velocity sweep), the sweep the
        span of the times (KISS-ICP deskews by its last increment: right only without drops)."""
        points = np.asarray(points_lidar, dtype=np.float64)
        timed = times is not None and len(times) > 0 and np.ptp(times) > 0
        if velocity is not None:
            if timed:  # deskewed here, by the motion over the sweep, and registered as deskewed
                points, timed = self.deskew(points, times, velocity), False
            self._kiss.last_delta = _rotation_exact(se3_exp(velocity * gap))
        self._kiss.register_frame(points, _normalised(times) if timed else np.empty(0))
        self.scans += 1
        return self._kiss.last_pose.copy()

    def deskew(self, points_lidar: np.ndarray, times: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        """The points (N, 3) taken at `times` (N,) s while moving at `velocity` (se3 tangent per second), moved
        into the lidar frame at the end of the sweep by KISS-ICP's preprocessor (which also crops the range)."""
        motion = _rotation_exact(se3_exp(velocity * np.ptp(times)))
        return self._kiss.preprocessor.preprocess(np.asarray(points_lidar, dtype=np.float64), _normalised(times),
                                                  motion)

    @property
    def last_increment(self) -> np.ndarray:
        """KISS-ICP's motion between its last two scans (its prediction of the next one); identity after one."""
        return self._kiss.last_delta.copy()


def uncorrected(config: OdometryConfig) -> OdometryConfig:
    """`config` with KISS-ICP's own ICP iteration bound: for odometry whose increments no match corrects (the
    relocaliser's particles, the bench peers' P2 seed), where KISS-ICP has to converge."""
    return config.model_copy(update={"max_iterations": KISSConfig().registration.max_num_iterations})


def _normalised(times: np.ndarray) -> np.ndarray:
    """Point times as KISS-ICP wants them: scaled to [0, 1] over the sweep."""
    return (times - times.min()) / np.ptp(times)


def _rotation_exact(T: np.ndarray) -> np.ndarray:
    """T with its rotation made orthogonal to machine precision: Sophus, inside KISS-ICP, checks to ~1e-10."""
    T = np.array(T, dtype=np.float64)
    U, _, Vt = np.linalg.svd(T[:3, :3])
    T[:3, :3] = U @ Vt
    return T


def threads_per_worker(workers: int) -> int:
    """KISS-ICP threads for each of `workers` trackers sharing this machine's cores (0: all cores, for one)."""
    return 0 if workers <= 1 else max(1, (os.cpu_count() or 1) // workers)
