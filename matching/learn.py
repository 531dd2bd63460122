"""Sensor-model parameters learned from data by maximum likelihood (EM): the beam model's six intrinsic parameters
(Probabilistic Robotics Table 6.2, `learn_intrinsic_parameters`) and the endpoint model's z_hit, z_rand and
sigma_hit; and the angle-of-incidence bins such fits are made in.

The endpoint model's data are distances d >= 0 to the map, saturated at the field's truncation. As a density of
d its hit term is the half-normal 2 prob(d, sigma_hit) and its random term 1 / z_max; a saturated distance counts
with its probability mass beyond the truncation (censored). The fitted weights are those of that density; the
config's model.z_hit, which multiplies prob(d, sigma_hit), is twice the fitted hit weight (`endpoint_config_weights`).
"""

import math

import numpy as np
from scipy.optimize import brentq
from scipy.special import erfc

from .beam import beam_densities
from .codes import Code
from .errors import FieldlocError

BEAM_KEYS = ("z_hit", "z_short", "z_max", "z_rand", "sigma_hit", "lambda_short")
ENDPOINT_KEYS = ("z_hit", "z_rand", "sigma_hit")


def learn_intrinsic_parameters(z: np.ndarray, z_star: np.ndarray, max_range: float, z_hit: float = 0.7,
                               z_short: float = 0.1, z_max: float = 0.1, z_rand: float = 0.1, sigma_hit: float = 0.5,
                               lambda_short: float = 0.1, iterations: int = 500, tol: float = 1e-9) -> dict:
    """The book's box: EM over measured ranges z (N,) against expected ranges z_star (N,), m, from a start.

    Two steps differ from the box as printed, both so that it is the EM of the model the box scores: its eta
    leaves out the weights, here each term is weighed by its current weight (as the derivation has it), so that
    the weights are learned; and its lambda_short = sum e_short / sum e_short z is the maximum of an exponential
    over [0, inf), here that of p_short normalised over [0, z*] (`_lambda_short`; on samples drawn from the model
    the box's update gave z_short 0.140 for 0.15, tests/test_learn.py). Returns the six parameters, `iterations`
    and `log_likelihood` (mean per beam)."""
    z, z_star = np.asarray(z, dtype=np.float64), np.asarray(z_star, dtype=np.float64)
    if len(z) == 0:
        raise FieldlocError(Code.CALIBRATION_EMPTY, "no beams to learn the beam model from")
    previous = -np.inf
    for it in range(1, iterations + 1):
        p = beam_densities(z, z_star, sigma_hit, lambda_short, max_range) * [z_hit, z_short, z_max, z_rand]
        total = p.sum(axis=1)
        log_likelihood = float(np.mean(np.log(total)))
        eta = 1.0 / total
        e_hit, e_short, e_max, e_rand = (eta[:, None] * p).T
        z_hit, z_short, z_max, z_rand = (float(np.mean(e)) for e in (e_hit, e_short, e_max, e_rand))
        sigma_hit = math.sqrt(float(np.sum(e_hit * (z - z_star) ** 2) / np.sum(e_hit)))
        if np.sum(e_short) > 0:
            lambda_short = _lambda_short(e_short, z, z_star, lambda_short)
        if log_likelihood - previous < tol:
            break
        previous = log_likelihood
    fit = dict(z_hit=z_hit, z_short=z_short, z_max=z_max, z_rand=z_rand, sigma_hit=sigma_hit,
               lambda_short=lambda_short)
    fit.update(iterations=it, log_likelihood=beam_mean_log_likelihood(z, z_star, fit, max_range))
    return fit


def _lambda_short(e_short: np.ndarray, z: np.ndarray, z_star: np.ndarray, start: float) -> float:
    """The M-step of lambda_short: the root of sum e (1 / lambda - z - z* / (exp(lambda z*) - 1)) = 0, the derivative
    of sum e log(lambda exp(-lambda z) / (1 - exp(-lambda z*))), decreasing in lambda."""
    keep = e_short > 0
    e, z, z_star = e_short[keep], z[keep], z_star[keep]

    def slope(lam: float) -> float:
        return float(np.sum(e * (1.0 / lam - z - z_star / np.expm1(lam * z_star))))

    lo, hi = start, start
    while slope(lo) < 0 and lo > 1e-9:
        lo /= 4.0
    while slope(hi) > 0 and hi < 1e6:
        hi *= 4.0
    if slope(lo) < 0 or slope(hi) > 0:  # no root in range: the boundary
        return lo if slope(lo) < 0 else hi
    return float(brentq(slope, lo, hi, xtol=1e-12, rtol=1e-10))


def beam_mean_log_likelihood(z: np.ndarray, z_star: np.ndarray, params: dict, max_range: float) -> float:
    """Mean log-likelihood per beam of ranges z (N,) against z_star (N,) under the beam parameters `params`."""
    p = beam_densities(z, z_star, params["sigma_hit"], params["lambda_short"], max_range)
    return float(np.mean(np.log(p @ np.array([params[k] for k in ("z_hit", "z_short", "z_max", "z_rand")]))))


def endpoint_densities(d: np.ndarray, sigma_hit: float, truncation: float, z_max: float) -> np.ndarray:
    """The endpoint model's two terms (N, 2) as densities of the distance d (N,) >= 0, m: the half-normal 2 prob(d,
    sigma_hit) and 1 / z_max; at a saturated distance (d >= truncation) each term's mass beyond the truncation."""
    d = np.asarray(d, dtype=np.float64)
    censored = d >= truncation
    hit = np.where(censored, erfc(truncation / (sigma_hit * math.sqrt(2.0))),
                   2.0 * np.exp(-0.5 * (d / sigma_hit) ** 2) / math.sqrt(2 * math.pi * sigma_hit**2))
    rand = np.where(censored, (z_max - truncation) / z_max, 1.0 / z_max)
    return np.stack([hit, rand], axis=-1)


def learn_endpoint_parameters(d: np.ndarray, truncation: float, z_max: float, z_hit: float = 0.5,
                              sigma_hit: float = 0.2, iterations: int = 500, tol: float = 1e-9) -> dict:
    """EM for the endpoint model over distances d (N,) of endpoints to the map at known poses (m, saturated at
    `truncation`): z_hit, z_rand (= 1 - z_hit) and sigma_hit, `iterations`, `log_likelihood` (mean per beam).
    sigma_hit's M-step takes the unsaturated distances (a saturated one's hit responsibility is below 1e-5 when
    the truncation is 5 sigma)."""
    d = np.asarray(d, dtype=np.float64)
    if len(d) == 0:
        raise FieldlocError(Code.CALIBRATION_EMPTY, "no endpoints to learn the endpoint model from")
    inside = d < truncation
    z_rand = 1.0 - z_hit
    previous = -np.inf
    for it in range(1, iterations + 1):
        p = endpoint_densities(d, sigma_hit, truncation, z_max) * [z_hit, z_rand]
        total = p.sum(axis=1)
        log_likelihood = float(np.mean(np.log(total)))
        e_hit = p[:, 0] / total
        z_hit = float(np.mean(e_hit))
        z_rand = 1.0 - z_hit
        sigma_hit = math.sqrt(float(np.sum(e_hit[inside] * d[inside] ** 2) / np.sum(e_hit[inside])))
        if log_likelihood - previous < tol:
            break
        previous = log_likelihood
    fit = dict(z_hit=z_hit, z_rand=z_rand, sigma_hit=sigma_hit)
    fit.update(iterations=it, log_likelihood=endpoint_mean_log_likelihood(d, fit, truncation, z_max))
    return fit


def endpoint_mean_log_likelihood(d: np.ndarray, params: dict, truncation: float, z_max: float) -> float:
    """Mean log-likelihood per endpoint of distances d (N,) under endpoint parameters `params` as a density of d; a
    config's weights (model.z_hit / 2 and model.z_rand, `endpoint_fit_weights`) are renormalised to sum to 1 first."""
    w = np.array([params["z_hit"], params["z_rand"]])
    p = endpoint_densities(d, params["sigma_hit"], truncation, z_max) @ (w / w.sum())
    return float(np.mean(np.log(p)))


def endpoint_config_weights(fit: dict) -> tuple[float, float]:
    """(model.z_hit, model.z_rand) whose z_hit prob(d, sigma) + z_rand / z_max is the fitted density of d."""
    return 2.0 * fit["z_hit"], fit["z_rand"]


def endpoint_fit_weights(z_hit: float, z_rand: float) -> dict:
    """The density weights of a config's model.z_hit and z_rand (the inverse of endpoint_config_weights)."""
    return {"z_hit": z_hit / 2.0, "z_rand": z_rand}


def incidence_deg(directions: np.ndarray, gradients: np.ndarray) -> np.ndarray:
    """Angle of incidence (N,) in degrees, 0-90, between beams along directions (N, 3) and the surface normals
    given by the field's gradients (N, 3) (any sign); NaN where the gradient is zero (no surface within reach)."""
    u = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    norm = np.linalg.norm(gradients, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.abs(np.einsum("ij,ij->i", u, gradients)) / norm
    return np.where(norm > 0, np.degrees(np.arccos(np.clip(cos, 0.0, 1.0))), np.nan)


def bin_index(angles_deg: np.ndarray, edges: list[float]) -> np.ndarray:
    """The bin (0 .. len(edges) - 2) of each angle between `edges` (degrees, ascending, 0 .. 90); -1 for NaN."""
    angles = np.asarray(angles_deg, dtype=np.float64)
    k = np.clip(np.searchsorted(edges, angles, side="right") - 1, 0, len(edges) - 2)
    return np.where(np.isnan(angles), -1, k)


def merge_sparse_bins(edges: list[float], counts: list[int], min_count: int) -> tuple[list[float], list[str]]:
    """Bins (between `edges`) holding fewer than min_count samples merged, one at a time and the emptiest first,
    with the smaller of their neighbours; returns the new edges and one message per merge."""
    edges, counts, messages = list(edges), list(counts), []
    while len(counts) > 1 and min(counts) < min_count:
        k = int(np.argmin(counts))
        left = counts[k - 1] if k > 0 else None
        right = counts[k + 1] if k + 1 < len(counts) else None
        j = k - 1 if right is None or (left is not None and left < right) else k + 1
        messages.append(f"angle bin {edges[k]:g}-{edges[k + 1]:g} deg has {counts[k]} samples (fewer than "
                        f"{min_count}): merged with {edges[j]:g}-{edges[j + 1]:g} deg")
        lo = min(k, j)
        counts[lo:lo + 2] = [counts[k] + counts[j]]
        del edges[lo + 1]
    return edges, messages
