"""The odometry seed: KISS-ICP on the incoming scans, T_odom_lidar per scan."""

import os

import numpy as np
from kiss_icp.config import KISSConfig
from kiss_icp.kiss_icp import KissICP

from .config import OdometryConfig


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
        self._kiss = KissICP(kiss)

    def register(self, points_lidar: np.ndarray, times: np.ndarray | None = None,
                 guess: np.ndarray | None = None) -> np.ndarray:
        """Add a scan (N, 3, lidar frame) with optional per-point times (N,) in seconds; returns T_odom_lidar,
        the lidar's pose in KISS-ICP's odometry frame. `guess` (4, 4), the motion from the last scan's lidar frame
        to this one's, replaces KISS-ICP's own prediction (the last increment) for this scan."""
        if guess is not None:
            guess = np.array(guess, dtype=np.float64)
            U, _, Vt = np.linalg.svd(guess[:3, :3])  # Sophus insists on a rotation orthogonal to ~1e-10
            guess[:3, :3] = U @ Vt
            self._kiss.last_delta = guess
        stamps = np.empty(0)
        if times is not None and len(times) and np.ptp(times) > 0:
            stamps = (times - times.min()) / np.ptp(times)  # KISS-ICP wants them normalised to [0, 1]
        self._kiss.register_frame(np.asarray(points_lidar, dtype=np.float64), stamps)
        return self._kiss.last_pose.copy()

    @property
    def last_increment(self) -> np.ndarray:
        """KISS-ICP's motion between its last two scans (its prediction of the next one); identity after one."""
        return self._kiss.last_delta.copy()


def threads_per_worker(workers: int) -> int:
    """KISS-ICP threads for each of `workers` trackers sharing this machine's cores (0: all cores, for one)."""
    return 0 if workers <= 1 else max(1, (os.cpu_count() or 1) // workers)
