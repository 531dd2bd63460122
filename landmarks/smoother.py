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

from fieldloc.matching.config import Config
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.se3 import inverse

from .detection import mahalanobis_associate
from .factors import bias_link_factor, sighting_error, sighting_factor
from .landmark_map import LandmarkMap
from .observations import Observation

X = gtsam.symbol_shorthand.X
B = gtsam.symbol_shorthand.B
O = gtsam.symbol_shorthand.O
C = gtsam.symbol_shorthand.C
L = gtsam.symbol_shorthand.L
F = gtsam.symbol_shorthand.F
S = gtsam.symbol_shorthand.S
M = gtsam.symbol_shorthand.M
LINKED_PHI = 1e-3  # a bias state is linked to the landmark's last one while their correlation is above this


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
            raise FieldlocError("NO_INITIAL_POSE", "the smoother has no initial pose yet")

    def predict(self, T_increment: np.ndarray, covariance: np.ndarray, stamp: float) -> None:
        """A new pose key, T_increment (the motion since the last key, in its frame) with its (6, 6) covariance."""
        self._require()
        if not stamp >= self._stamp:
            raise FieldlocError("OUT_OF_ORDER", f"stamp {stamp} is before the last update's {self._stamp}")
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

    # --- sightings -----------------------------------------------------------------------------------------------

    def _white_sigmas(self, obs: Observation) -> np.ndarray:
        lm = self.config.landmarks
        if self._relative:  # sigmas are fractions of the range
            sigma_range = lm.range.sigma * obs.range
        else:
            sigma_range = lm.range.sigma + lm.range_sigma_per_m * obs.range
        sigmas = [obs.sigma_range or math.sqrt(self.noise_scale[0]) * sigma_range,
                  obs.sigma_bearing or math.sqrt(self.noise_scale[1]) * lm.bearing.sigma]
        if obs.elevation is not None:
            sigmas.append(obs.sigma_elevation or lm.elevation.sigma)
        return np.array(sigmas)

    def _correlated_sigmas(self, obs: Observation) -> np.ndarray:
        """Stationary sigmas of the correlated part (range, bearing), in the units of the bias state."""
        return self._sigma_c * np.sqrt(self.noise_scale)

    def _common_sigmas(self) -> np.ndarray:
        """Stationary sigmas of the common part (range, bearing), zero when off."""
        if self._common_sigma is None:
            return np.zeros(2)
        return self._common_sigma * np.sqrt(self.common_scale)

    def _z(self, obs: Observation) -> np.ndarray:
        if self._relative:
            c1, c2 = self.config.landmarks.range_by_bearing
            b = obs.bearing
            z = [obs.range / (1.0 + self._mean_bias[0] + c1 * b + c2 * b * b), obs.bearing - self._mean_bias[1]]
        else:
            z = [obs.range - self._mean_bias[0], obs.bearing - self._mean_bias[1]]
        if obs.elevation is not None:
            z.append(obs.elevation - self.config.landmarks.elevation.bias)
        return np.array(z)

    def _innovations(self, z: np.ndarray, sigmas: np.ndarray, rows: np.ndarray, sigma_c: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Predicted observations (K, D) of landmarks `rows` from the current prediction (pose and error states,
        the Gauss-Markov ones moved on to now), their innovation covariances (K, D, D) (pose uncertainty, white
        noise and what the error states' prediction leaves uncertain) and the pose parts (K, D, D)."""
        predicted, S, P, Js, G = [], [], [], [], []
        R = np.diag(sigmas**2)
        lever = self.lever if len(z) == 2 else None
        # the bearing parts of the shared states (offset, common error) are left at zero here: predicted with them,
        # a heading error they have absorbed would pass every gate; the range offset (a scale) is kept
        shared, common = np.array([self._offset_est[0] + self.slope * z[1], 0.0]), self._common_sigmas()
        if self._fast_sigma is not None:  # the instant's own common part: never predicted
            common = np.sqrt(common**2 + self._fast_sigma**2)
        spread = np.sqrt(sigma_c**2 + common**2)  # the error states' stationary sigmas
        gate = []
        for row in rows:
            bias, own = shared, sigma_c
            last = self._bias_est.get(int(row))
            if last is not None:
                phi = np.exp(-(self._stamp - last[1]) / self._tau)
                bias, own = shared + phi * last[0], sigma_c * np.sqrt(1.0 - phi**2)
            position = self._landmark_est.get(int(row), self.map.positions[row])
            residual, J, J_bias = sighting_error(self.T, bias, position, z, self._relative, lever)[:3]
            predicted.append(residual + z)
            JP = J @ self.covariance @ J.T
            if self._map_sigma[row] > 0:  # the map's own uncertainty (its prior: isotropic, as the map gives it)
                R_row = R + self._map_sigma[row] ** 2 * J[:, 3:] @ J[:, 3:].T
            else:
                R_row = R
            Jc, Jg = J_bias * own, J_bias * common
            P.append(JP)
            Js.append(J)
            G.append(Jg @ Jg.T)
            S.append(JP + R_row + Jc @ Jc.T + G[-1])
            Js_ = J_bias * spread
            gate.append(JP + R_row + Js_ @ Js_.T)
        self._last_J, self._last_G = Js, G
        # the gate takes the error states' stationary spread: a state gone wrong must not lock out the sightings
        # that would correct it
        self._last_gate = np.array(gate)
        return np.array(predicted), np.array(S), np.array(P)

    def _adapt(self, nu: np.ndarray, S: np.ndarray, P: np.ndarray, G: np.ndarray) -> None:
        """Move the noise scale towards what this sighting's innovation says (range, bearing): by its normalised
        squared innovation (clipped: heavy tails) less 1, over adapt_count (the natural gradient of the scale's
        likelihood, so a sighting whose innovation is mostly pose uncertainty moves it little)."""
        n = self.config.landmarks.adapt_count
        if not n > 0:
            return
        motion = self.config.fusion.adapt_motion
        for c in range(2):
            if not S[c, c] > 0:
                continue
            nis = min(nu[c] ** 2 / S[c, c], 9.0)
            # the blame is shared by the innovation's parts: the pose's (the motion noise's doing) and the sighting's
            share = float(np.clip(P[c, c] / S[c, c], 0.0, 1.0)) if motion else 0.0
            self.noise_scale[c] = float(np.clip(self.noise_scale[c] * (1.0 + (1.0 - share) * (nis - 1.0) / n),
                                                1.0, 25.0))
            if motion:
                self.motion_scale = float(np.clip(self.motion_scale * (1.0 + share * (nis - 1.0) / n), 0.25, 25.0))

    def _associate(self, obs: Observation, z: np.ndarray, sigmas: np.ndarray, sigma_c: np.ndarray):
        """(landmark row, innovation, its covariance, its pose part) of an accepted sighting, or None (the reason
        counted in self.rejected)."""
        lm = self.config.landmarks
        angles = tuple(range(1, len(z)))
        if obs.id is not None:
            row = self.map.index(obs.id)
            if row is None:
                self.rejected["unknown_id"] += 1
                return None
            predicted, S, P = self._innovations(z, sigmas, np.array([row]), sigma_c)
            nu = self._nu(z, predicted[0])
            d2 = float(nu @ np.linalg.solve(self._last_gate[0], nu))  # its squared Mahalanobis distance
            if d2 <= 4.0 * lm.gate_chi2:  # learn the noise scale beyond the gate too (no truncation bias)
                self._adapt(nu, S[0], P[0], self._last_G[0])
            if d2 <= lm.gate_chi2:
                return row, nu, S[0], P[0], self._last_J[0], self._last_G[0]
            # only a gross misfit is taken for a wrong label; a moderate one is more likely the pose's own error,
            # which a reassociation would turn into a wrong match
            if not (lm.reassociate and d2 > lm.reassociate_chi2):
                self.rejected["gate"] += 1
                return None
        predicted, S, P = self._innovations(z, sigmas, np.arange(len(self.map)), sigma_c)
        found = mahalanobis_associate(z, predicted, self._last_gate, lm.gate_chi2, lm.ambiguity_ratio, angles)
        if found.status != "matched":
            self.rejected[found.status] += 1
            return None
        if obs.id is not None:
            self.reassociated += 1
        k = int(found.index)
        nu = self._nu(z, predicted[k])
        if obs.id is None:
            self._adapt(nu, S[k], P[k], self._last_G[k])
        return k, nu, S[k], P[k], self._last_J[k], self._last_G[k]

    @staticmethod
    def _nu(z: np.ndarray, predicted: np.ndarray) -> np.ndarray:
        nu = z - predicted
        nu[1:] = (nu[1:] + np.pi) % (2 * np.pi) - np.pi
        return nu

    def _bias_key(self, row: int, sigma_c: np.ndarray) -> int | None:
        """A new bias state for a sighting of landmark `row`, linked to its last one (None: white errors only)."""
        if not np.any(self._sigma_c > 0):
            return None
        last = self._bias.get(row)
        if last is not None and last[1] == self._stamp:
            return last[0]  # seen twice at one instant: one error state
        key = B(self._nbias)
        self._nbias += 1
        sigma_c = np.maximum(sigma_c, 1e-6)
        if last is not None and self._stamp - last[1] < self._link_span:
            self._gauss_markov_state(key, sigma_c, last[0], np.exp(-(self._stamp - last[1]) / self._tau))
        else:
            self._gauss_markov_state(key, sigma_c)
        self._bias[row] = (key, self._stamp)
        return key

    def _zero_mean_state(self, key: int, sigmas: np.ndarray) -> int:
        """A new vector state `key` with a zero-mean prior of these sigmas, starting at zero."""
        self._graph.add(gtsam.PriorFactorVector(key, np.zeros(len(sigmas)), gtsam.noiseModel.Diagonal.Sigmas(sigmas)))
        self._values.insert(key, np.zeros(len(sigmas)))
        return key

    def _gauss_markov_state(self, key: int, sigmas: np.ndarray, previous: int | None = None,
                            phi: np.ndarray | None = None) -> int:
        """A new Gauss-Markov state `key` of stationary sigmas: linked by phi to the state `previous`, or from its
        stationary prior when there is none."""
        if previous is None:
            return self._zero_mean_state(key, sigmas)
        self._graph.add(bias_link_factor(previous, key, phi, sigmas))
        self._values.insert(key, np.zeros(len(sigmas)))
        return key

    def _offset_key(self) -> int | None:
        """The sensor's offset state (a random constant shared by every landmark), or None when off."""
        if self._offset_sigma is None:
            return None
        if self._offset is None:
            self._offset = self._zero_mean_state(O(0), np.maximum(self._offset_sigma, 1e-6))
        return self._offset

    def _adapt_common(self, seen: list) -> None:
        """Move the common scale by the whiteness of the innovations: with every correlated error modelled, the
        normalised innovations of consecutive instants are uncorrelated; a positive correlation says the common
        error is larger than modelled (the state has followed it as if it were motion), a negative one smaller."""
        n = self.config.landmarks.adapt_count
        if not seen or not n > 0 or self._common_sigma is None:
            return
        u = np.mean([nu[:2] / np.sqrt(np.diag(S)[:2]) for _, nu, S, _, _ in seen], axis=0) * math.sqrt(len(seen))
        last = self._last_innovation
        self._last_innovation = (u, self._stamp)
        if last is None or not self._stamp - last[1] < 1.0:
            return
        step = np.where(self._common_sigma > 0, np.clip(u * last[0], -4.0, 4.0), 0.0)
        self.common_scale = np.clip(self.common_scale * (1.0 + step / n), 0.1, 100.0)

    def _common_key(self) -> int | None:
        """The common-error state of this instant (Gauss-Markov, linked to the last one), or None when off."""
        if self._common_sigma is None:
            return None
        if self._common is not None and self._common[1] == self._stamp:
            return self._common[0]
        key = C(self._ncommon)
        self._ncommon += 1
        sigma = np.maximum(self._common_sigmas(), 1e-6)
        if self._common is not None:
            self._gauss_markov_state(key, sigma, self._common[0],
                                     np.exp(-(self._stamp - self._common[1]) / self._common_tau))
        else:
            self._gauss_markov_state(key, sigma)
        self._common = (key, self._stamp)
        return key

    def _fast_key(self) -> int | None:
        """The fast common error of this instant (shared by its landmarks, white in time), or None when off."""
        if self._fast_sigma is None:
            return None
        if self._fast is not None and self._fast[1] == self._stamp:
            return self._fast[0]
        key = self._zero_mean_state(F(self._k), np.maximum(self._fast_sigma, 1e-6))
        self._times[key] = self._time(self._stamp)
        self._fast = (key, self._stamp)
        return key

    def _lever_key(self, planar: bool) -> int | None:
        """The sensor's lever-arm state (planar sightings only), or None when off."""
        sigma = self.config.landmarks.lever_sigma
        if not (planar and sigma > 0):
            return None
        if self._lever is None:
            self._lever = self._zero_mean_state(L(0), np.full(2, sigma))
        return self._lever

    def _slope_key(self) -> int | None:
        """The sensor's range-error slope state (a constant), or None when off."""
        sigma = self.config.landmarks.range_slope_sigma
        if not sigma > 0:
            return None
        if self._slope is None:
            self._slope = self._zero_mean_state(S(0), np.full(1, sigma))
        return self._slope

    def _landmark_key(self, row: int) -> int | None:
        """The position state of landmark `row` (a Point3 with the map's sigma as its prior), or None when the map's
        sigma is under landmarks.map_sigma_min (its position is then exact)."""
        sigma = float(self._map_sigma[row])
        if not sigma > 0:
            return None
        last = self._landmark.get(row)
        if last is None:
            key = M(self._nlandmark)
            self._nlandmark += 1
            m = gtsam.Point3(*self.map.positions[row])
            self._graph.add(gtsam.PriorFactorPoint3(key, m, gtsam.noiseModel.Isotropic.Sigma(3, sigma)))
            self._values.insert(key, m)
        else:
            key = last[0]
        self._landmark[row] = (key, self._stamp)
        return key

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
