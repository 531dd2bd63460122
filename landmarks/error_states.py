"""The smoother's error states (landmarks/smoother.py's Fusion): per-landmark Gauss-Markov biases, the common and
the fast common error, the sensor's offset, lever arm and range slope, the landmarks' positions; each made at its
first sighting, with its prior or its link to the state before it. Also the symbols of every key in the graph."""

import gtsam
import numpy as np

from .factors import bias_link_factor

X = gtsam.symbol_shorthand.X  # poses
B = gtsam.symbol_shorthand.B  # per-landmark biases
O = gtsam.symbol_shorthand.O  # the sensor's offset
C = gtsam.symbol_shorthand.C  # the common error
L = gtsam.symbol_shorthand.L  # the lever arm
F = gtsam.symbol_shorthand.F  # the fast common error
S = gtsam.symbol_shorthand.S  # the range slope
M = gtsam.symbol_shorthand.M  # landmark positions


class ErrorStates:
    """Fusion's part that makes the error states' keys, priors and links in the graph under construction; it works
    on the state that Fusion.reset() makes."""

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
