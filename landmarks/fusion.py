"""The GTSAM smoother: odometry between-factors, scan-match priors and landmark sightings over Pose3 keys, in iSAM2.

One pose key per update (a scan, or a landmark epoch). Sightings are gated against the predicted pose and its
covariance before they enter the graph (a rejected one never touches the smoother's state), then added with a
Huber-robust noise and, when the config gives the sighting errors a correlated part, a Gauss-Markov bias state
per landmark: consecutive sightings of one landmark share most of their error, which white noise would count as
independent information and so make the covariance overconfident.
"""

import math
from collections import Counter

import gtsam
import numpy as np

from fieldloc.matching.config import Config
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.se3 import inverse

from .detection import mahalanobis_associate, mahalanobis_distances
from .factors import bias_link_factor, sighting_error, sighting_factor
from .landmark_map import LandmarkMap
from .observations import Observation

X = gtsam.symbol_shorthand.X
B = gtsam.symbol_shorthand.B


def planar(T: np.ndarray, covariance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(x, y, yaw) of a near-level pose T and the (3, 3) covariance of its errors in the map frame, from the
    (6, 6) tangent covariance (rx, ry, rz, x, y, z) of T * Exp(xi)."""
    J = np.zeros((3, 6))
    J[:2, 3:] = T[:2, :3]
    J[2, 2] = 1.0
    return np.array([T[0, 3], T[1, 3], math.atan2(T[1, 0], T[0, 0])]), J @ covariance @ J.T


class Fusion:
    """iSAM2 over one robot's poses; reset() first, then per update: predict(), add_match() and observe() as
    available, update()."""

    def __init__(self, config: Config, landmark_map: LandmarkMap | None):
        self.config, self.map = config, landmark_map
        lm = config.landmarks
        self._sigma_c = np.array([lm.range.sigma_correlated, lm.bearing.sigma_correlated])
        self._tau = np.array([lm.range.tau, lm.bearing.tau])
        self._mean_bias = np.array([lm.range.bias, lm.bearing.bias])
        self.rejected: Counter = Counter()
        self.accepted = 0
        self.reassociated = 0
        self._isam: gtsam.ISAM2 | None = None

    # --- state ---------------------------------------------------------------------------------------------------

    def reset(self, T: np.ndarray, covariance: np.ndarray, stamp: float) -> None:
        """Start afresh at pose T with a (6, 6) covariance (GTSAM tangent order)."""
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.config.fusion.relinearize_threshold)
        self._isam = gtsam.ISAM2(params)
        self._k, self._stamp = 0, stamp
        self.T, self.covariance = np.asarray(T, dtype=np.float64).copy(), np.asarray(covariance, dtype=np.float64)
        self._graph, self._values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        self._graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(self.T), gtsam.noiseModel.Gaussian.Covariance(
            self.covariance)))
        self._values.insert(X(0), gtsam.Pose3(self.T))
        self._bias: dict[int, tuple[int, float]] = {}  # landmark row -> (its last bias key, stamp)
        self._nbias = 0

    def _require(self) -> None:
        if self._isam is None:
            raise FieldlocError("NO_INITIAL_POSE", "the smoother has no initial pose yet")

    def predict(self, T_increment: np.ndarray, covariance: np.ndarray, stamp: float) -> None:
        """A new pose key, T_increment (the motion since the last key, in its frame) with its (6, 6) covariance."""
        self._require()
        if not stamp >= self._stamp:
            raise FieldlocError("OUT_OF_ORDER", f"stamp {stamp} is before the last update's {self._stamp}")
        self._graph.add(gtsam.BetweenFactorPose3(X(self._k), X(self._k + 1), gtsam.Pose3(T_increment),
                                                 gtsam.noiseModel.Gaussian.Covariance(covariance)))
        self._k += 1
        self._stamp = stamp
        Ad = gtsam.Pose3(inverse(T_increment)).AdjointMap()
        self.T = self.T @ T_increment
        self.covariance = Ad @ self.covariance @ Ad.T + covariance
        self._values.insert(X(self._k), gtsam.Pose3(self.T))

    def add_match(self, T_map_base: np.ndarray, covariance: np.ndarray) -> None:
        """A scan match of the current key: a prior with the matcher's (inflated) covariance."""
        self._require()
        self._graph.add(gtsam.PriorFactorPose3(X(self._k), gtsam.Pose3(T_map_base),
                                               gtsam.noiseModel.Gaussian.Covariance(covariance)))

    # --- sightings -----------------------------------------------------------------------------------------------

    def _white_sigmas(self, obs: Observation) -> np.ndarray:
        lm = self.config.landmarks
        sigmas = [obs.sigma_range or lm.range.sigma + lm.range_sigma_per_m * obs.range,
                  obs.sigma_bearing or lm.bearing.sigma]
        if obs.elevation is not None:
            sigmas.append(obs.sigma_elevation or lm.elevation.sigma)
        return np.array(sigmas)

    def _z(self, obs: Observation) -> np.ndarray:
        z = [obs.range - self._mean_bias[0], obs.bearing - self._mean_bias[1]]
        if obs.elevation is not None:
            z.append(obs.elevation - self.config.landmarks.elevation.bias)
        return np.array(z)

    def _innovations(self, z: np.ndarray, sigmas: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predicted observations (K, D) of landmarks `rows` from the current prediction and their innovation
        covariances (K, D, D): pose uncertainty, white and correlated sighting noise."""
        zero = np.zeros(2)
        predicted, S = [], []
        R = np.diag(sigmas**2)
        R[:2, :2] += np.diag(self._sigma_c**2)
        for row in rows:
            residual, J, _ = sighting_error(self.T, zero, self.map.positions[row], z)
            predicted.append(residual + z)
            S.append(J @ self.covariance @ J.T + R)
        return np.array(predicted), np.array(S)

    def _associate(self, obs: Observation, z: np.ndarray, sigmas: np.ndarray) -> int | None:
        """The landmark row of an accepted sighting, or None (the reason counted in self.rejected)."""
        lm = self.config.landmarks
        everyone = np.arange(len(self.map))
        if obs.id is not None:
            row = self.map.index(obs.id)
            if row is None:
                self.rejected["unknown_id"] += 1
                return None
            predicted, S = self._innovations(z, sigmas, np.array([row]))
            d2, _ = mahalanobis_distances(z[None], predicted, S, tuple(range(1, len(z))))
            if d2[0, 0] <= lm.gate_chi2:
                return row
            if not lm.reassociate:
                self.rejected["gate"] += 1
                return None
        predicted, S = self._innovations(z, sigmas, everyone)
        found = mahalanobis_associate(z, predicted, S, lm.gate_chi2, lm.ambiguity_ratio, tuple(range(1, len(z))))
        if found.status != "matched":
            self.rejected[found.status] += 1
            return None
        if obs.id is not None:
            self.reassociated += 1
        return int(found.index)

    def _bias_key(self, row: int) -> int | None:
        """A new bias state for a sighting of landmark `row`, linked to its last one (None: white errors only)."""
        if not np.any(self._sigma_c > 0):
            return None
        last = self._bias.get(row)
        if last is not None and last[1] == self._stamp:
            return last[0]  # seen twice at one instant: one error state
        key = B(self._nbias)
        self._nbias += 1
        sigma_c = np.maximum(self._sigma_c, 1e-6)
        phi = np.exp(-(self._stamp - last[1]) / self._tau) if last is not None else np.zeros(2)
        if last is not None and np.any(phi > 1e-3):
            self._graph.add(bias_link_factor(last[0], key, phi, sigma_c))
        else:
            self._graph.add(gtsam.PriorFactorVector(key, np.zeros(2), gtsam.noiseModel.Diagonal.Sigmas(sigma_c)))
        self._values.insert(key, np.zeros(2))
        self._bias[row] = (key, self._stamp)
        return key

    def observe(self, observations: list[Observation]) -> None:
        """Gate and associate sightings taken at the current key's pose; accepted ones become factors."""
        self._require()
        if self.map is None:
            self.rejected["no_landmark_map"] += len(observations)
            return
        huber = gtsam.noiseModel.mEstimator.Huber.Create(self.config.landmarks.huber_k)
        for obs in observations:
            z, sigmas = self._z(obs), self._white_sigmas(obs)
            row = self._associate(obs, z, sigmas)
            if row is None:
                continue
            noise = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Diagonal.Sigmas(sigmas))
            self._graph.add(sighting_factor(noise, X(self._k), self._bias_key(row), self.map.positions[row], z))
            self.accepted += 1

    def update(self) -> tuple[np.ndarray, np.ndarray]:
        """Run iSAM2 on what was added since the last update; returns the current pose and its 6x6 marginal."""
        self._require()
        self._isam.update(self._graph, self._values)
        self._graph, self._values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        self.T = self._isam.calculateEstimatePose3(X(self._k)).matrix()
        self.covariance = self._isam.marginalCovariance(X(self._k))
        return self.T, self.covariance
