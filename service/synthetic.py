"""Synthetic data for `fieldloc demo`: a small street world and a simulated 64-beam lidar (ray casting).

The street is L-shaped: street A runs along +x on the line y = 0, street B along +y on the line x = 52;
the centreline bends left between them on an arc of radius 12 m (about 119 m in all). Poses are 4x4 float64
T_world_lidar; the lidar frame is x forward, y left, z up; scans are (N,3) float32 in the lidar frame.
"""

import numpy as np

from fieldloc.matching.o3d import o3d

LIDAR_HEIGHT = 1.73  # m above the ground
_L1 = 40.0  # straight along +x from (0, 0)
_R = 12.0  # bend radius (left turn of 90 deg), centre (_L1, _R)
_L2 = 60.0  # straight along +y from (_L1 + _R, _R)
_CORNER_X = _L1 + _R  # street B runs along x = 52
STREET_LENGTH = _L1 + 0.5 * np.pi * _R + _L2
_PATH_START = 5.0  # arc length of the first pose

# the 12 triangles of the unit box whose corners are indexed by bits (x, y, z) -> x + 2y + 4z
_BOX_TRIS = np.array(
    [[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
     [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]],
    dtype=np.int64,
)  # fmt: skip
_BOX_CORNERS = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], dtype=np.float64) - 0.5


def _box(center_xy, size, yaw: float = 0.0, z0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (8,3) and triangles (12,3) of a box of size (sx, sy, sz) standing on z = z0, rotated by yaw."""
    c, s = np.cos(yaw), np.sin(yaw)
    v = _BOX_CORNERS * np.asarray(size, dtype=np.float64)
    x = c * v[:, 0] - s * v[:, 1] + center_xy[0]
    y = s * v[:, 0] + c * v[:, 1] + center_xy[1]
    z = v[:, 2] + 0.5 * size[2] + z0
    return np.stack([x, y, z], axis=1), _BOX_TRIS


def _mesh(parts: list[tuple[np.ndarray, np.ndarray]]) -> "o3d.t.geometry.TriangleMesh":
    """One tensor TriangleMesh (float32 vertices, int32 triangles) from a list of (vertices, triangles)."""
    verts, tris, n = [], [], 0
    for v, t in parts:
        verts.append(v)
        tris.append(t + n)
        n += len(v)
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(np.concatenate(verts).astype(np.float32))
    mesh.triangle.indices = o3d.core.Tensor(np.concatenate(tris).astype(np.int32))
    return mesh


def _ground(x0: float, x1: float, y0: float, y1: float) -> tuple[np.ndarray, np.ndarray]:
    v = np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x0, y1, 0.0], [x1, y1, 0.0]])
    return v, np.array([[0, 1, 2], [1, 3, 2]])


def ground_mesh(x0: float, x1: float, y0: float, y1: float) -> "o3d.t.geometry.TriangleMesh":
    """A flat ground rectangle [x0, x1] x [y0, y1] at z = 0 (two triangles)."""
    return _mesh([_ground(x0, x1, y0, y1)])


def _street_side(rng, origin, direction, side: float, u0: float, u1: float) -> list:
    """Buildings along a straight street from u0 to u1 (metres along `direction` from `origin`) on one side.

    side = +1 is left of the direction of travel, -1 right. Setbacks, lengths, depths, heights and gaps are random.
    """
    d = np.asarray(direction, dtype=np.float64)
    n = side * np.array([-d[1], d[0]])  # unit normal pointing away from the street
    yaw = float(np.arctan2(d[1], d[0]))
    parts, u = [], u0
    while u < u1:
        length = min(rng.uniform(7.0, 22.0), u1 - u)
        if length > 3.0:
            setback, depth, height = rng.uniform(6.5, 10.5), rng.uniform(8.0, 14.0), rng.uniform(5.0, 22.0)
            c = np.asarray(origin) + (u + 0.5 * length) * d + (setback + 0.5 * depth) * n
            parts.append(_box(c, (length, depth, height), yaw))
        u += length + (rng.uniform(3.0, 9.0) if rng.random() < 0.35 else 0.0)  # sometimes a gap (alley)
    return parts


def street_world(seed: int = 0) -> "o3d.t.geometry.TriangleMesh":
    """The street world as one tensor TriangleMesh: ground, facades with gaps, poles and parked cars.

    An L-shaped street (about 120 m of centreline, one 90 deg left bend); the layout is randomised by seed.
    """
    rng = np.random.default_rng(seed)
    ex, ey = np.array([1.0, 0.0]), np.array([0.0, 1.0])
    a0, b0 = np.array([0.0, 0.0]), np.array([_CORNER_X, 0.0])  # street A along y = 0, street B along x = 52
    y_end = _R + _L2
    parts = [_ground(-60.0, 140.0, -70.0, y_end + 60.0)]
    # facades: street A left side stops before street B (inner corner); the right side of B closes street A's end
    parts += _street_side(rng, a0, ex, +1.0, -25.0, _CORNER_X - 7.0)
    parts += _street_side(rng, a0, ex, -1.0, -25.0, _CORNER_X - 5.0)
    parts += _street_side(rng, b0, ey, +1.0, 7.0, y_end + 15.0)
    parts += _street_side(rng, b0, ey, -1.0, -25.0, y_end + 15.0)
    # poles on the sidewalks (straight parts only, clear of the bend)
    for origin, d, u0, u1 in ((a0, ex, -20.0, _L1 - 2.0), (b0, ey, _R + 4.0, y_end + 10.0)):
        normal = np.array([-d[1], d[0]])
        for side in (1.0, -1.0):
            u = u0 + rng.uniform(0.0, 6.0)
            while u < u1:
                c = origin + u * d + side * rng.uniform(5.0, 5.8) * normal
                w = rng.uniform(0.2, 0.35)
                parts.append(_box(c, (w, w, rng.uniform(4.5, 8.0)), rng.uniform(0.0, np.pi)))
                u += rng.uniform(8.0, 16.0)
    # parked cars along the kerbs
    for origin, d, u0, u1, count in ((a0, ex, -15.0, _L1 - 8.0, 4), (b0, ey, _R + 10.0, y_end, 4)):
        normal = np.array([-d[1], d[0]])
        for u in np.sort(rng.uniform(u0, u1, size=count)):
            side = rng.choice([-1.0, 1.0])
            c = origin + u * d + side * rng.uniform(3.3, 3.9) * normal
            size = (rng.uniform(3.9, 4.8), rng.uniform(1.7, 1.95), rng.uniform(1.4, 1.9))
            parts.append(_box(c, size, float(np.arctan2(d[1], d[0])) + rng.normal(0.0, 0.03), z0=0.15))
    return _mesh(parts)


def raycasting_scene(mesh: "o3d.t.geometry.TriangleMesh") -> "o3d.t.geometry.RaycastingScene":
    """A RaycastingScene holding `mesh` (tensor or legacy TriangleMesh)."""
    if isinstance(mesh, o3d.geometry.TriangleMesh):
        mesh = o3d.t.geometry.TriangleMesh.from_legacy(mesh)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    return scene


def _centreline(s: float) -> tuple[float, float, float]:
    """(x, y, yaw) of the street centreline at arc length s."""
    if s <= _L1:
        return s, 0.0, 0.0
    if s <= _L1 + 0.5 * np.pi * _R:
        phi = (s - _L1) / _R
        return _L1 + _R * np.sin(phi), _R * (1.0 - np.cos(phi)), phi
    return _CORNER_X, _R + (s - _L1 - 0.5 * np.pi * _R), 0.5 * np.pi


def street_path(n_scans: int = 40, spacing: float = 1.5) -> list[np.ndarray]:
    """Ground-truth T_world_lidar poses every `spacing` m of arc length along the centreline, through the bend.

    The lidar is 1.73 m above the ground and heads along the street. Raises ValueError past the street's end.
    """
    end = _PATH_START + (n_scans - 1) * spacing
    if end > STREET_LENGTH:
        raise ValueError(f"path of {end:.1f} m exceeds the street ({STREET_LENGTH:.1f} m)")
    poses = []
    for i in range(n_scans):
        x, y, yaw = _centreline(_PATH_START + i * spacing)
        T = np.eye(4)
        c, s = np.cos(yaw), np.sin(yaw)
        T[:2, :2] = [[c, -s], [s, c]]
        T[:3, 3] = [x, y, LIDAR_HEIGHT]
        poses.append(T)
    return poses


def hdl64_elevations(beams: int = 64) -> np.ndarray:
    """Beam elevations (deg, descending) like the HDL-64E: upper block +2..-8.33, sparser lower block -8.83..-24.8."""
    if beams < 4:
        return np.linspace(2.0, -24.8, beams)
    upper = beams // 2
    return np.concatenate([np.linspace(2.0, -8.33, upper), np.linspace(-8.83, -24.8, beams - upper)])


def ray_directions(beams: int = 64, azimuth_steps: int = 1024) -> np.ndarray:
    """Unit ray directions (beams * azimuth_steps, 3) in the lidar frame, beam-major, azimuth 0 = forward (+x)."""
    el = np.deg2rad(hdl64_elevations(beams))[:, None]
    az = (2.0 * np.pi / azimuth_steps) * np.arange(azimuth_steps)[None, :]
    d = np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), axis=-1)
    return d.reshape(-1, 3)


def simulate_scan(
    scene: "o3d.t.geometry.RaycastingScene",
    T_world_lidar: np.ndarray,
    beams: int = 64,
    azimuth_steps: int = 1024,
    max_range: float = 80.0,
    noise_sigma: float = 0.02,
    rng: np.random.Generator | int | None = None,
) -> np.ndarray:
    """Cast one lidar sweep from T_world_lidar; (N,3) float32 hits in the lidar frame with Gaussian range noise.

    Rays that miss or reach beyond max_range are dropped. rng: a Generator or seed (None: fresh entropy).
    """
    d_lidar = ray_directions(beams, azimuth_steps)
    T = np.asarray(T_world_lidar, dtype=np.float64)
    rays = np.empty((len(d_lidar), 6), dtype=np.float32)
    rays[:, :3] = T[:3, 3]
    R = T[:3, :3]
    rays[:, 3:] = d_lidar[:, :1] * R[:, 0] + d_lidar[:, 1:2] * R[:, 1] + d_lidar[:, 2:] * R[:, 2]  # R @ d, no BLAS
    t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
    keep = np.isfinite(t_hit) & (t_hit <= max_range)
    r = t_hit[keep]
    if noise_sigma > 0.0:
        r = r + np.random.default_rng(rng).normal(0.0, noise_sigma, size=r.shape)
    return (d_lidar[keep] * r[:, None]).astype(np.float32)


def simulate_dataset(n_scans: int = 40, seed: int = 0) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(scans, T_world_lidar poses) of a drive down street_world(seed); deterministic for the seed."""
    scene = raycasting_scene(street_world(seed))
    poses = street_path(n_scans)
    rng = np.random.default_rng([seed, 1])
    return [simulate_scan(scene, T, rng=rng) for T in poses], poses
