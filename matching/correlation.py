"""The covariance scale of a match whose residuals are correlated in space (Wendland's kernel), compiled (numba).
Plain array arguments only."""

import math

import numba as nb
import numpy as np


@nb.njit(cache=True, forceinline=True, fastmath=True)
def _wendland(s2, inv_c):
    """Wendland's kernel (1 - s/c)^4 (1 + 4 s/c) of squared distance s2, zero beyond c (positive definite in 3D)."""
    u = 1.0 - math.sqrt(s2) * inv_c
    return u * u * u * u * (5.0 - 4.0 * u) if u > 0.0 else 0.0


@nb.njit(cache=True, fastmath=True)
def correlated_scale(points, residuals, weights, sigma, reach, cell):
    """The covariance scale of a match whose residual vectors (N, 3) at points (N, 3), map frame, m, are
    correlated in space: sum_jk K(|p_j - p_k|) w_j w_k (r_j . r_k) / (sigma^2 sum_j w_j), K Wendland's kernel of
    support `reach` (0.5 at 0.35 reach).

    H^-1 assumes independent residuals of variance sigma^2; this factor carries the residuals' own size (the
    j = k terms) and their correlation within `reach` (the rest). Pairs in one cube of edge `cell` are summed
    exactly; pairs in two cubes as the cubes' summed w r at their mean positions."""
    n = points.shape[0]
    keys = np.empty(n, dtype=np.int64)
    for i in range(n):
        cx = np.int64(math.floor(points[i, 0] / cell)) + (1 << 20)
        cy = np.int64(math.floor(points[i, 1] / cell)) + (1 << 20)
        cz = np.int64(math.floor(points[i, 2] / cell)) + (1 << 20)
        keys[i] = (cx << 42) | (cy << 21) | cz
    order = np.argsort(keys)
    inv_c = 1.0 / reach
    # the cubes, in key order (x-major): their first point in `order`, mean position, summed w r
    starts = np.empty(n + 1, dtype=np.int64)
    m = 0
    for a in range(n):
        if a == 0 or keys[order[a]] != keys[order[a - 1]]:
            starts[m] = a
            m += 1
    starts[m] = n
    centre = np.zeros((m, 3))
    wr = np.zeros((m, 3))
    total = 0.0
    wsum = 0.0
    for c in range(m):
        for a in range(starts[c], starts[c + 1]):
            i = order[a]
            wsum += weights[i]
            for d in range(3):
                centre[c, d] += points[i, d]
                wr[c, d] += weights[i] * residuals[i, d]
            for b in range(starts[c], starts[c + 1]):  # the cube's own pairs, exactly
                j = order[b]
                s2 = (points[i, 0] - points[j, 0]) ** 2 + (points[i, 1] - points[j, 1]) ** 2 \
                    + (points[i, 2] - points[j, 2]) ** 2
                total += _wendland(s2, inv_c) * weights[i] * weights[j] * (
                    residuals[i, 0] * residuals[j, 0] + residuals[i, 1] * residuals[j, 1]
                    + residuals[i, 2] * residuals[j, 2])
        for d in range(3):
            centre[c, d] /= starts[c + 1] - starts[c]
    span = reach + 2.0 * cell  # cubes farther apart in x than this hold no pair within reach
    for c in range(m):
        for e in range(c + 1, m):
            dx = centre[e, 0] - centre[c, 0]
            if dx > span:
                break  # the cubes run x-major: every later one is farther still
            s2 = dx * dx + (centre[e, 1] - centre[c, 1]) ** 2 + (centre[e, 2] - centre[c, 2]) ** 2
            if s2 < reach * reach:
                total += 2.0 * _wendland(s2, inv_c) * (wr[c, 0] * wr[e, 0] + wr[c, 1] * wr[e, 1] + wr[c, 2] * wr[e, 2])
    return total / (sigma * sigma * max(wsum, 1e-300))
