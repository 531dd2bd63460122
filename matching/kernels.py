"""Compiled inner loops (numba): the endpoint model's normal equations and Levenberg-Marquardt on the field
(`lookup.py`; voxels.py groups scans' points; correlation.py the covariance scale).

Plain array arguments only, so tests can call them directly. numba because one LM iteration is a loop of
scattered lookups per point; numpy's gather-and-combine over temporaries measured several times slower.
`_endpoint_sums` is one compiled loop, called by the threaded and the single-thread normal equations alike.
"""

import math
import os

import numba as nb
import numpy as np

from .lookup import at_surface, lookup, surface_index, trilinear
from .se3 import se3_exp
from .surface import POINT


# OpenMP first: numba tries TBB first by default, and a system TBB older than 2021.6 makes every process print a
# warning at its first parallel launch. libgomp is there anyway (open3d needs it); workqueue is the last resort.
if "NUMBA_THREADING_LAYER_PRIORITY" not in os.environ:
    os.environ["NUMBA_THREADING_LAYER_PRIORITY"] = "omp tbb workqueue"  # inherited by the tracker processes
    nb.config.reload_config()


@nb.njit(cache=True, forceinline=True, fastmath=True)
def _to_map(lx, ly, lz, R, t):
    """A lidar-frame point at T = [R | t]: R l + t."""
    return (R[0, 0] * lx + R[0, 1] * ly + R[0, 2] * lz + t[0], R[1, 0] * lx + R[1, 1] * ly + R[1, 2] * lz + t[1],
            R[2, 0] * lx + R[2, 1] * ly + R[2, 2] * lz + t[2])


@nb.njit(cache=True, fastmath=True)
def associate(points_lidar, R, t, field, index):
    """index (N,): the surface each point (lidar frame) at T = [R | t] is measured to on a surface level (`lookup`),
    -1 where none; the normal equations then hold it (`_endpoint_sums`). Returns how many entries changed."""
    origin, inv_res, block_index, blocks, trunc, surfaces, radius = field
    changed = 0
    for k in range(points_lidar.shape[0]):
        before = index[k]
        px, py, pz = _to_map(points_lidar[k, 0], points_lidar[k, 1], points_lidar[k, 2], R, t)
        index[k] = surface_index(px, py, pz, origin, inv_res, block_index, blocks, trunc, surfaces, radius)
        changed += index[k] != before
    return changed


@nb.njit(cache=True, forceinline=True, fastmath=True)
def _residual(px, py, pz, k, field, point_weight, thickness2):
    """(d, gx, gy, gz, f) at a map-frame point: its distance and gradient, to surface k (held) or looked up (k -2),
    and the factor on its weight: point_weight for a map point of no shape, thickness2 / (thickness2 + spread)
    for its surface's spread (thickness2 0: none)."""
    origin, inv_res, block_index, blocks, trunc, surfaces, radius = field
    if k == -2:
        d, gx, gy, gz, kind, spread = lookup(px, py, pz, origin, inv_res, block_index, blocks, trunc, surfaces, radius)
    else:
        d, gx, gy, gz, kind, spread = at_surface(px - origin[0], py - origin[1], pz - origin[2], k, surfaces, radius,
                                                 trunc)
    f = point_weight if kind == POINT else 1.0
    if thickness2 > 0.0:
        f *= thickness2 / (thickness2 + spread)
    return d, gx, gy, gz, f


@nb.njit(cache=True, fastmath=True, error_model="numpy")
def _endpoint_sums(points_lidar, weights, index, R, t, field, model, a):
    """Adds the points to a (29,): H's upper triangle (21), b (6), cost, inliers (see normal_equations)."""
    sigma, z_hit, c_rand, inlier_d, point_weight, thickness2 = model
    norm = z_hit / (sigma * math.sqrt(2.0 * math.pi))
    inv_sigma = 1.0 / sigma
    held = index.shape[0] > 0
    J = np.empty(6)
    for k in range(points_lidar.shape[0]):
        lx, ly, lz = points_lidar[k, 0], points_lidar[k, 1], points_lidar[k, 2]
        px, py, pz = _to_map(lx, ly, lz, R, t)
        d, gx, gy, gz, f = _residual(px, py, pz, index[k] if held else np.int64(-2), field, point_weight,
                                     thickness2)
        r = d * inv_sigma
        hit = norm * math.exp(-0.5 * r * r)
        v = weights[k] * f
        a[27] -= v * math.log(hit + c_rand)
        if d < inlier_d:
            a[28] += 1.0
        w = v * hit / (hit + c_rand)
        if w < 1e-9:
            continue
        # gradient in the lidar frame: g_l = R^T grad d; J = (p_l x g_l, g_l) / sigma
        ax = (R[0, 0] * gx + R[1, 0] * gy + R[2, 0] * gz) * inv_sigma
        ay = (R[0, 1] * gx + R[1, 1] * gy + R[2, 1] * gz) * inv_sigma
        az = (R[0, 2] * gx + R[1, 2] * gy + R[2, 2] * gz) * inv_sigma
        J[0] = ly * az - lz * ay
        J[1] = lz * ax - lx * az
        J[2] = lx * ay - ly * ax
        J[3] = ax
        J[4] = ay
        J[5] = az
        u = 0
        for i in range(6):
            wi = w * J[i]
            a[21 + i] += wi * r
            for j in range(i, 6):
                a[u] += wi * J[j]
                u += 1


@nb.njit(cache=True, fastmath=True)
def residuals(points_lidar, weights, index, R, t, field, model):
    """Each point's distance d (N,), its gradient (N, 3, map frame) and its IRLS weight w (N,) at T = [R | t], as
    _endpoint_sums weighs them (`normal_equations`): what the match's covariance scale reads."""
    sigma, z_hit, c_rand, inlier_d, point_weight, thickness2 = model
    norm = z_hit / (sigma * math.sqrt(2.0 * math.pi))
    held = index.shape[0] > 0
    n = points_lidar.shape[0]
    d, g, w = np.empty(n), np.empty((n, 3)), np.empty(n)
    for k in range(n):
        px, py, pz = _to_map(points_lidar[k, 0], points_lidar[k, 1], points_lidar[k, 2], R, t)
        dk, gx, gy, gz, f = _residual(px, py, pz, index[k] if held else np.int64(-2), field, point_weight,
                                      thickness2)
        hit = norm * math.exp(-0.5 * (dk / sigma) ** 2)
        d[k], g[k, 0], g[k, 1], g[k, 2], w[k] = dk, gx, gy, gz, weights[k] * f * hit / (hit + c_rand)
    return d, g, w


@nb.njit(cache=True, fastmath=True, parallel=True)
def _threaded_sums(points_lidar, weights, index, R, t, field, model, chunks):
    """The sums of `chunks` contiguous runs of the points (chunks, 29), the runs on numba's threads."""
    n = points_lidar.shape[0]
    held = index.shape[0] > 0
    acc = np.zeros((chunks, 29))
    for c in nb.prange(chunks):
        lo, hi = c * n // chunks, (c + 1) * n // chunks
        _endpoint_sums(points_lidar[lo:hi], weights[lo:hi], index[lo:hi] if held else index, R, t, field, model,
                       acc[c])
    return acc


@nb.njit(cache=True, fastmath=True)
def normal_equations(points_lidar, weights, index, R, t, field, model, H, b, chunks):
    """Endpoint-model cost -sum v_k log(z_hit N(d_k; sigma) + c_rand) at T = [R | t], with the IRLS normal equations.

    Fills H (6, 6) = sum w J^T J and b (6,) = sum w J^T r, r = d / sigma, w the hit responsibility, J the
    derivative of r by the right perturbation (rx, ry, rz, x, y, z); v_k the per-point weights (N,), times
    point_weight for a distance to a map point of no shape and thickness² / (thickness² + spread) for the spread of
    its surface (the map's own scatter across it). `field` is FieldGrid.args(), `model` (sigma, z_hit, c_rand,
    inlier_d, point_weight, thickness²; 0: no spread weight); `index` (N,) the surfaces the points are held to
    (`associate`), or empty: each looked up.
    With `chunks` > 1 the points are summed in that many contiguous runs on numba's threads, then the runs in
    order (a result depends on `chunks`, not on the threads); 1 sums them on the calling thread with no
    parallel region (whose barrier stalls when the cores are busy elsewhere). Returns (cost, inliers within
    inlier_d).
    """
    if chunks > 1:
        acc = _threaded_sums(points_lidar, weights, index, R, t, field, model, chunks)
        total = np.zeros(29)
        for c in range(chunks):
            total += acc[c]
    else:
        total = np.zeros(29)
        _endpoint_sums(points_lidar, weights, index, R, t, field, model, total)
    u = 0
    for i in range(6):
        b[i] = total[21 + i]
        for j in range(i, 6):
            H[i, j] = total[u]
            H[j, i] = total[u]
            u += 1
    return total[27], int(total[28])


@nb.njit(cache=True, fastmath=True, parallel=False)
def scores(points_lidar, Rs, ts, field, sigma, z_hit, c_rand):
    """Log-likelihood sum_k log(z_hit N(d_k; sigma) + c_rand) of one scan at each of K poses (Rs (K,3,3), ts (K,3))."""
    origin, inv_res, block_index, blocks, trunc, surfaces, radius = field
    K = Rs.shape[0]
    out = np.empty(K)
    norm = z_hit / (sigma * math.sqrt(2.0 * math.pi))
    for q in range(K):
        R = Rs[q]
        t = ts[q]
        s = 0.0
        for k in range(points_lidar.shape[0]):
            px, py, pz = _to_map(points_lidar[k, 0], points_lidar[k, 1], points_lidar[k, 2], R, t)
            d = trilinear(px, py, pz, origin, inv_res, block_index, blocks, trunc, surfaces, radius)[0]
            s += math.log(norm * math.exp(-0.5 * (d / sigma) ** 2) + c_rand)
        out[q] = s
    return out


@nb.njit(cache=True)
def _damped(points_lidar, weights, index, T, field, model, max_iterations, lambda_init, min_step, chunks):
    """LM from T with the surfaces `index` held (or looked up, empty), damping from lambda_init: (T, cost, inliers,
    H, converged, iterations, the damping reached); converged when a step, taken or not, is below min_step, or no
    damping finds a step downhill."""
    H, b = np.empty((6, 6)), np.empty(6)
    H_new, b_new = np.empty((6, 6)), np.empty(6)
    cost, inliers = normal_equations(points_lidar, weights, index, T[:3, :3].copy(), T[:3, 3].copy(), field, model,
                                     H, b, chunks)
    lam = lambda_init
    converged = False
    it = 0
    A = np.empty((6, 6))
    while it < max_iterations:
        it += 1
        A[:] = H
        for i in range(6):
            A[i, i] += lam * (H[i, i] + 1e-9)
        delta = -np.linalg.solve(A, b)
        T_new = T @ se3_exp(delta)
        cost_new, inliers_new = normal_equations(points_lidar, weights, index, T_new[:3, :3].copy(),
                                                 T_new[:3, 3].copy(), field, model, H_new, b_new, chunks)
        if cost_new < cost:
            T, cost, inliers = T_new, cost_new, inliers_new
            H, H_new = H_new, H
            b, b_new = b_new, b
            lam = max(lam * 0.5, 1e-7)
            if np.abs(delta).max() < min_step:
                converged = True
                break
        else:
            # a step below min_step that does not go downhill: the minimum is within the tolerance already
            if np.abs(delta).max() < min_step:
                converged = True
                break
            lam *= 10.0
            if lam > 1e4:
                converged = True
                break
    return T, cost, inliers, H, converged, it, lam


@nb.njit(cache=True)
def levenberg_marquardt(points_lidar, weights, T, field, model, max_iterations, lambda_init, min_step, rounds,
                        early_stride, chunks):
    """LM on SE(3) at one level from T (4, 4): steps T <- T Exp(delta), (H + lambda diag H) delta = -b.

    On a distance level (or with `rounds` 0) every evaluation looks the points up. On a surface level each of
    `rounds` rounds associates the points with their surfaces at the round's start (`associate`) and runs LM with
    those held, as ICP holds its correspondences, each round damped from where the last one ended: the rounds
    before the last on every `early_stride`-th point (ending early when one changes fewer than 1% of their
    associations), the last on all. Returns (T, cost, inliers, H, converged, iterations, the surfaces the points
    were held to in the end: empty on a distance level).
    """
    if rounds == 0 or field[3].itemsize == 2:
        index = np.empty(0, dtype=np.int64)
        T, cost, inliers, H, converged, it, _ = _damped(points_lidar, weights, index, T, field, model,
                                                        max_iterations, lambda_init, min_step, chunks)
        return T, cost, inliers, H, converged, it, index
    total, lam = 0, lambda_init
    early, early_weights = points_lidar[::early_stride], weights[::early_stride]
    index = np.full(early.shape[0], -2, dtype=np.int64)
    for r in range(rounds - 1):
        if associate(early, T[:3, :3].copy(), T[:3, 3].copy(), field, index) * 100 < early.shape[0] and r > 0:
            break
        T, _, _, _, _, it, lam = _damped(early, early_weights, index, T, field, model, max_iterations, lam, min_step,
                                         chunks)
        total += it
    index = np.empty(points_lidar.shape[0], dtype=np.int64)
    associate(points_lidar, T[:3, :3].copy(), T[:3, 3].copy(), field, index)
    T, cost, inliers, H, converged, it, lam = _damped(points_lidar, weights, index, T, field, model, max_iterations,
                                                      lam, min_step, chunks)
    return T, cost, inliers, H, converged, total + it, index
