"""The sparse field's lookup, compiled (numba): a distance level's trilinear distance to the nearest map point, and
a surface level's exact distance to the nearest of the surfaces its nodes name (`field.py`). Plain array
arguments only, so tests can call them directly.

The helpers are `forceinline` (LLVM inlines them into each caller), not `inline="always"` (numba inlines its own
IR, re-running its front end at every call site: several times the compile time, the matcher as fast;
docs/design.md). Those that take the field's arrays are `_nrt=False`: they allocate nothing, and numba would
otherwise count references to those arrays at every lookup.
"""

import math

import numba as nb
import numpy as np

from .surface import LINE, PLANE

FAR = np.uint32(0xFFFFFFFF)  # a node with no surface within the truncation


@nb.njit(cache=True, forceinline=True, _nrt=False)
def _node(block_index, blocks, ix, iy, iz, trunc):
    """The uint16 distance (m) stored at grid node (ix, iy, iz) of a distance level, or `trunc` outside every
    stored block."""
    w = _word(block_index, blocks, ix, iy, iz)
    return trunc if w == np.int64(FAR) else w * (trunc / 65535.0)


@nb.njit(cache=True, forceinline=True, _nrt=False)
def _word(block_index, blocks, ix, iy, iz):
    """The word at grid node (ix, iy, iz) (a distance, or a surface's index), or FAR outside every stored block."""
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
def surface_vector(wx, wy, wz, kind, ax, ay, az, radius):
    """The vector to w = p - a (m) from the surface a map point at a stands for: from its plane (normal a) or line
    (direction a) within `radius` of the point along it, else from the point itself."""
    if kind == PLANE:
        s = wx * ax + wy * ay + wz * az  # across: kept; along the plane: only what lies beyond the radius
        tx, ty, tz = wx - s * ax, wy - s * ay, wz - s * az
        t2 = tx * tx + ty * ty + tz * tz
        if t2 <= radius * radius:
            return s * ax, s * ay, s * az
        f = 1.0 - radius / math.sqrt(t2)
        return s * ax + f * tx, s * ay + f * ty, s * az + f * tz
    if kind == LINE:
        s = wx * ax + wy * ay + wz * az  # along the line: only what lies beyond the radius
        f = max(0.0, 1.0 - radius / abs(s)) if s != 0.0 else 0.0
        return wx - (1.0 - f) * s * ax, wy - (1.0 - f) * s * ay, wz - (1.0 - f) * s * az
    return wx, wy, wz


@nb.njit(cache=True, forceinline=True, _nrt=False, fastmath=True)
def _distance_level(block_index, blocks, ix, iy, iz, fx, fy, fz, inv_res, trunc):
    """lookup on a distance level: the eight corners' uint16 distances, interpolated."""
    B = blocks.shape[1]
    bx, by, bz = ix // B, iy // B, iz // B
    lx, ly, lz = ix - bx * B, iy - by * B, iz - bz * B
    nbx, nby, nbz = block_index.shape
    inner = lx < B - 1 and ly < B - 1 and lz < B - 1 and ix >= 0 and iy >= 0 and iz >= 0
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
def _nearest_surface(qx, qy, qz, block_index, blocks, ix, iy, iz, trunc, surfaces, radius):
    """Of the surfaces the eight corners of cell (ix, iy, iz) name, the index of the one nearest to the point q
    (relative to the level's origin), or -1 where none is within the truncation."""
    B = blocks.shape[1]
    bx, by, bz = ix // B, iy // B, iz // B
    lx, ly, lz = ix - bx * B, iy - by * B, iz - bz * B
    nbx, nby, nbz = block_index.shape
    if (lx < B - 1 and ly < B - 1 and lz < B - 1 and ix >= 0 and iy >= 0 and iz >= 0 and bx < nbx and by < nby
            and bz < nbz and block_index[bx, by, bz] >= 0):
        blk = blocks[block_index[bx, by, bz]]  # all eight corners in one block (the common case)
        words = (np.int64(blk[lx, ly, lz]), np.int64(blk[lx, ly, lz + 1]), np.int64(blk[lx, ly + 1, lz]),
                 np.int64(blk[lx, ly + 1, lz + 1]), np.int64(blk[lx + 1, ly, lz]), np.int64(blk[lx + 1, ly, lz + 1]),
                 np.int64(blk[lx + 1, ly + 1, lz]), np.int64(blk[lx + 1, ly + 1, lz + 1]))
    else:
        bi, bl = block_index, blocks
        words = (_word(bi, bl, ix, iy, iz), _word(bi, bl, ix, iy, iz + 1), _word(bi, bl, ix, iy + 1, iz),
                 _word(bi, bl, ix, iy + 1, iz + 1), _word(bi, bl, ix + 1, iy, iz), _word(bi, bl, ix + 1, iy, iz + 1),
                 _word(bi, bl, ix + 1, iy + 1, iz), _word(bi, bl, ix + 1, iy + 1, iz + 1))
    best, found, last = trunc * trunc, np.int64(-1), np.int64(-1)
    for c in range(8):
        k = words[c]
        if k == np.int64(FAR) or k == last or k == found:  # neighbouring corners mostly name the same surface
            continue
        last = k
        kind = int(surfaces[k, 6])
        vx, vy, vz = surface_vector(qx - surfaces[k, 0], qy - surfaces[k, 1], qz - surfaces[k, 2], kind,
                                    surfaces[k, 3], surfaces[k, 4], surfaces[k, 5], radius)
        e = vx * vx + vy * vy + vz * vz
        if e < best:
            best, found = e, k
    return found


@nb.njit(cache=True, forceinline=True, _nrt=False, fastmath=True)
def at_surface(qx, qy, qz, k, surfaces, radius, trunc):
    """(d, gx, gy, gz, kind, spread): the distance from surface k to the point q (relative to the level's origin),
    its gradient, the surface's shape and spread (`surface_shapes`); trunc and no gradient for k = -1 or beyond."""
    if k < 0:
        return trunc, 0.0, 0.0, 0.0, np.int64(-1), 0.0
    vx, vy, vz = surface_vector(qx - surfaces[k, 0], qy - surfaces[k, 1], qz - surfaces[k, 2], int(surfaces[k, 6]),
                                surfaces[k, 3], surfaces[k, 4], surfaces[k, 5], radius)
    kind, spread = np.int64(surfaces[k, 6]), float(surfaces[k, 7])
    d = math.sqrt(vx * vx + vy * vy + vz * vz)
    if d >= trunc:
        return trunc, 0.0, 0.0, 0.0, kind, spread
    if d == 0.0:
        return 0.0, 0.0, 0.0, 0.0, kind, spread
    return d, vx / d, vy / d, vz / d, kind, spread


@nb.njit(cache=True, forceinline=True, _nrt=False, fastmath=True)
def surface_index(px, py, pz, origin, inv_res, block_index, blocks, trunc, surfaces, radius):
    """The index of the surface a map-frame point is measured to on a surface level (`lookup`), or -1."""
    ux = (px - origin[0]) * inv_res
    uy = (py - origin[1]) * inv_res
    uz = (pz - origin[2]) * inv_res
    return _nearest_surface(px - origin[0], py - origin[1], pz - origin[2], block_index, blocks,
                            int(math.floor(ux)), int(math.floor(uy)), int(math.floor(uz)), trunc, surfaces, radius)


@nb.njit(cache=True, forceinline=True, _nrt=False, fastmath=True)
def lookup(px, py, pz, origin, inv_res, block_index, blocks, trunc, surfaces, radius):
    """Distance to the map at a map-frame point, its gradient (m, m/m), the shape of the surface it is measured to
    (POINT, LINE, PLANE; -1 on a distance level or where nothing is within the truncation: trunc, no gradient) and
    that surface's spread (0 on a distance level).

    A distance level (uint16 blocks) interpolates its corners' distances to the nearest map point. On a surface
    level each node names the map point whose surface (`surface_vector`) is nearest to it, and the distance is to
    the nearest of the cell's corners' surfaces, measured at the point itself: exact on a plane, a line or a point,
    wherever the nodes lie."""
    if blocks.itemsize == 2:  # a distance level (folded at compile time: the dtype is the array's type)
        ux = (px - origin[0]) * inv_res
        uy = (py - origin[1]) * inv_res
        uz = (pz - origin[2]) * inv_res
        fx0, fy0, fz0 = math.floor(ux), math.floor(uy), math.floor(uz)
        d, gx, gy, gz = _distance_level(block_index, blocks, int(fx0), int(fy0), int(fz0), ux - fx0, uy - fy0,
                                        uz - fz0, inv_res, trunc)
        return d, gx, gy, gz, np.int64(-1), 0.0
    k = surface_index(px, py, pz, origin, inv_res, block_index, blocks, trunc, surfaces, radius)
    return at_surface(px - origin[0], py - origin[1], pz - origin[2], k, surfaces, radius, trunc)


@nb.njit(cache=True, forceinline=True, _nrt=False, fastmath=True)
def level_distance(px, py, pz, origin, inv_res, block_index, blocks, trunc):
    """The distance (m) at a map-frame point on a distance level (uint16 blocks), interpolated."""
    ux = (px - origin[0]) * inv_res
    uy = (py - origin[1]) * inv_res
    uz = (pz - origin[2]) * inv_res
    fx0, fy0, fz0 = math.floor(ux), math.floor(uy), math.floor(uz)
    return _distance_level(block_index, blocks, int(fx0), int(fy0), int(fz0), ux - fx0, uy - fy0, uz - fz0, inv_res,
                           trunc)[0]


@nb.njit(cache=True, forceinline=True, _nrt=False, fastmath=True)
def trilinear(px, py, pz, origin, inv_res, block_index, blocks, trunc, surfaces, radius):
    """Distance to the map at a map-frame point and its gradient (m, m/m): `lookup` without the shape."""
    d, gx, gy, gz, _, _ = lookup(px, py, pz, origin, inv_res, block_index, blocks, trunc, surfaces, radius)
    return d, gx, gy, gz


@nb.njit(cache=True)
def distances(points, origin, inv_res, block_index, blocks, trunc, surfaces, radius):
    """Distances (N,) and gradients (N, 3) at map-frame points (N, 3)."""
    n = points.shape[0]
    d = np.empty(n)
    g = np.empty((n, 3))
    for k in range(n):
        d[k], g[k, 0], g[k, 1], g[k, 2] = trilinear(points[k, 0], points[k, 1], points[k, 2], origin, inv_res,
                                                     block_index, blocks, trunc, surfaces, radius)
    return d, g
