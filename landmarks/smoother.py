"""The GTSAM smoother: odometry between-factors, scan-match priors and landmark sightings over Pose3 keys, in iSAM2
(an IncrementalFixedLagSmoother when fusion.lag > 0, which bounds the work per update).

One pose key per update (a scan, or a landmark epoch). Sightings are gated against the predicted pose and its
covariance before they enter the graph (a rejected one never touches the smoother's state); a labelled sighting
failing its gate is tested against every landmark (identity-robust association). Accepted ones are added with a
Huber-robust white noise plus error states that model why real sighting errors are not white:
- a Gauss-Markov bias per landmark (consecutive sightings of one landmark share most of their error);
- a common Gauss-Markov error shared by every landmark seen at one time (bearings of different landmarks seen
  together are correlated: the camera's heading against the body's);
- a common error of one instant only (white in time: the part of the shared error that the slow one leaves);
- a constant sensor offset (a camera's own range scale and bearing offset), learned online;
- the sensor's lever arm, its (x, y) in the base frame (landmarks.lever_sigma > 0), learned online;
- the sensor's own slope of its range error against the bearing (landmarks.range_slope_sigma > 0), learned online
  (a camera whose ranges are off asymmetrically across its image: left to the lever arm, it shifts the pose
  sideways);
- a landmark's position, where the map gives it a sigma of at least landmarks.map_sigma_min (a Point3 state with
  that prior: the map's error is shared by every sighting of that landmark, so sightings do not average it away).
Gating and association predict each sighting with the error states' latest estimates, moved on to now.
With landmarks.range_relative the range errors are fractions of the range (a scale error, as a range from apparent
size has), with a known dependence on the bearing taken out first. The sighting noise scale (range, bearing) is
estimated online from the innovations (normalised innovation squared), and the common error's scale from the
whiteness of consecutive innovations.
"""

import math
from collections import Counter

import gtsam
import numpy as np

from fieldloc.landmarks.config import FusedConfig
from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.se3 import inverse

from .error_states import ErrorStates, X
from .factors import sighting_factor
from .landmark_map import LandmarkMap
from .observations import Observation
from .sighting_noise import SightingNoise

LINKED_PHI = 1e-3  # a bias state is linked to the landmark's last one while their correlation is above this


def planar(T: np.ndarray, covariance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(x, y, yaw) of a near-level pose T and the (3, 3) covariance of its errors in the map frame, from the
    (6, 6) tangent covariance (rx, ry, rz, x, y, z) of T * Exp(xi)."""
    J = np.zeros((3, 6))
    J[:2, 3:] = T[:2, :3]
    J[2, 2] = 1.0
    return np.array([T[0, 3], T[1, 3], math.atan2(T[1, 0], T[0, 0])]), J @ covariance @ J.T


class Fusion(SightingNoise, ErrorStates):
    """iSAM2 over one robot's poses; reset() first, then per update: predict(), add_match() and observe() as
    available, update(). The sightings' noise model and gating (SightingNoise) and the error states (ErrorStates)
    work on this state."""

    def __init__(self, config: FusedConfig, landmark_map: LandmarkMap | None):
        self.config, self.map = config, landmark_map
        lm = config.landmarks
        self._relative = bool(lm.range_relative)
        self._sigma_c = np.array([lm.range.sigma_correlated, lm.bearing.sigma_correlated])
        self._tau = np.array([lm.range.tau, lm.bearing.tau])
        self._mean_bias = np.array([lm.range.bias, lm.bearing.bias])
        self._link_span = -math.log(LINKED_PHI) * float(np.max(self._tau))  # s, while a bias links to the last
        self._offset_sigma = np.asarray(lm.offset_sigma, dtype=np.float64) if lm.offset_state else None
        self._common_sigma = np.asarray(lm.common_sigma, dtype=np.float64)
        self._common_tau = np.maximum(np.asarray(lm.common_tau, dtype=np.float64), 1e-6)
        if not (lm.common_state and np.any(self._common_sigma > 0)):
            self._common_sigma = None
        self._fast_sigma = np.asarray(lm.common_fast_sigma, dtype=np.float64)
        if not (lm.common_state and np.any(self._fast_sigma > 0)):
            self._fast_sigma = None
        # the landmarks' position sigmas where they are states (at least landmarks.map_sigma_min), else 0 (exact)
        sigmas = landmark_map.sigmas if landmark_map is not None else np.zeros(0)
        self._map_sigma = np.where(sigmas >= lm.map_sigma_min, sigmas, 0.0)
        self.rejected: Counter = Counter()
        self.accepted = 0
        self.reassociated = 0
        self._isam = None

    # --- state ---------------------------------------------------------------------------------------------------

    def reset(self, T: np.ndarray, covariance: np.ndarray, stamp: float) -> None:
        """Start afresh at pose T with a (6, 6) covariance (GTSAM tangent order)."""
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.config.fusion.relinearize_threshold)
        params.relinearizeSkip = max(1, int(self.config.fusion.relinearize_skip))
        lag = self.config.fusion.lag
        # a fixed lag bounds the work per update: older poses (and superseded bias states) are marginalised out
        self._lagged = lag > 0
        self._isam = gtsam.IncrementalFixedLagSmoother(lag, params) if self._lagged else gtsam.ISAM2(params)
        self._k, self._stamp = 0, stamp
        self.T, self.covariance = np.asarray(T, dtype=np.float64).copy(), np.asarray(covariance, dtype=np.float64)
        self._graph, self._values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        self._times: dict[int, float] = {}
        self._graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(self.T), gtsam.noiseModel.Gaussian.Covariance(
            self.covariance)))
        self._values.insert(X(0), gtsam.Pose3(self.T))
        self._times[X(0)] = self._time(stamp)
        self._bias: dict[int, tuple[int, float]] = {}  # landmark row -> (its last bias key, stamp)
        self._nbias = 0
        self._offset = None  # the sensor's offset state (range, bearing), made at the first sighting
        self._lever = None  # the sensor's (x, y) in the base frame, a state made at the first planar sighting
        self.lever = np.zeros(2)  # its latest estimate
        self._slope = None  # the sensor's range-error slope against the bearing, a state made at the first sighting
        self.slope = 0.0  # its latest estimate
        # landmark row -> its position state (maps with a position sigma) and that state's latest estimate
        self._landmark: dict[int, tuple[int, float]] = {}  # (key, stamp of its last sighting), like self._bias
        self._nlandmark = 0
        self._landmark_est: dict[int, np.ndarray] = {}
        # latest estimates of the error states, for predicting sightings: landmark row -> (value, stamp), the
        # common one (value, stamp) and the offset
        self._bias_est: dict[int, tuple[np.ndarray, float]] = {}
        self._common_est = None
        self._offset_est = np.zeros(2)
        # online noise scale (range, bearing): a variance factor on the configured sighting noise, learned from
        # the innovations of the sightings within 4 gates (weight 1 / adapt_count each, starting at 1)
        self.noise_scale = np.ones(2)
        self.motion_scale = 1.0  # likewise a variance factor on the odometry increments' covariance
        self.common_scale = np.ones(2)  # likewise for the common part, from the innovations' whiteness
        self._common = None  # (key, stamp) of the latest common-error state
        self._ncommon = 0
        self._fast = None  # (key, stamp) of the latest instant's fast common error
        self._last_innovation = None

    @staticmethod
    def _time(stamp: float) -> float:
        return float(stamp) if math.isfinite(stamp) else 0.0

    def _require(self) -> None:
        if self._isam is None:
            raise FieldlocError(Code.NO_INITIAL_POSE, "the smoother has no initial pose yet")

    def predict(self, T_increment: np.ndarray, covariance: np.ndarray, stamp: float) -> None:
        """A new pose key, T_increment (the motion since the last key, in its frame) with its (6, 6) covariance."""
        self._require()
        if not stamp >= self._stamp:
            raise FieldlocError(Code.OUT_OF_ORDER, f"stamp {stamp} is before the last update's {self._stamp}")
        covariance = np.asarray(covariance, dtype=np.float64) * self.motion_scale
        self._graph.add(gtsam.BetweenFactorPose3(X(self._k), X(self._k + 1), gtsam.Pose3(T_increment),
                                                 gtsam.noiseModel.Gaussian.Covariance(covariance)))
        self._k += 1
        self._stamp = stamp
        Ad = gtsam.Pose3(inverse(T_increment)).AdjointMap()
        self.T = self.T @ T_increment
        self.covariance = Ad @ self.covariance @ Ad.T + covariance
        self._values.insert(X(self._k), gtsam.Pose3(self.T))
        self._times[X(self._k)] = self._time(stamp)

    def add_match(self, T_map_base: np.ndarray, covariance: np.ndarray) -> None:
        """A scan match of the current key: a prior with the matcher's (inflated) covariance."""
        self._require()
        self._graph.add(gtsam.PriorFactorPose3(X(self._k), gtsam.Pose3(T_map_base),
                                               gtsam.noiseModel.Gaussian.Covariance(covariance)))

    def observe(self, observations: list[Observation]) -> None:
        """Gate and associate sightings taken at the current key's pose; accepted ones become factors."""
        self._require()
        if self.map is None:
            self.rejected["no_landmark_map"] += len(observations)
            return
        huber = gtsam.noiseModel.mEstimator.Huber.Create(self.config.landmarks.huber_k)
        seen = []
        for obs in observations:
            z, sigmas, sigma_c = self._z(obs), self._white_sigmas(obs), self._correlated_sigmas(obs)
            found = self._associate(obs, z, sigmas, sigma_c)
            if found is None:
                continue
            row, nu, S, P, J, G = found
            seen.append((row, nu, S, J, G))
            noise = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Diagonal.Sigmas(sigmas))
            self._graph.add(sighting_factor(noise, X(self._k), self._bias_key(row, sigma_c), self.map.positions[row],
                                            z, self._relative, self._offset_key(), self._common_key(),
                                            self._lever_key(len(z) == 2), self._fast_key(), self._slope_key(),
                                            self._landmark_key(row)))
            self.accepted += 1
        self._adapt_common(seen)

    def update(self) -> tuple[np.ndarray, np.ndarray]:
        """Run iSAM2 on what was added since the last update; returns the current pose and its 6x6 marginal."""
        self._require()
        if self._lagged:
            now = self._time(self._stamp)
            # a landmark's latest bias state stays in the window while a new sighting would still link to it, and its
            # position state as long (it bounds the window's states: a landmark seen again later starts afresh)
            for states, estimates in ((self._bias, self._bias_est), (self._landmark, self._landmark_est)):
                for row, (key, stamp) in list(states.items()):
                    if self._stamp - stamp < self._link_span:
                        self._times[key] = now
                    else:
                        del states[row]
                        estimates.pop(row, None)
            if self._offset is not None:
                self._times[self._offset] = now
            if self._common is not None:
                self._times[self._common[0]] = now
            if self._lever is not None:
                self._times[self._lever] = now
            if self._slope is not None:
                self._times[self._slope] = now
            stamps = gtsam.FixedLagSmootherKeyTimestampMap()
            for key, t in self._times.items():
                stamps.insert((key, t))
            self._isam.update(self._graph, self._values, stamps)
        else:
            self._isam.update(self._graph, self._values)
        self._graph, self._values, self._times = gtsam.NonlinearFactorGraph(), gtsam.Values(), {}
        self.T = self._isam.calculateEstimatePose3(X(self._k)).matrix()
        if self._lever is not None:
            self.lever = np.asarray(self._isam.calculateEstimateVector(self._lever))
        if self._slope is not None:
            self.slope = float(self._isam.calculateEstimateVector(self._slope)[0])
        # the states sighted at this update (their latest sighting carries its stamp) give their new estimates
        for row, (key, stamp) in self._landmark.items():
            if stamp == self._stamp:
                self._landmark_est[row] = np.asarray(self._isam.calculateEstimatePoint3(key))
        for row, (key, stamp) in self._bias.items():
            if stamp == self._stamp:
                self._bias_est[row] = (np.asarray(self._isam.calculateEstimateVector(key)), stamp)
        if self._common is not None:
            self._common_est = (np.asarray(self._isam.calculateEstimateVector(self._common[0])), self._common[1])
        if self._offset is not None:
            self._offset_est = np.asarray(self._isam.calculateEstimateVector(self._offset))
        self.covariance = self._isam.marginalCovariance(X(self._k))
        return self.T, self.covariance
