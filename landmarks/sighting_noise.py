"""The sightings' noise model of the smoother (landmarks/smoother.py's Fusion): white and correlated sigmas, the
corrected observation, the predicted sightings and their innovation covariances for gating and association, and the
online noise scales learned from the innovations (their size and their whiteness)."""

import math

import numpy as np

from .detection import mahalanobis_associate
from .factors import sighting_error
from .observations import Observation


class SightingNoise:
    """Fusion's part that predicts, gates and associates sightings and adapts their noise; it works on the state
    that Fusion.reset() makes (pose, covariance, error-state estimates, scales)."""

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
