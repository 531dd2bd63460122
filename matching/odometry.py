"""The odometry seed: KISS-ICP on the incoming scans, T_odom_lidar per scan."""

import numpy as np
from kiss_icp.config import KISSConfig
from kiss_icp.kiss_icp import KissICP

from .config import OdometryConfig


class KissOdometry:
    """KISS-ICP through its Python API, sweep deskewing off (scans carry no usable per-point times)."""

    def __init__(self, config: OdometryConfig):
        kiss = KISSConfig()
        kiss.data.max_range = config.max_range
        kiss.data.min_range = config.min_range
        kiss.data.deskew = False
        kiss.mapping.voxel_size = config.voxel_size
        self._kiss = KissICP(kiss)

    def register(self, points_lidar: np.ndarray) -> np.ndarray:
        """Add a scan (N, 3, lidar frame); returns T_odom_lidar, the lidar's pose in KISS-ICP's odometry frame."""
        self._kiss.register_frame(np.asarray(points_lidar, dtype=np.float64), np.empty(0))
        return self._kiss.last_pose.copy()
