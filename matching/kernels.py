"""Compiled inner loops (numba): the sparse field's lookup (distances and packed surface vectors, trilinear) and
the endpoint model's normal equations (voxels.py groups scans' points; correlation.py the covariance scale).

Plain array arguments only, so tests can call them directly. numba because one LM iteration is a loop of
eight scattered lookups per point; numpy's gather-and-combine over temporaries measured several times slower.

The lookup's helpers are `forceinline` (LLVM inlines them into each caller), not `inline="always"` (numba
inlines its own IR, re-running its front end at every call site: several times the compile time, the matcher
as fast; docs/design.md). Those that take the
field's arrays are `_nrt=False`: they allocate nothing, and numba would otherwise count references to those
arrays at every lookup. `_endpoint_sums` is one compiled loop, called by the threaded and the single-thread
normal equations alike.
"""

import math
import os

import numba as nb
import numpy as np

from .se3 import se3_exp

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)

# OpenMP first: numba tries TBB first by default, and a system TBB older than 2021.6 makes every process print a
# warning at its first parallel launch. libgomp is there anyway (open3d needs it); workqueue is the last resort.
if "NUMBA_THREADING_LAYER_PRIORITY" not in os.environ:
    os.environ["NUMBA_THREADING_LAYER_PRIORITY"] = "omp tbb workqueue"  # inherited by the tracker processes
    nb.config.reload_config()


FAR = np.uint32(0xFFFFFFFF)  # a node with no surface within the truncation
Q = 511  # a vector component is a 10-bit step of truncation / Q, offset by Q
_CONSISTENT_J2 = 4.0  # squared Frobenius norm of dv/dp above which a cell holds no single surface (see trilinear)


@nb.njit(cache=True, forceinline=True)
def pack(vx, vy, vz, trunc):
    """A vector (m) with components within +-trunc as one uint32: three 10-bit fields, x high."""
    q = Q / trunc
    a = min(max(int(round(vx * q)), -Q), Q) + Q
    b = min(max(int(round(vy * q)), -Q), Q) + Q
    c = min(max(int(round(vz * q)), -Q), Q) + Q
    return np.uint32((a << 20) | (b << 10) | c)


@nb.njit(cache=True, forceinline=True, _nrt=False)
def _node(block_index, blocks, ix, iy, iz, trunc):
    """The uint16 distance (m) stored at grid node (ix, iy, iz) of a distance level, or `trunc` outside every
    stored block."""
    w = _word(block_index, blocks, ix, iy, iz)
    return trunc if w == np.int64(FAR) else w * (trunc / 65535.0)


@nb.njit(cache=True, forceinline=True, _nrt=False)
def _word(block_index, blocks, ix, iy, iz):
    """The packed vector at grid node (ix, iy, iz), or FAR outside every stored block."""
    B = blocks.shape[1]
    bx, by, bz = ix // B, iy // B, iz // B
    nbx, nby, nbz = block_index.shape
    if ix < 0 or iy < 0 or iz < 0 or bx >= nbx or by >= nby or bz >= nbz:
        return np.int64(FAR)
    b = block_index[bx, by, bz]
    if b < 0:
        return np.int64(FAR)
    return np.int64(blocks[b, ix - bx * B, iy - by * B, iz - bz * B])


@nb.njit(cache=True, forceinline=True, fastmath=True)
def _lerp(c000, c001, c010, c011, c100, c101, c110, c111, fx, fy, fz, inv_res):
    """Trilinear value of eight corner values at fractions (fx, fy, fz) of a cell, and its gradient (per m)."""
    c00 = c000 + fx * (c100 - c000)
    c10 = c010 + fx * (c110 - c010)
    c01 = c001 + fx * (c101 - c001)
    c11 = c011 + fx * (c111 - c011)
    c0 = c00 + fy * (c10 - c00)
    c1 = c01 + fy * (c11 - c01)
    dx0 = (1 - fy) * (c100 - c000) + fy * (c110 - c010)
    dx1 = (1 - fy) * (c101 - c001) + fy * (c111 - c011)
    return (c0 + fz * (c1 - c0), ((1 - fz) * dx0 + fz * dx1) * inv_res,
            ((1 - fz) * (c10 - c00) + fz * (c11 - c01)) * inv_res, (c1 - c0) * inv_res)


@nb.njit(cache=True, forceinline=True, fastmath=True)
def _unpack(w, shift, step):
    return (((w >> shift) & 1023) - Q) * step


@nb.njit(cache=True, forceinline=True, fastmath=True)
def _component(w000, w001, w010, w011, w100, w101, w110, w111, shift, step, fx, fy, fz, inv_res):
    """One component of the corners' vectors, interpolated: the 10-bit fields are interpolated as they are,
    then offset and scaled (the same, once)."""
    v, gx, gy, gz = _lerp(float((w000 >> shift) & 1023), float((w001 >> shift) & 1023),
                          float((w010 >> shift) & 1023), float((w011 >> shift) & 1023),
                          float((w100 >> shift) & 1023), float((w101 >> shift) & 1023),
                          float((w110 >> shift) & 1023), float((w111 >> shift) & 1023), fx, fy, fz, inv_res)
    return (v - Q) * step, gx * step, gy * step, gz * step


@nb.njit(cache=True, forceinline=True, fastmath=True)
def _norm(w, step):
    x, y, z = _unpack(w, 20, step), _unpack(w, 10, step), _unpack(w, 0, step)
    return math.sqrt(x * x + y * y + z * z)


@nb.njit(cache=True, forceinline=True, _nrt=False, fastmath=True)
def _distance_level(block_index, blocks, ix, iy, iz, lx, ly, lz, bx, by, bz, inner, fx, fy, fz, inv_res, trunc):
    """trilinear's lookup on a distance level: the eight corners' uint16 distances, interpolated."""
    nbx, nby, nbz = block_index.shape
    if inner and bx < nbx and by < nby and bz < nbz and block_index[bx, by, bz] >= 0:
        s = trunc / 65535.0
        blk = blocks[block_index[bx, by, bz]]
        return _lerp(blk[lx, ly, lz] * s, blk[lx, ly, lz + 1] * s, blk[lx, ly + 1, lz] * s,
                     blk[lx, ly + 1, lz + 1] * s, blk[lx + 1, ly, lz] * s, blk[lx + 1, ly, lz + 1] * s,
                     blk[lx + 1, ly + 1, lz] * s, blk[lx + 1, ly + 1, lz + 1] * s, fx, fy, fz, inv_res)
    bi, bl = block_index, blocks
    return _lerp(_node(bi, bl, ix, iy, iz, trunc), _node(bi, bl, ix, iy, iz + 1, trunc),
                 _node(bi, bl, ix, iy + 1, iz, trunc), _node(bi, bl, ix, iy + 1, iz + 1, trunc),
                 _node(bi, bl, ix + 1, iy, iz, trunc), _node(bi, bl, ix + 1, iy, iz + 1, trunc),
                 _node(bi, bl, ix + 1, iy + 1, iz, trunc), _node(bi, bl, ix + 1, iy + 1, iz + 1, trunc),
                 fx, fy, fz, inv_res)


@nb.njit(cache=True, forceinline=True, _nrt=False, fastmath=True)
def trilinear(px, py, pz, origin, inv_res, block_index, blocks, trunc):
    """Distance to the map at a map-frame point and its gradient (m, m/m).

    A distance level (uint16 blocks) interpolates its corners' distances. On a surface level the corners'
    surface-to-node vectors v are interpolated and the distance is |v| (exact on a plane). Where
    the interpolated v changes faster than the point moves (|dv/dp| > 2: two surfaces facing each other meet in
    the cell, whose vectors would cancel), the corners' distances |v| are interpolated instead. With a corner
    FAR, the point is about the truncation away: trunc, no gradient."""
    ux = (px - origin[0]) * inv_res
    uy = (py - origin[1]) * inv_res
    uz = (pz - origin[2]) * inv_res
    fx0, fy0, fz0 = math.floor(ux), math.floor(uy), math.floor(uz)
    ix, iy, iz = int(fx0), int(fy0), int(fz0)
    fx, fy, fz = ux - fx0, uy - fy0, uz - fz0
    B = blocks.shape[1]
    bx, by, bz = ix // B, iy // B, iz // B
    lx, ly, lz = ix - bx * B, iy - by * B, iz - bz * B
    nbx, nby, nbz = block_index.shape
    inner = lx < B - 1 and ly < B - 1 and lz < B - 1 and ix >= 0 and iy >= 0 and iz >= 0
    if blocks.itemsize == 2:  # a distance level (folded at compile time: the dtype is the array's type)
        return _distance_level(block_index, blocks, ix, iy, iz, lx, ly, lz, bx, by, bz, inner, fx, fy, fz, inv_res,
                               trunc)
    if inner and bx < nbx and by < nby and bz < nbz and block_index[bx, by, bz] >= 0:
        # all eight corners in one block (the common case): one index lookup
        blk = blocks[block_index[bx, by, bz]]
        w000 = np.int64(blk[lx, ly, lz])
        w001 = np.int64(blk[lx, ly, lz + 1])
        w010 = np.int64(blk[lx, ly + 1, lz])
        w011 = np.int64(blk[lx, ly + 1, lz + 1])
        w100 = np.int64(blk[lx + 1, ly, lz])
        w101 = np.int64(blk[lx + 1, ly, lz + 1])
        w110 = np.int64(blk[lx + 1, ly + 1, lz])
        w111 = np.int64(blk[lx + 1, ly + 1, lz + 1])
    else:
        w000 = _word(block_index, blocks, ix, iy, iz)
        w001 = _word(block_index, blocks, ix, iy, iz + 1)
        w010 = _word(block_index, blocks, ix, iy + 1, iz)
        w011 = _word(block_index, blocks, ix, iy + 1, iz + 1)
        w100 = _word(block_index, blocks, ix + 1, iy, iz)
        w101 = _word(block_index, blocks, ix + 1, iy, iz + 1)
        w110 = _word(block_index, blocks, ix + 1, iy + 1, iz)
        w111 = _word(block_index, blocks, ix + 1, iy + 1, iz + 1)
    if (w000 | w001 | w010 | w011 | w100 | w101 | w110 | w111) >= (1 << 30):
        return trunc, 0.0, 0.0, 0.0
    step = trunc / Q
    vx, xx, xy, xz = _component(w000, w001, w010, w011, w100, w101, w110, w111, 20, step, fx, fy, fz, inv_res)
    vy, yx, yy, yz = _component(w000, w001, w010, w011, w100, w101, w110, w111, 10, step, fx, fy, fz, inv_res)
    vz, zx, zy, zz = _component(w000, w001, w010, w011, w100, w101, w110, w111, 0, step, fx, fy, fz, inv_res)
    j2 = xx * xx + xy * xy + xz * xz + yx * yx + yy * yy + yz * yz + zx * zx + zy * zy + zz * zz
    if j2 > _CONSISTENT_J2:
        return _lerp(_norm(w000, step), _norm(w001, step), _norm(w010, step), _norm(w011, step),
                     _norm(w100, step), _norm(w101, step), _norm(w110, step), _norm(w111, step), fx, fy, fz, inv_res)
    d = math.sqrt(vx * vx + vy * vy + vz * vz)
    if d == 0.0:
        return 0.0, 0.0, 0.0, 0.0
    inv_d = 1.0 / d  # grad |v| = (dv/dp)^T v / |v|
    return (d, (xx * vx + yx * vy + zx * vz) * inv_d, (xy * vx + yy * vy + zy * vz) * inv_d,
            (xz * vx + yz * vy + zz * vz) * inv_d)


@nb.njit(cache=True)
def distances(points, origin, inv_res, block_index, blocks, trunc):
    """Distances (N,) and gradients (N, 3) at map-frame points (N, 3)."""
    n = points.shape[0]
    d = np.empty(n)
    g = np.empty((n, 3))
    for k in range(n):
        d[k], g[k, 0], g[k, 1], g[k, 2] = trilinear(points[k, 0], points[k, 1], points[k, 2], origin, inv_res,
                                                     block_index, blocks, trunc)
    return d, g


@nb.njit(cache=True, fastmath=True, error_model="numpy")
def _endpoint_sums(points_lidar, weights, R, t, origin, inv_res, block_index, blocks, trunc, sigma, z_hit,
                   c_rand, inlier_d, a):
    """Adds the points to a (29,): H's upper triangle (21), b (6), cost, inliers (see normal_equations)."""
    norm = z_hit / (sigma * math.sqrt(2.0 * math.pi))
    inv_sigma = 1.0 / sigma
    J = np.empty(6)
    for k in range(points_lidar.shape[0]):
        lx, ly, lz = points_lidar[k, 0], points_lidar[k, 1], points_lidar[k, 2]
        px = R[0, 0] * lx + R[0, 1] * ly + R[0, 2] * lz + t[0]
        py = R[1, 0] * lx + R[1, 1] * ly + R[1, 2] * lz + t[1]
        pz = R[2, 0] * lx + R[2, 1] * ly + R[2, 2] * lz + t[2]
        d, gx, gy, gz = trilinear(px, py, pz, origin, inv_res, block_index, blocks, trunc)
        r = d * inv_sigma
        hit = norm * math.exp(-0.5 * r * r)
        a[27] -= weights[k] * math.log(hit + c_rand)
        if d < inlier_d:
            a[28] += 1.0
        w = weights[k] * hit / (hit + c_rand)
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


@nb.njit(cache=True, fastmath=True, parallel=True)
def _threaded_sums(points_lidar, weights, R, t, origin, inv_res, block_index, blocks, trunc, sigma, z_hit,
                   c_rand, inlier_d, chunks):
    """The sums of `chunks` contiguous runs of the points (chunks, 29), the runs on numba's threads."""
    n = points_lidar.shape[0]
    acc = np.zeros((chunks, 29))
    for c in nb.prange(chunks):
        lo, hi = c * n // chunks, (c + 1) * n // chunks
        _endpoint_sums(points_lidar[lo:hi], weights[lo:hi], R, t, origin, inv_res, block_index, blocks, trunc,
                       sigma, z_hit, c_rand, inlier_d, acc[c])
    return acc


@nb.njit(cache=True, fastmath=True)
def normal_equations(points_lidar, weights, R, t, origin, inv_res, block_index, blocks, trunc,
                     sigma, z_hit, c_rand, inlier_d, H, b, chunks):
    """Endpoint-model cost -sum v_k log(z_hit N(d_k; sigma) + c_rand) at T = [R | t], with the IRLS normal equations.

    Fills H (6, 6) = sum w J^T J and b (6,) = sum w J^T r, r = d / sigma, w the hit responsibility, J the
    derivative of r by the right perturbation (rx, ry, rz, x, y, z); v_k the per-point weights (N,).
    With `chunks` > 1 the points are summed in that many contiguous runs on numba's threads, then the runs in
    order (a result depends on `chunks`, not on the threads); 1 sums them on the calling thread with no
    parallel region (whose barrier stalls when the cores are busy elsewhere). Returns (cost, inliers within
    inlier_d).
    """
    if chunks > 1:
        acc = _threaded_sums(points_lidar, weights, R, t, origin, inv_res, block_index, blocks, trunc, sigma,
                             z_hit, c_rand, inlier_d, chunks)
        total = np.zeros(29)
        for c in range(chunks):
            total += acc[c]
    else:
        total = np.zeros(29)
        _endpoint_sums(points_lidar, weights, R, t, origin, inv_res, block_index, blocks, trunc, sigma, z_hit,
                       c_rand, inlier_d, total)
    u = 0
    for i in range(6):
        b[i] = total[21 + i]
        for j in range(i, 6):
            H[i, j] = total[u]
            H[j, i] = total[u]
            u += 1
    return total[27], int(total[28])


@nb.njit(cache=True, fastmath=True, parallel=False)
def scores(points_lidar, Rs, ts, origin, inv_res, block_index, blocks, trunc, sigma, z_hit, c_rand):
    """Log-likelihood sum_k log(z_hit N(d_k; sigma) + c_rand) of one scan at each of K poses (Rs (K,3,3), ts (K,3))."""
    K = Rs.shape[0]
    out = np.empty(K)
    norm = z_hit / (sigma * math.sqrt(2.0 * math.pi))
    for q in range(K):
        R = Rs[q]
        t = ts[q]
        s = 0.0
        for k in range(points_lidar.shape[0]):
            lx, ly, lz = points_lidar[k, 0], points_lidar[k, 1], points_lidar[k, 2]
            px = R[0, 0] * lx + R[0, 1] * ly + R[0, 2] * lz + t[0]
            py = R[1, 0] * lx + R[1, 1] * ly + R[1, 2] * lz + t[1]
            pz = R[2, 0] * lx + R[2, 1] * ly + R[2, 2] * lz + t[2]
            d = trilinear(px, py, pz, origin, inv_res, block_index, blocks, trunc)[0]
            s += math.log(norm * math.exp(-0.5 * (d / sigma) ** 2) + c_rand)
        out[q] = s
    return out


@nb.njit(cache=True)
def levenberg_marquardt(points_lidar, weights, T, origin, inv_res, block_index, blocks, trunc, sigma, z_hit,
                        c_rand, inlier_d, max_iterations, lambda_init, min_step, chunks):
    """LM on SE(3) at one level from T (4, 4): steps T <- T Exp(delta), (H + lambda diag H) delta = -b.

    Returns (T, cost, inliers, H, converged, iterations); converged when a step, taken or not, is below min_step,
    or no damping finds a step downhill.
    """
    H, b = np.empty((6, 6)), np.empty(6)
    H_new, b_new = np.empty((6, 6)), np.empty(6)
    cost, inliers = normal_equations(points_lidar, weights, T[:3, :3].copy(), T[:3, 3].copy(), origin, inv_res,
                                     block_index, blocks, trunc, sigma, z_hit, c_rand, inlier_d, H, b, chunks)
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
        cost_new, inliers_new = normal_equations(points_lidar, weights, T_new[:3, :3].copy(), T_new[:3, 3].copy(),
                                                 origin, inv_res, block_index, blocks, trunc, sigma, z_hit,
                                                 c_rand, inlier_d, H_new, b_new, chunks)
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
    return T, cost, inliers, H, converged, it
