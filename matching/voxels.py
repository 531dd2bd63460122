"""The voxel grouping of a scan's points, compiled (numba): a hash table of the voxels and each voxel's point
nearest its centre. Plain array arguments only."""

import math

import numba as nb
import numpy as np


@nb.njit(cache=True)
def voxel_sums(points, voxel):
    """Group points (N, 3) by the voxel of edge `voxel` they fall in, with an open-addressing hash table: returns
    the voxels' linear keys (M,) (x-major over the points' bounding box) in first-seen order, the per-voxel
    coordinate sums (M, 3) float64, counts (M,) and each point's voxel (N,) (an index into those)."""
    n = points.shape[0]
    cells = np.empty((n, 3), dtype=np.int64)
    low = np.full(3, np.iinfo(np.int64).max)
    high = np.full(3, np.iinfo(np.int64).min)
    for i in range(n):
        for c in range(3):
            v = np.int64(math.floor(points[i, c] / voxel))
            cells[i, c] = v
            low[c] = min(low[c], v)
            high[c] = max(high[c], v)
    span1, span2 = high[1] - low[1] + 1, high[2] - low[2] + 1
    size = 1
    while size < 2 * n + 1:
        size *= 2
    mask = size - 1
    table = np.full(size, -1, dtype=np.int64)
    slot = np.empty(size, dtype=np.int64)
    unique = np.empty(n, dtype=np.int64)
    sums = np.zeros((n, 3))
    counts = np.zeros(n, dtype=np.int64)
    member = np.empty(n, dtype=np.int64)
    m = 0
    for i in range(n):
        k = ((cells[i, 0] - low[0]) * span1 + cells[i, 1] - low[1]) * span2 + cells[i, 2] - low[2]
        h = (k * 2654435761) & mask
        while table[h] != -1 and table[h] != k:
            h = (h + 1) & mask
        if table[h] == -1:
            table[h] = k
            slot[h] = m
            unique[m] = k
            m += 1
        j = slot[h]
        member[i] = j
        counts[j] += 1
        for c in range(3):
            sums[j, c] += points[i, c]
    return unique[:m], sums[:m], counts[:m], member


@nb.njit(cache=True)
def nearest_members(points, member, centres):
    """For each group j of `member` (N,), the index of the point (N, 3) nearest its centre centres[j] (M, 3)."""
    best = np.full(centres.shape[0], np.inf)
    index = np.zeros(centres.shape[0], dtype=np.int64)
    for i in range(points.shape[0]):
        j = member[i]
        d = 0.0
        for c in range(3):
            d += (points[i, c] - centres[j, c]) ** 2
        if d < best[j]:
            best[j] = d
            index[j] = i
    return index


@nb.njit(cache=True)
def planar_groups(points, member, centres, flatness, min_points):
    """For each group j of `member` (N,) with centre centres[j] (M, 3): whether its points are planar, at least
    `min_points` of them whose covariance's eigenvalues l0 <= l1 <= l2 make sqrt(l0 / l1) < flatness."""
    m = centres.shape[0]
    cov = np.zeros((m, 6))
    n = np.zeros(m, dtype=np.int64)
    for i in range(points.shape[0]):
        j = member[i]
        dx, dy, dz = points[i, 0] - centres[j, 0], points[i, 1] - centres[j, 1], points[i, 2] - centres[j, 2]
        cov[j, 0] += dx * dx
        cov[j, 1] += dx * dy
        cov[j, 2] += dx * dz
        cov[j, 3] += dy * dy
        cov[j, 4] += dy * dz
        cov[j, 5] += dz * dz
        n[j] += 1
    planar = np.zeros(m, dtype=np.bool_)
    for j in range(m):
        if n[j] < min_points:
            continue
        l0, l1 = _two_smallest_eigenvalues(cov[j, 0], cov[j, 1], cov[j, 2], cov[j, 3], cov[j, 4], cov[j, 5])
        planar[j] = max(l0, 0.0) < flatness * flatness * l1
    return planar


@nb.njit(cache=True, inline="always")
def _two_smallest_eigenvalues(a, b, c, d, e, f):
    """The two smallest eigenvalues of the symmetric [[a, b, c], [b, d, e], [c, e, f]], in closed form (the
    trigonometric solution of its characteristic cubic)."""
    p1 = b * b + c * c + e * e
    q = (a + d + f) / 3.0
    p2 = (a - q) ** 2 + (d - q) ** 2 + (f - q) ** 2 + 2.0 * p1
    if p2 <= 0.0:
        return q, q
    p = math.sqrt(p2 / 6.0)
    a0, d0, f0 = (a - q) / p, (d - q) / p, (f - q) / p
    r = 0.5 * (a0 * (d0 * f0 - e * e / (p * p)) - b / p * (b / p * f0 - e / p * c / p)
               + c / p * (b / p * e / p - d0 * c / p))
    phi = math.acos(min(max(r, -1.0), 1.0)) / 3.0
    largest = q + 2.0 * p * math.cos(phi)
    smallest = q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)
    return smallest, 3.0 * q - largest - smallest
