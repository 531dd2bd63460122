"""The beam-based sensor model (Probabilistic Robotics 6.3): each beam's range against the range expected by ray
casting through the map, a mixture of p_hit, p_short, p_max and p_rand.

Ray casting is sphere tracing through the likelihood field's finest level: the distance to the map is a step the
beam can take without passing a surface. A lookup reads the truncation where a cell has a corner with no surface
within the truncation (an unstored block, or a node beyond the truncation): such a point is at least the
truncation less a cell's diagonal from the map, and that is the step (the truncation itself could step through
a wall). The beam hits where the distance falls below `hit_threshold`. From there it goes on while the distance
falls, to within 1 mm (a beam passing a surface by stops where it is nearest to it), and is then moved onto the
local plane seen from a threshold back along the beam (the distance over the cosine of the angle of incidence:
exact on a plane; not for a grazing beam, cosine below 0.1): stopped at the threshold, a ground beam (incidence
75-90 deg) lands up to threshold / cos short. A beam that hits nothing within max_range expects max_range.
"""

import math

import numba as nb
import numpy as np
from scipy.special import ndtr

from . import lookup
from .config import BeamConfig
from .field import FieldGrid

_GRAZING_COS = 0.1  # below this cosine of incidence (84 deg) the hit is not moved onto the local plane
_SQRT3 = math.sqrt(3.0)
_REFINE_TO, _REFINE_STEPS = 1e-3, 200  # m: after the threshold, on while the distance falls, to within this


@nb.njit(cache=True, inline="always")
def _empty_step(truncation, resolution):
    """How far a beam may go from a point that reads the truncation (no surface within it of the cell's corners):
    the truncation less the cell's diagonal, but at least half a cell where the truncation is shorter than the
    diagonal (the surface level's 0.25 m against 0.35 m)."""
    return max(truncation - _SQRT3 * resolution, 0.5 * resolution)


def ray_cast(origin_map: np.ndarray, direction_map: np.ndarray, grid: FieldGrid, max_range: float,
             hit_threshold: float) -> tuple[float, float]:
    """Expected range (m) of one beam from origin_map (3,) along the unit direction_map (3,), and the cosine of its
    angle of incidence at the hit (0 for no hit, range max_range); plain Python over `grid.distance`."""
    t = 0.0
    while t < max_range:
        d, g = grid.distance((origin_map + t * direction_map)[None])
        d, g = float(d[0]), g[0]
        if d < hit_threshold:
            # on towards the surface while the distance falls (a grazing beam converges slowly; one passing a
            # surface by stops where it is nearest), then onto the surface's plane seen from a threshold back (at
            # the surface itself the gradient vanishes)
            for _ in range(_REFINE_STEPS):
                if d < _REFINE_TO:
                    break
                d_next = float(grid.distance((origin_map + (t + d) * direction_map)[None])[0][0])
                if d_next >= d:
                    break
                t, d = t + d, d_next
            t_back = max(t - hit_threshold, 0.0)
            d, g = grid.distance((origin_map + t_back * direction_map)[None])
            d, g = float(d[0]), g[0]
            norm = float(np.linalg.norm(g))
            cos = -float(direction_map @ g) / norm if norm > 0.0 else 0.0
            if cos > _GRAZING_COS:
                t = t_back + d / cos
            return min(t, max_range), max(cos, 0.0)
        t += d if d < grid.truncation else _empty_step(grid.truncation, grid.resolution)
    return max_range, 0.0


@nb.njit(cache=True, fastmath=True)
def _ray_cast(ox, oy, oz, ux, uy, uz, origin, inv_res, block_index, blocks, trunc, surfaces, radius, max_range,
              hit_threshold):
    """ray_cast, compiled: (expected range, cosine of incidence)."""
    t = 0.0
    while t < max_range:
        d, gx, gy, gz = lookup.trilinear(ox + t * ux, oy + t * uy, oz + t * uz, origin, inv_res, block_index,
                                          blocks, trunc, surfaces, radius)
        if d < hit_threshold:
            for _ in range(_REFINE_STEPS):
                if d < _REFINE_TO:
                    break
                d_next = lookup.trilinear(ox + (t + d) * ux, oy + (t + d) * uy, oz + (t + d) * uz, origin, inv_res,
                                           block_index, blocks, trunc, surfaces, radius)[0]
                if d_next >= d:
                    break
                t, d = t + d, d_next
            t_back = max(t - hit_threshold, 0.0)
            d, gx, gy, gz = lookup.trilinear(ox + t_back * ux, oy + t_back * uy, oz + t_back * uz, origin, inv_res,
                                              block_index, blocks, trunc, surfaces, radius)
            norm = math.sqrt(gx * gx + gy * gy + gz * gz)
            cos = -(ux * gx + uy * gy + uz * gz) / norm if norm > 0.0 else 0.0
            if cos > _GRAZING_COS:
                t = t_back + d / cos
            return min(t, max_range), max(cos, 0.0)
        t += d if d < trunc else _empty_step(trunc, 1.0 / inv_res)
    return max_range, 0.0


@nb.njit(cache=True, parallel=True)
def _expected_ranges(units_lidar, Rs, ts, origin, inv_res, block_index, blocks, trunc, surfaces, radius, max_range,
                     hit_threshold):
    K, N = Rs.shape[0], units_lidar.shape[0]
    ranges = np.empty((K, N))
    cosines = np.empty((K, N))
    for j in nb.prange(K * N):
        q, k = j // N, j % N
        R = Rs[q]
        lx, ly, lz = units_lidar[k, 0], units_lidar[k, 1], units_lidar[k, 2]
        ranges[q, k], cosines[q, k] = _ray_cast(
            ts[q, 0], ts[q, 1], ts[q, 2], R[0, 0] * lx + R[0, 1] * ly + R[0, 2] * lz,
            R[1, 0] * lx + R[1, 1] * ly + R[1, 2] * lz, R[2, 0] * lx + R[2, 1] * ly + R[2, 2] * lz,
            origin, inv_res, block_index, blocks, trunc, surfaces, radius, max_range, hit_threshold)
    return ranges, cosines


def expected_ranges(directions_lidar: np.ndarray, T_map_lidar: np.ndarray, grid: FieldGrid, max_range: float,
                    hit_threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Expected ranges (K, N) in m of beams along directions_lidar (N, 3, lidar frame, any length) from each of K
    poses T_map_lidar (K, 4, 4), and the cosines (K, N) of their angles of incidence (0 where nothing is hit)."""
    T = np.asarray(T_map_lidar, dtype=np.float64).reshape(-1, 4, 4)
    u = np.asarray(directions_lidar, dtype=np.float64)
    u = np.ascontiguousarray(u / np.linalg.norm(u, axis=1, keepdims=True))
    return _expected_ranges(u, np.ascontiguousarray(T[:, :3, :3]), np.ascontiguousarray(T[:, :3, 3]), *grid.args(),
                            max_range, hit_threshold)


def _phi(x):
    return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))


def beam_range_finder_model(z: np.ndarray, T_map_lidar: np.ndarray, grid: FieldGrid, z_hit: float, z_short: float,
                            z_max: float, z_rand: float, sigma_hit: float, lambda_short: float, max_range: float,
                            hit_threshold: float) -> float:
    """The book's box (Table 6.1), one beam at a time: log-likelihood of the endpoints z (N, 3, lidar frame) at a
    pose. The book's z_max is both the max-range weight (z_max here) and the maximum range (max_range here)."""
    log_q = 0.0
    R, t = T_map_lidar[:3, :3], T_map_lidar[:3, 3]
    for z_k in np.asarray(z, dtype=np.float64):
        r = float(np.linalg.norm(z_k))
        z_star, _ = ray_cast(t, R @ (z_k / r), grid, max_range, hit_threshold)
        p_hit = 0.0
        if 0.0 <= r <= max_range:
            eta = 1.0 / (_phi((max_range - z_star) / sigma_hit) - _phi(-z_star / sigma_hit))
            p_hit = eta * math.exp(-0.5 * ((r - z_star) / sigma_hit) ** 2) / math.sqrt(2 * math.pi * sigma_hit**2)
        p_short = 0.0
        if 0.0 <= r <= z_star:
            eta = 1.0 / (1.0 - math.exp(-lambda_short * z_star))
            p_short = eta * lambda_short * math.exp(-lambda_short * r)
        p_max = 1.0 if r >= max_range else 0.0
        p_rand = 1.0 / max_range if 0.0 <= r < max_range else 0.0
        log_q += math.log(z_hit * p_hit + z_short * p_short + z_max * p_max + z_rand * p_rand)
    return log_q


def beam_densities(r: np.ndarray, z_star: np.ndarray, sigma_hit, lambda_short, max_range: float) -> np.ndarray:
    """The four terms' densities (..., 4): p_hit, p_short, p_max (1 at r >= max_range: a point mass), p_rand, of
    measured ranges r against expected ranges z_star (same shape, m); sigma_hit and lambda_short broadcast."""
    r, z_star = np.broadcast_arrays(np.asarray(r, dtype=np.float64), np.asarray(z_star, dtype=np.float64))
    sigma = np.asarray(sigma_hit, dtype=np.float64)
    lam = np.asarray(lambda_short, dtype=np.float64)
    inside = (r >= 0.0) & (r <= max_range)
    eta_hit = 1.0 / (ndtr((max_range - z_star) / sigma) - ndtr(-z_star / sigma))
    p_hit = np.where(inside, eta_hit * np.exp(-0.5 * ((r - z_star) / sigma) ** 2) / np.sqrt(2 * np.pi * sigma**2), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        eta_short = 1.0 / -np.expm1(-lam * z_star)
    p_short = np.where((r >= 0.0) & (r <= z_star), eta_short * lam * np.exp(-lam * r), 0.0)
    p_max = (r >= max_range).astype(np.float64)
    p_rand = np.where((r >= 0.0) & (r < max_range), 1.0 / max_range, 0.0)
    return np.stack(np.broadcast_arrays(p_hit, p_short, p_max, p_rand), axis=-1)


def beam_weights(beam: BeamConfig) -> np.ndarray:
    """(z_hit, z_short, z_max, z_rand) of a beam config."""
    return np.array([beam.z_hit, beam.z_short, beam.z_max, beam.z_rand])


def beam_parameters(beam: BeamConfig, z_star: np.ndarray,
                    cosines: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each beam's (weights (..., 4), sigma_hit (...), lambda_short (...)) given its expected range and the cosine
    of its angle of incidence at the ray-cast hit (...): the bin of `beam.by_angle` it falls in, the global
    parameters for a beam that hits nothing (z_star = max_range) or when there are no bins."""
    shape = np.shape(cosines)
    weights = np.broadcast_to(beam_weights(beam), shape + (4,)).copy()
    sigma, lam = np.full(shape, beam.sigma_hit), np.full(shape, beam.lambda_short)
    if beam.by_angle:
        angle = np.degrees(np.arccos(np.clip(cosines, 0.0, 1.0)))
        k = np.searchsorted([b.up_to_deg for b in beam.by_angle], angle, side="right").clip(0, len(beam.by_angle) - 1)
        hit = np.asarray(z_star) < beam.max_range
        table = np.array([[b.z_hit, b.z_short, b.z_max, b.z_rand, b.sigma_hit, b.lambda_short] for b in beam.by_angle])
        weights[hit], sigma[hit], lam[hit] = table[k[hit], :4], table[k[hit], 4], table[k[hit], 5]
    return weights, sigma, lam


def beam_log_likelihoods(points_lidar: np.ndarray, T_map_lidar: np.ndarray, grid: FieldGrid,
                         beam: BeamConfig) -> np.ndarray:
    """Log-likelihood of one scan (N, 3, lidar frame) at each of K poses T_map_lidar (K, 4, 4) under the beam model
    of `beam`: (K,); per angle of incidence when `beam.by_angle` has bins (`beam_parameters`). Ray casting
    compiled, the mixture in numpy."""
    points = np.asarray(points_lidar, dtype=np.float64)
    r = np.linalg.norm(points, axis=1)
    z_star, cosines = expected_ranges(points, T_map_lidar, grid, beam.max_range, beam.hit_threshold)
    weights, sigma, lam = beam_parameters(beam, z_star, cosines)
    p = np.einsum("knj,knj->kn", beam_densities(r[None], z_star, sigma, lam, beam.max_range), weights)
    return np.log(p).sum(axis=1)
