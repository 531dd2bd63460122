"""The fused tracker: a matching.Localizer whose KISS-ICP increments, scan matches and the landmark sightings
received since the last scan go through the GTSAM smoother; the matcher is seeded from the fused pose.

Sightings are taken at the next scan's pose (a 10 Hz scan stream puts them at most 0.1 s off), seen from the
tracked lidar frame.
"""

from collections import Counter

import numpy as np

from fieldloc.matching.config import Config
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.field import LikelihoodField
from fieldloc.matching.localizer import TRACKING, WAITING_FOR_POSE, Estimate, Localizer
from fieldloc.matching.motion import increment_covariance
from fieldloc.matching.se3 import inverse

from .fusion import Fusion
from .landmark_map import LandmarkMap, load_landmark_map
from .observations import LandmarkMessage, Observation

DEFAULT_INITIAL_COVARIANCE = np.diag([0.01**2] * 3 + [0.1**2] * 3)  # rad, m: a pose given to about 0.1 m


class FusedLocalizer:
    """Same reset/step/state as Localizer, plus add_landmarks()."""

    def __init__(self, field: LikelihoodField, config: Config, landmark_map: LandmarkMap | None = None):
        self.config = config
        self.localizer = Localizer(field, config)
        self.fusion = Fusion(config, landmark_map)
        self._pending: list[Observation] = []
        self._last: Estimate | None = None
        self._stamp = -np.inf

    @property
    def state(self) -> str:
        return self.localizer.state

    def reset(self, T_map_lidar: np.ndarray, covariance: np.ndarray | None = None) -> None:
        """(Re)start from T_map_lidar with its (6, 6) covariance (GTSAM tangent order; default about 0.1 m)."""
        covariance = DEFAULT_INITIAL_COVARIANCE if covariance is None else np.asarray(covariance, dtype=np.float64)
        self.localizer.reset(T_map_lidar)
        self.fusion.reset(T_map_lidar, covariance, self._stamp)
        self._pending, self._last = [], None

    def add_landmarks(self, message: LandmarkMessage) -> dict[str, int]:
        """Queue a message's sightings for the next scan; returns the counts of its rejected ones by reason."""
        rejected = Counter(code for code, _ in message.rejected)
        if self.localizer.state == WAITING_FOR_POSE:
            rejected["NO_INITIAL_POSE"] += len(message.observations)
        elif message.stamp < self._stamp:
            rejected["OUT_OF_ORDER"] += len(message.observations)
        else:
            self._pending.extend(message.observations)
        return dict(rejected)

    def step(self, points_lidar: np.ndarray, name: str = "scan", stamp: float | None = None,
             times: np.ndarray | None = None) -> Estimate:
        if stamp is None:
            raise FieldlocError("STAMP_MISSING", f"{name}: the fused tracker needs scan stamps")
        if stamp < self._stamp:
            raise FieldlocError("OUT_OF_ORDER", f"{name}: stamp {stamp} is before the last scan's {self._stamp}")
        est = self.localizer.step(points_lidar, name, stamp, times)
        if self._last is not None:
            T_inc = inverse(self._last.T_odom_lidar) @ est.T_odom_lidar
            self.fusion.predict(T_inc, increment_covariance(T_inc, stamp - self._stamp, self.config.motion), stamp)
        if est.state == TRACKING:
            self.fusion.add_match(est.T_map_lidar, est.covariance)
        self.fusion.observe(self._pending)
        self._pending = []
        T, covariance = self.fusion.update()
        self.localizer.correct(T)
        self._stamp, self._last = stamp, est
        est.T_map_lidar, est.covariance = T, covariance
        return est


def make_localizer(field: LikelihoodField, config: Config) -> Localizer | FusedLocalizer:
    """The tracker the config asks for: fusion.enabled gives a FusedLocalizer (with landmarks.map if set)."""
    if not config.fusion.enabled:
        return Localizer(field, config)
    landmark_map = load_landmark_map(config.landmarks.map) if config.landmarks.map else None
    return FusedLocalizer(field, config, landmark_map)
