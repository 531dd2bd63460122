"""The Localizer: one step per scan, preprocess -> KISS-ICP seed -> scan match -> estimate."""

import time
from dataclasses import dataclass

import numpy as np

from .codes import Code
from .config import LocalizerConfig, MatchingConfig
from .errors import FieldlocError
from .field import LikelihoodField
from .matcher import MatchResult, ScanMatcher, match_failure
from .odometry import KissOdometry
from .preprocess import clean_and_crop, query_points
from .se3 import inverse, pose_error, pose_from_xyzrpy, se3_exp, se3_log
from .sensor import endpoint_log_likelihoods
from .states import State
from .tracker import Tracker


@dataclass
class Estimate:
    """The result of one step: T_map_lidar and its (6, 6) covariance (GTSAM tangent order), the match that produced
    it, the tracking state, the scan's stamp and timings (ms)."""

    T_map_lidar: np.ndarray
    covariance: np.ndarray
    match: MatchResult
    state: State
    step_ms: float
    prep_ms: float
    match_ms: float
    dropped_nonfinite: int
    stamp: float | None = None
    T_odom_lidar: np.ndarray | None = None  # KISS-ICP's pose of this scan, for fusing its increments


class Localizer(Tracker):
    """Tracks T_map_lidar over a scan stream: prediction from KISS-ICP odometry, correction by the matcher."""

    def __init__(self, field: LikelihoodField, config: MatchingConfig):
        self.config = config
        self.matcher = ScanMatcher(field, config.matcher, config.model)
        self.state = State.WAITING_FOR_POSE
        self._T_map_lidar: np.ndarray | None = None
        self._T_odom_lidar: np.ndarray | None = None
        self._odometry: KissOdometry | None = None
        self.odometry_restarts = 0
        self.searches = 0  # steps whose match came from the wider search

    def reset(self, T_map_lidar: np.ndarray, covariance: np.ndarray | None = None) -> None:
        """(Re)start tracking: the next scan is matched from T_map_lidar, with a fresh odometry. The matcher needs
        no prior, so `covariance` (6, 6) is accepted for the fused tracker's sake and unused here."""
        self._T_map_lidar = np.asarray(T_map_lidar, dtype=np.float64).copy()
        self._T_odom_lidar = None
        self._odometry = KissOdometry(self.config.odometry)
        self._previous: tuple[np.ndarray | None, float | None] = (None, None)
        self._stamp: float | None = None
        self.state = State.TRACKING

    def _track_velocity(self) -> np.ndarray | None:
        """The track's velocity over its last two stamped scans, an se3 tangent per second in the last scan's lidar
        frame (None without two)."""
        T_prev, t_prev = self._previous
        if T_prev is None or t_prev is None or self._stamp is None or not self._stamp > t_prev:
            return None
        return se3_log(inverse(T_prev) @ self._T_map_lidar) / (self._stamp - t_prev)

    def _constant_velocity(self, stamp: float | None) -> np.ndarray | None:
        """The pose at `stamp` if the track kept the velocity of its last two scans (None without two stamped)."""
        velocity = self._track_velocity()
        if velocity is None or stamp is None:
            return None
        return self._T_map_lidar @ se3_exp(velocity * (stamp - self._stamp))

    def _odometry_velocity(self, stamp: float | None) -> np.ndarray | None:
        """The velocity (se3 tangent per second) KISS-ICP is to predict and deskew this scan with, where its own
        (the last increment, as if scans came at equal gaps) is wrong, or None. It is the track's when KISS-ICP
        restarted (it knows no velocity yet and would predict standing still) and with
        `odometry.predict_from_track` (its ICP bounded, its own increment falls short of the motion); else, with
        `odometry.stamp_scaled`, its own last increment over that gap between stamps (after a dropped scan the
        next gap is twice the last)."""
        velocity = self._track_velocity()
        if velocity is None or stamp is None:
            return None
        if self._odometry.scans < 2 or self.config.odometry.predict_from_track:
            return velocity
        if not self.config.odometry.stamp_scaled:
            return None
        return se3_log(self._odometry.last_increment) / (self._stamp - self._previous[1])

    def _search(self, query: np.ndarray, counts: np.ndarray, centres: list[np.ndarray]) -> MatchResult:
        """A wider search around the predictions when the match fits poorly (both predictions off, e.g. in a turn
        after a dropped scan): the yaw and x/y offsets of the config's grid around each centre, ranked together by
        the endpoint model on the coarsest level, the `search_refine` best matched coarse to fine; returns the
        likeliest match."""
        c = self.config.localizer
        yaws = np.arange(-c.search_yaw_deg, c.search_yaw_deg + 1e-9, c.search_yaw_step_deg)
        yaws = np.radians(np.unique(np.round((yaws + 180.0) % 360.0 - 180.0, 9)))  # -180 and 180 are one
        steps = c.search_shift_m * np.arange(-c.search_shift_steps, c.search_shift_steps + 1)
        shifts = [(dx, dy) for dx in steps for dy in steps]
        candidates = np.array([T @ pose_from_xyzrpy(dx, dy, 0.0, 0.0, 0.0, yaw) for T in centres for yaw in yaws
                               for dx, dy in shifts])
        coarsest = self.matcher.field.levels[0]
        scores = endpoint_log_likelihoods(query[::self.matcher.stride(coarsest)], candidates, coarsest,
                                          self.config.model)
        matches = [self.matcher.match(query, candidates[k], counts) for k in np.argsort(-scores)[:c.search_refine]]
        return max(matches, key=lambda m: m.score)

    def _restart_odometry(self, points: np.ndarray, times: np.ndarray | None) -> np.ndarray:
        """A fresh KISS-ICP from this scan (its prediction was dropped for another); returns its T_odom_lidar."""
        self._odometry = KissOdometry(self.config.odometry)
        return self._odometry.register(points, times)

    def correct(self, T_map_lidar: np.ndarray) -> None:
        """Replace the last estimate (e.g. by a fused one) without restarting the odometry: the next scan is
        predicted from it."""
        self._T_map_lidar = np.asarray(T_map_lidar, dtype=np.float64).copy()

    def step(self, points_lidar: np.ndarray, name: str = "scan", stamp: float | None = None,
             times: np.ndarray | None = None) -> Estimate:
        """Localise one raw scan (N, 3, lidar frame; optional per-point times (N,) s for deskewing); the first after
        reset() starts from the reset pose."""
        if self._T_map_lidar is None:
            raise FieldlocError(Code.NO_INITIAL_POSE, f"{name}: no initial pose yet; call reset() first")
        t0 = time.perf_counter()
        pre = self.config.preprocess
        cleaned = clean_and_crop(points_lidar, pre.min_range, pre.max_range, name)
        if len(cleaned.points) > pre.max_points:
            raise FieldlocError(Code.SCAN_TOO_LARGE, f"{name}: {len(cleaned.points)} points, limit {pre.max_points}")
        mc = self.config.matcher
        query, counts = query_points(cleaned.points, mc)
        t1 = time.perf_counter()
        if times is not None:
            times = np.asarray(times, dtype=np.float64)
            if times.shape != (len(points_lidar),):
                raise FieldlocError(Code.SCAN_TIMES, f"{name}: {times.shape[0] if times.ndim else 0} times for "
                                                  f"{len(points_lidar)} points")
            times = times[cleaned.keep]
        velocity = self._odometry_velocity(stamp)
        T_odom_lidar = self._odometry.register(cleaned.points, times, velocity,
                                               None if velocity is None else stamp - self._stamp)
        if self._T_odom_lidar is None:
            T_pred = self._T_map_lidar
        else:
            # T_map_lidar(k-1) * inv(T_odom_lidar(k-1)) * T_odom_lidar(k)
            T_pred = self._T_map_lidar @ inverse(self._T_odom_lidar) @ T_odom_lidar
        t2 = time.perf_counter()
        match = self.matcher.match(query, T_pred, counts)
        T_cv = self._constant_velocity(stamp)
        centres = [T_pred]
        if T_cv is not None and _apart(T_pred, T_cv, self.config.localizer):
            centres.append(T_cv)
            # KISS-ICP and the track's own motion disagree (a slipped odometry, e.g. after a dropped scan): match
            # from both, keep the likelier, and restart the odometry from this scan when it lost
            alternative = self.matcher.match(query, T_cv, counts)
            if alternative.score > match.score:
                match = alternative
                self.odometry_restarts += 1
                T_odom_lidar = self._restart_odometry(cleaned.points, times)
        if match.inlier_fraction < self.config.localizer.search_below:
            searched = self._search(query, counts, centres)
            if searched.score > match.score:
                match = searched
                self.searches += 1
                T_odom_lidar = self._restart_odometry(cleaned.points, times)
        t3 = time.perf_counter()
        self._previous = (self._T_map_lidar if self._T_odom_lidar is not None else None, self._stamp)
        self._stamp = stamp
        self._T_map_lidar, self._T_odom_lidar = match.T_map_lidar, T_odom_lidar
        self.state = State.TRACKING if match_failure(match, self.config.recovery) is None else State.LOST
        return Estimate(match.T_map_lidar, match.covariance, match, self.state, (t3 - t0) * 1e3, (t1 - t0) * 1e3,
                        (t3 - t2) * 1e3, cleaned.dropped_nonfinite, stamp, T_odom_lidar)


def _apart(T_a: np.ndarray, T_b: np.ndarray, config: LocalizerConfig) -> bool:
    """Whether two predictions differ by more than the configured translation (m) or rotation (deg)."""
    meters, degrees = pose_error(T_a, T_b)
    return meters > config.seed_disagreement_m or degrees > config.seed_disagreement_deg

