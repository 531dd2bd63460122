"""The fused tracker: a matching.Localizer whose KISS-ICP increments, scan matches and the landmark sightings
received since the last scan go through the GTSAM smoother; the matcher is seeded from the fused pose.

Sightings are fused at the next scan's pose, seen from the tracked lidar frame: each is first moved from where the
sensor was when it was taken (its message's stamp minus `landmarks.latency`) into that scan's frame, along the
motion from the last estimate to this scan's match, interpolated in the tangent (constant velocity between scans).
An odometry increment that the scan match contradicts (outside the chi-square gate of both covariances: KISS-ICP
can slip in a corridor) is kept only as a loose link and counted.
"""

from collections import Counter
from dataclasses import replace

import gtsam
import numpy as np

from fieldloc.landmarks.config import FusedConfig
from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.field import LikelihoodField
from fieldloc.matching.ground import GroundMap
from fieldloc.matching.localizer import Estimate, Localizer
from fieldloc.matching.motion import increment_covariance
from fieldloc.matching.recovery import Recovery
from fieldloc.matching.relocalizer import Relocalizer
from fieldloc.matching.se3 import inverse, pose_from_xyzrpy, se3_exp, se3_log
from fieldloc.matching.states import State
from fieldloc.matching.tracker import Tracker

from .landmark_map import LandmarkMap, load_landmark_map
from .observations import LandmarkMessage, Observation
from .smoother import Fusion
from .triangulation import bearing_residuals, triangulate_bearings

DEFAULT_INITIAL_COVARIANCE = np.diag([0.01**2] * 3 + [0.1**2] * 3)  # rad, m: a pose given to about 0.1 m
# an odometry increment the match contradicts keeps the chain connected, and no more: 1 rad, 10 m
ODOMETRY_REJECTED_COVARIANCE = np.diag([1.0] * 3 + [100.0] * 3)


class FusedLocalizer(Tracker):
    """Same reset/step/state as Localizer, plus add_landmarks()."""

    fuses_landmarks = True

    def __init__(self, field: LikelihoodField, config: FusedConfig, landmark_map: LandmarkMap | None = None):
        self.config = config
        self.localizer = Localizer(field, config)
        self.fusion = Fusion(config, landmark_map)
        self._pending: list[tuple[float, list[Observation]]] = []  # (stamp, sightings) of queued messages
        self._last: Estimate | None = None
        self.odometry_rejected = 0
        self._stamp = -np.inf

    @property
    def state(self) -> State:
        return self.localizer.state

    def reset(self, T_map_lidar: np.ndarray, covariance: np.ndarray | None = None) -> None:
        """(Re)start from T_map_lidar with its (6, 6) covariance (GTSAM tangent order; default about 0.1 m)."""
        covariance = DEFAULT_INITIAL_COVARIANCE if covariance is None else np.asarray(covariance, dtype=np.float64)
        self.localizer.reset(T_map_lidar)
        self.fusion.reset(T_map_lidar, covariance, self._stamp)
        self._pending, self._last = [], None

    def add_landmarks(self, message: LandmarkMessage) -> dict[str, int]:
        """Queue a message's sightings for the next scan; returns the counts of its rejected ones by reason.
        Without a pose yet, three or more sightings of known landmarks initialise it (bearings resection)."""
        rejected = Counter(code for code, _ in message.rejected)
        if self.localizer.state == State.WAITING_FOR_POSE:
            start = pose_from_sightings(message.observations, self.fusion.map, self.config)
            if start is None:
                rejected[Code.NO_INITIAL_POSE] += len(message.observations)
            else:
                self.reset(*start)
        elif message.stamp < self._stamp:
            rejected[Code.OUT_OF_ORDER] += len(message.observations)
        else:
            self._pending.append((message.stamp, message.observations))
        return dict(rejected)

    def step(self, points_lidar: np.ndarray, name: str = "scan", stamp: float | None = None,
             times: np.ndarray | None = None) -> Estimate:
        if stamp is None:
            raise FieldlocError(Code.STAMP_MISSING, f"{name}: the fused tracker needs scan stamps")
        if stamp < self._stamp:
            raise FieldlocError(Code.OUT_OF_ORDER, f"{name}: stamp {stamp} is before the last scan's {self._stamp}")
        est = self.localizer.step(points_lidar, name, stamp, times)
        sightings = self._sightings_at(stamp, est.T_map_lidar)
        if self._last is not None:
            T_inc = inverse(self._last.T_odom_lidar) @ est.T_odom_lidar
            cov_inc = increment_covariance(T_inc, stamp - self._stamp, self.config.motion)
            if est.state == State.TRACKING and not self._odometry_agrees(T_inc, cov_inc, est):
                self.odometry_rejected += 1
                cov_inc = ODOMETRY_REJECTED_COVARIANCE
            self.fusion.predict(T_inc, cov_inc, stamp)
        if est.state == State.TRACKING:
            self.fusion.add_match(est.T_map_lidar, est.covariance)
        self.fusion.observe(sightings)
        self._pending = []
        T, covariance = self.fusion.update()
        self.localizer.correct(T)
        self._stamp, self._last = stamp, est
        est.T_map_lidar, est.covariance = T, covariance
        return est

    def _sightings_at(self, stamp: float, T_map_lidar: np.ndarray) -> list[Observation]:
        """The queued sightings moved into the frame of the scan at `stamp` matched at T_map_lidar, each from
        where it was taken, at constant velocity from the last estimate (not KISS-ICP's increment: it may have
        restarted); as they are before the first scan."""
        if self._last is None or not stamp > self._stamp:
            return [o for _, observations in self._pending for o in observations]
        motion = inverse(self._last.T_map_lidar) @ T_map_lidar
        moved = []
        for t, observations in self._pending:
            a = np.clip((t - self.config.landmarks.latency - self._stamp) / (stamp - self._stamp), -1.0, 1.0)
            moved += sightings_in_frame(observations, inverse(motion) @ se3_exp(a * se3_log(motion)))
        return moved

    def _odometry_agrees(self, T_inc: np.ndarray, cov_inc: np.ndarray, est: Estimate) -> bool:
        """Whether the match lies within the chi-square gate of the odometry's prediction (both uncertain)."""
        Ad = gtsam.Pose3(inverse(T_inc)).AdjointMap()
        S = Ad @ self.fusion.covariance @ Ad.T + cov_inc + est.covariance
        xi = se3_log(inverse(self.fusion.T @ T_inc) @ est.T_map_lidar)
        return float(xi @ np.linalg.solve(S, xi)) <= self.config.fusion.odometry_gate_chi2


def sightings_in_frame(observations: list[Observation], T_frame_seen: np.ndarray) -> list[Observation]:
    """The sightings taken from sensor pose `seen`, as seen from `frame` (T_frame_seen: seen's pose in frame);
    without an elevation a sighting is planar (its point at the sensor's height). Sigmas are kept."""
    out = []
    for o in observations:
        e = 0.0 if o.elevation is None else o.elevation
        p = T_frame_seen[:3, :3] @ (o.range * np.array([np.cos(e) * np.cos(o.bearing), np.cos(e) * np.sin(o.bearing),
                                                        np.sin(e)])) + T_frame_seen[:3, 3]
        if o.elevation is None:
            out.append(replace(o, range=float(np.hypot(p[0], p[1])), bearing=float(np.arctan2(p[1], p[0]))))
        else:
            r = float(np.linalg.norm(p))
            out.append(replace(o, range=r, bearing=float(np.arctan2(p[1], p[0])), elevation=float(np.arcsin(p[2] / r))))
    return out


def pose_from_sightings(observations: list[Observation], landmark_map: LandmarkMap | None,
                        config: FusedConfig) -> tuple[np.ndarray, np.ndarray] | None:
    """A level pose (T_map_base at the landmarks' mean height) and its (6, 6) covariance from the bearings of three
    or more sightings of known landmarks, or None when they do not fix it (too few, degenerate, or inconsistent)."""
    if landmark_map is None:
        return None
    rows = [(landmark_map.index(o.id), o.bearing) for o in observations if o.id is not None]
    rows = [(r, b) for r, b in rows if r is not None]
    if len({r for r, _ in rows}) < 3:
        return None
    m = landmark_map.positions[[r for r, _ in rows], :2]
    bearings = np.array([b for _, b in rows])
    try:
        x = triangulate_bearings(m, bearings)
    except FieldlocError:
        return None
    d = m - x[:2]
    q = np.sum(d**2, axis=1)
    residual = bearing_residuals(x, m, bearings)
    sigma = config.landmarks.bearing.sigma + config.landmarks.bearing.sigma_correlated
    if np.any(np.abs(residual) > 3 * sigma):
        return None
    J = np.stack([d[:, 1] / q, -d[:, 0] / q, -np.ones(len(q))], axis=1)  # d bearing / d (x, y, theta)
    cov_planar = np.linalg.inv(J.T @ J) * sigma**2
    covariance = np.diag([0.05**2, 0.05**2, 0.0, 0.0, 0.0, 1.0])  # roll, pitch, z loosely: a level robot
    order = [3, 4, 2]  # tangent rows of x, y (body = map at this yaw after rotation) and yaw
    R2 = np.array([[np.cos(x[2]), np.sin(x[2])], [-np.sin(x[2]), np.cos(x[2])]])  # map -> body
    P = np.zeros((3, 3))
    P[:2, :2] = R2 @ cov_planar[:2, :2] @ R2.T
    P[:2, 2] = R2 @ cov_planar[:2, 2]
    P[2, :2] = P[:2, 2]
    P[2, 2] = cov_planar[2, 2]
    covariance[np.ix_(order, order)] = P
    # horizontal sightings put the sensor at the landmarks' height
    z = float(np.mean(landmark_map.positions[[r for r, _ in rows], 2]))
    return pose_from_xyzrpy(x[0], x[1], z, 0.0, 0.0, x[2]), covariance


def make_tracker(field: LikelihoodField, config: FusedConfig, ground: GroundMap | None = None) -> Recovery:
    """The tracker the config asks for (fusion.enabled: a FusedLocalizer, with landmarks.map if set; else a
    Localizer) inside the recovery state machine, which relocalises it on `ground` when given (else it cannot)."""
    if config.fusion.enabled:
        landmark_map = load_landmark_map(config.landmarks.map) if config.landmarks.map else None
        tracker: Tracker = FusedLocalizer(field, config, landmark_map)
    else:
        tracker = Localizer(field, config)
    return Recovery(tracker, Relocalizer(field, ground, config) if ground is not None else None, config)
