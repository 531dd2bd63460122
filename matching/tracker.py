"""The tracker interface: what the plain (Localizer), fused (landmarks.FusedLocalizer) and recovering (Recovery)
trackers offer their callers, the service and the offline pipeline alike."""

from abc import ABC, abstractmethod

import numpy as np

from .codes import Code
from .errors import FieldlocError
from .states import State


class Tracker(ABC):
    """Tracks T_map_lidar over a scan stream from an initial pose. `state` is the tracking state after the last
    input; `fuses_landmarks` says whether add_landmarks() is offered."""

    state: State
    fuses_landmarks: bool = False

    @abstractmethod
    def reset(self, T_map_lidar: np.ndarray, covariance: np.ndarray | None = None) -> None:
        """(Re)start tracking from T_map_lidar (4x4) with its (6, 6) covariance (GTSAM tangent order) if known."""

    @abstractmethod
    def step(self, points_lidar: np.ndarray, name: str = "scan", stamp: float | None = None,
             times: np.ndarray | None = None):
        """Localise one raw scan (N, 3, lidar frame; stamp s; per-point times (N,) s): its Estimate, or None when
        the tracker has no pose for it (relocalising without a candidate)."""

    def add_landmarks(self, message) -> dict[str, int]:
        """Queue a landmarks.LandmarkMessage for the next scan; returns its rejected sightings' counts by reason.
        Only a tracker whose `fuses_landmarks` is true takes them."""
        raise FieldlocError(Code.LANDMARKS_UNUSED, "landmarks need the fused tracker (config fusion)")
