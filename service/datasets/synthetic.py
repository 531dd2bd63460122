"""Synthetic data for `fieldloc demo` and `fieldloc simulate`: a street world and a simulated 64-beam lidar (ray
casting).

The street's centreline is a chain of straight pieces joined by circular bends. It starts as the demo's L: 80 m
along +x on the line y = 0 (from x = -40; the first pose is at x = 5), a 90 deg left bend of radius 12 m, then a
straight along +y on the line x = 52 whose middle climbs or descends a few percent (a trapezoidal grade profile, its
vertical curves 10 m long); after it, bends of 50-90 deg (radius 10-25 m) alternate with straights of 35-70 m, all
drawn from the seed, the heading staying within [0, 90] deg so the street never meets itself. The world is built
along it for as long as the path asks (at least the 200 m of `fieldloc simulate`'s defaults, so the demo and the
default simulation drive through the same world): road and kerbs (a 0.12-0.15 m step at 4.9 m from the
centreline), sidewalks and ground out to 30 m, facades with alleys (some a few degrees off the street's line),
lamp poles, parked cars (pitched with the road), trees and bushes of many small randomly oriented triangles.
`yaw` rotates the world and the path about z, so nothing need be axis-aligned.

Poses are 4x4 float64 T_world_lidar; the lidar frame is x forward along the street, y left, z up, pitched with the
road and 1.73 m above its surface (along the lidar's z); scans are (N,3) float32 in the lidar frame.
"""

import numpy as np

from fieldloc.matching.o3d import o3d

LIDAR_HEIGHT = 1.73  # m above the road surface
_L1 = 40.0  # straight along +x from (0, 0) to the first bend
_R = 12.0  # first bend radius (left turn of 90 deg), centre (_L1, _R)
_CORNER_X = _L1 + _R  # the second straight runs along x = 52
_BACK = 40.0  # the street starts this far behind the origin
_PATH_START = 5.0  # arc length of the first pose
_ROAD = 4.9  # half-width of the road: the kerb line, m from the centreline
_GROUND = 30.0  # sidewalks and ground reach this far from the centreline
_SLOPE_MARGIN = 28.0  # flat road before and after the slope on its straight
_VERTICAL_CURVE = 10.0  # length of each grade transition
_BEYOND = 45.0  # the world runs on this far past the last pose
DEFAULT_PATH_LENGTH = 99 * 2.0  # `fieldloc simulate`'s default: 100 scans 2 m apart; every world is at least this long

# the 12 triangles of the unit box whose corners are indexed by bits (x, y, z) -> x + 2y + 4z
_BOX_TRIS = np.array(
    [[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
     [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]],
    dtype=np.int64,
)  # fmt: skip
_BOX_CORNERS = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], dtype=np.float64) - 0.5


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_y(pitch: float) -> np.ndarray:
    c, s = np.cos(pitch), np.sin(pitch)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _box(center_xy, size, yaw: float = 0.0, z0: float = 0.0, pitch: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (8,3) and triangles (12,3) of a box of size (sx, sy, sz) standing on z = z0, rotated by yaw (and
    pitched about its own y axis through the middle of its base: positive pitch puts its +x end down)."""
    v = _BOX_CORNERS * np.asarray(size, dtype=np.float64) + [0.0, 0.0, 0.5 * size[2]]
    v = v @ (_rot_z(yaw) @ _rot_y(pitch)).T + [center_xy[0], center_xy[1], z0]
    return v, _BOX_TRIS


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


def _blob(rng, center, radii, count: int, leaf: float) -> tuple[np.ndarray, np.ndarray]:
    """Vegetation: `count` small randomly oriented triangles (about `leaf` m across) filling an ellipsoid."""
    u = rng.normal(size=(count, 3))
    u *= (rng.uniform(0.0, 1.0, count) ** (1.0 / 3.0) / np.linalg.norm(u, axis=1))[:, None]
    c = np.asarray(center, dtype=np.float64) + u * np.asarray(radii, dtype=np.float64)
    v = c[:, None, :] + rng.normal(0.0, 0.6 * leaf, size=(count, 3, 3))
    return v.reshape(-1, 3), np.arange(3 * count).reshape(count, 3)


class Street:
    """The centreline: pieces of constant curvature (0 for a straight) chained from (-_BACK, 0) heading +x, with a
    grade profile; arc length s (metres, horizontal) is 0 at the origin. Built from the seed as far as `length`."""

    def __init__(self, seed: int = 0, length: float = DEFAULT_PATH_LENGTH):
        rng = np.random.default_rng([seed, 2])
        end = _PATH_START + max(length, DEFAULT_PATH_LENGTH) + _BEYOND
        self.slope_len = rng.uniform(40.0, 70.0)
        self.grade = rng.choice([-1.0, 1.0]) * rng.uniform(0.03, 0.06)
        self.kerb = rng.uniform(0.12, 0.15)
        specs = [(_BACK + _L1, 0.0), (0.5 * np.pi * _R, 1.0 / _R), (2 * _SLOPE_MARGIN + self.slope_len, 0.0)]
        heading = 0.5 * np.pi
        total = sum(n for n, _ in specs) - _BACK
        while total < end:
            target = np.deg2rad(rng.uniform(0.0, 20.0) if heading >= 0.25 * np.pi else rng.uniform(70.0, 90.0))
            radius = rng.uniform(10.0, 25.0)
            turn = target - heading
            specs += [(abs(turn) * radius, np.sign(turn) / radius), (rng.uniform(35.0, 70.0), 0.0)]
            heading, total = target, total + abs(turn) * radius + specs[-1][0]
        s0, p, h, pieces = -_BACK, np.array([-_BACK, 0.0]), 0.0, []
        for n, k in specs:
            pieces.append((s0, n, p, h, k))
            x, y, h = self._local(n, p, h, k)
            s0, p = s0 + n, np.array([x, y])
        self.pieces = pieces
        self.end = s0
        self.slope_start = pieces[2][0] + _SLOPE_MARGIN  # arc length where the grade begins

    @staticmethod
    def _local(t, p, h, k):
        t = np.asarray(t, dtype=np.float64)
        if k == 0.0:
            return p[0] + t * np.cos(h), p[1] + t * np.sin(h), np.full_like(t, h)
        hh = h + k * t
        return p[0] + (np.sin(hh) - np.sin(h)) / k, p[1] - (np.cos(hh) - np.cos(h)) / k, hh

    def at(self, s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, heading) of the centreline at arc lengths s (array-like)."""
        s = np.atleast_1d(np.asarray(s, dtype=np.float64))
        x, y, h = np.empty_like(s), np.empty_like(s), np.empty_like(s)
        starts = np.array([q[0] for q in self.pieces])
        idx = np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(self.pieces) - 1)
        for i in np.unique(idx):
            m = idx == i
            s0, _, p, h0, k = self.pieces[i]
            x[m], y[m], h[m] = self._local(s[m] - s0, p, h0, k)
        return x, y, h

    def _ramps(self, s):
        a, b = self.slope_start, self.slope_start + self.slope_len - _VERTICAL_CURVE
        return (np.asarray(s, dtype=np.float64) - a) / _VERTICAL_CURVE, (np.asarray(s, dtype=np.float64) - b) / _VERTICAL_CURVE

    def z(self, s) -> np.ndarray:
        """Height of the road surface on the centreline (the cross-section is level)."""
        def integral(u):  # of the unit ramp clip(u, 0, 1)
            return np.where(u <= 0.0, 0.0, np.where(u <= 1.0, 0.5 * u * u, u - 0.5))
        u0, u1 = self._ramps(s)
        return self.grade * _VERTICAL_CURVE * (integral(u0) - integral(u1))

    def slope(self, s) -> np.ndarray:
        """dz/ds of the road along the centreline."""
        u0, u1 = self._ramps(s)
        return self.grade * (np.clip(u0, 0.0, 1.0) - np.clip(u1, 0.0, 1.0))

    def samples(self, step: float = 0.5) -> np.ndarray:
        """(M, 2) centreline points every `step` m: what clearances are checked against."""
        x, y, _ = self.at(np.arange(-_BACK, self.end, step))
        return np.stack([x, y], axis=1)


def _ribbon(street: Street, s: np.ndarray, d0: float, d1: float, h0: float, h1: float) -> tuple[np.ndarray, np.ndarray]:
    """A strip along the centreline samples s between lateral offsets d0 and d1 (left positive), at heights h0 and h1
    above the road's centreline height."""
    x, y, hd = street.at(s)
    n = np.stack([-np.sin(hd), np.cos(hd)], axis=1)
    c, z = np.stack([x, y], axis=1), street.z(s)
    a = np.c_[c + d0 * n, z + h0]
    b = np.c_[c + d1 * n, z + h1]
    v = np.stack([a, b], axis=1).reshape(-1, 3)  # a0 b0 a1 b1 ...
    i = 2 * np.arange(len(s) - 1)[:, None]
    t = np.concatenate([i + [0, 2, 1], i + [1, 2, 3]])
    return v, t


def _ground_parts(street: Street) -> list:
    """Road, kerb faces, sidewalks and ground for every piece; on a bend the inner side stops at the bend's centre."""
    parts, k = [], street.kerb
    for s0, n, _, _, curv in street.pieces:
        step = 0.5 if s0 <= street.slope_start < s0 + n else 1.0
        s = np.linspace(s0, s0 + n, max(2, int(np.ceil(n / step)) + 1))
        left = min(_GROUND, 1.0 / curv) if curv > 0 else _GROUND
        right = min(_GROUND, -1.0 / curv) if curv < 0 else _GROUND
        parts += [_ribbon(street, s, -_ROAD, _ROAD, 0.0, 0.0),
                  _ribbon(street, s, _ROAD, _ROAD, 0.0, k), _ribbon(street, s, -_ROAD, -_ROAD, k, 0.0),
                  _ribbon(street, s, _ROAD, left, k, k), _ribbon(street, s, -right, -_ROAD, k, k)]
    return parts


def _frame(street: Street, index: int, u: float, d: float) -> tuple[np.ndarray, float, float]:
    """(xy, heading, road height) of the point d m left of straight piece `index`'s line, u m along it from its start
    (u may run past its ends: the line continues; the height is the nearest end's)."""
    s0, n, p, h, _ = street.pieces[index]
    x, y, _ = Street._local(u, p, h, 0.0)
    return (np.array([float(x) - d * np.sin(h), float(y) + d * np.cos(h)]), h,
            float(street.z(s0 + np.clip(u, 0.0, n))))


def _clear(center_xy, half_xy, yaw: float, tree, samples: np.ndarray, clearance: float) -> bool:
    """Whether a rectangle footprint keeps `clearance` m from every centreline sample."""
    near = tree.query_ball_point(center_xy, float(np.hypot(*half_xy)) + clearance)
    if not near:
        return True
    q = (samples[near] - center_xy) @ _rot_z(yaw)[:2, :2]  # into the box frame
    gap = np.hypot(np.maximum(np.abs(q[:, 0]) - half_xy[0], 0.0), np.maximum(np.abs(q[:, 1]) - half_xy[1], 0.0))
    return bool(gap.min() >= clearance)


def street_world(seed: int = 0, length: float = DEFAULT_PATH_LENGTH, yaw: float = 0.0) -> "o3d.t.geometry.TriangleMesh":
    """The street world as one tensor TriangleMesh, long enough for a path of `length` m from the first pose:
    road, kerbs, sidewalks and ground, facades with alleys, lamp poles, parked cars, trees and bushes. The layout is
    randomised by seed; `yaw` (rad) rotates it all about z."""
    from scipy.spatial import cKDTree

    street = Street(seed, length)
    samples = street.samples()
    tree = cKDTree(samples)

    def clear(c, half, h, margin):  # a footprint clear of every piece's road and sidewalks
        return _clear(c, half, h, tree, samples, margin)

    parts = _ground_parts(street)
    for index, (_, _, _, _, curv) in enumerate(street.pieces):
        if curv != 0.0:
            continue
        rng = np.random.default_rng([seed, 3, index])  # one stream a piece, drawn in this order
        for side in (1.0, -1.0):
            parts += _facades(street, index, side, rng, clear)
            parts += _poles(street, index, side, rng, clear)
            parts += _plants(street, index, side, rng, clear)
        parts += _parked_cars(street, index, rng, clear)
    mesh = _mesh(parts)
    if yaw:
        v = mesh.vertex.positions.numpy().astype(np.float64) @ _rot_z(yaw).T
        mesh.vertex.positions = o3d.core.Tensor(v.astype(np.float32))
    return mesh


def _facades(street: Street, index: int, side: float, rng: np.random.Generator, clear) -> list:
    """Facades with alleys on one side of straight piece `index`, running on past the piece's ends (outer corners);
    those that would stand in a road or on a sidewalk of any piece are left out."""
    s0, n = street.pieces[index][0], street.pieces[index][1]
    parts = []
    u = -20.0 + rng.uniform(0.0, 5.0)
    while u < n + 20.0:
        size = (rng.uniform(7.0, 22.0), rng.uniform(8.0, 14.0), rng.uniform(5.0, 22.0))
        setback = rng.uniform(6.5, 10.5)
        off = rng.normal(0.0, np.deg2rad(4.0)) if rng.random() < 0.4 else 0.0
        c, h, _ = _frame(street, index, u + 0.5 * size[0], side * (setback + 0.5 * size[1]))
        zs = street.z(np.clip(s0 + np.array([u, u + size[0]]), s0, s0 + n))
        if clear(c, (0.5 * size[0], 0.5 * size[1]), h + off, 6.0):
            parts.append(_box(c, size, h + off, float(zs.min()) + street.kerb - 0.5))
        u += size[0] + (rng.uniform(3.0, 9.0) if rng.random() < 0.35 else 0.0)
    return parts


def _poles(street: Street, index: int, side: float, rng: np.random.Generator, clear) -> list:
    """Lamp poles on one sidewalk of piece `index`, each with an arm over the road."""
    n, kerb = street.pieces[index][1], street.kerb
    parts = []
    u = rng.uniform(2.0, 8.0)
    while u < n - 2.0:
        c, h, z = _frame(street, index, u, side * rng.uniform(5.2, 5.8))
        w, tall = rng.uniform(0.2, 0.35), rng.uniform(4.5, 8.0)
        if clear(c, (w, w), h, 5.0):
            parts.append(_box(c, (w, w, tall), rng.uniform(0.0, np.pi), z + kerb - 0.1))
            arm = c - side * 0.9 * np.array([-np.sin(h), np.cos(h)])
            parts.append(_box(arm, (0.15, 1.8, 0.15), h, z + kerb + tall - 0.4))
        u += rng.uniform(8.0, 16.0)
    return parts


def _plants(street: Street, index: int, side: float, rng: np.random.Generator, clear) -> list:
    """Trees on one sidewalk of piece `index` and bushes in front of its facades."""
    n, kerb = street.pieces[index][1], street.kerb
    parts = []
    u = rng.uniform(0.0, 10.0)
    while u < n:
        if rng.random() < 0.6:
            c, h, z = _frame(street, index, u, side * rng.uniform(5.6, 6.3))
            if clear(c, (0.2, 0.2), h, 5.2):
                trunk, r = rng.uniform(2.5, 4.0), rng.uniform(1.5, 2.5)
                parts.append(_box(c, (0.25, 0.25, trunk + 0.5), rng.uniform(0.0, np.pi), z + kerb - 0.1))
                parts.append(_blob(rng, [c[0], c[1], z + kerb + trunk + 0.8 * r], (r, r, 0.8 * r),
                                   int(rng.integers(150, 300)), 0.35))
        else:
            c, h, z = _frame(street, index, u, side * rng.uniform(6.8, 9.0))
            r = rng.uniform(0.5, 1.2)
            if clear(c, (r, r), h, 5.5):
                parts.append(_blob(rng, [c[0], c[1], z + kerb + 0.6 * r], (r, r, 0.7 * r),
                                   int(rng.integers(40, 120)), 0.25))
        u += rng.uniform(6.0, 18.0)
    return parts


def _parked_cars(street: Street, index: int, rng: np.random.Generator, clear) -> list:
    """Cars parked along both kerbs of piece `index`, clear of its ends; pitched with the road."""
    s0, n = street.pieces[index][0], street.pieces[index][1]
    parts = []
    for u in np.sort(rng.uniform(8.0, max(8.0, n - 10.0), size=int(n // 10))):
        side = rng.choice([-1.0, 1.0])
        size = (rng.uniform(3.9, 4.8), rng.uniform(1.7, 1.95), rng.uniform(1.4, 1.9))
        c, h, z = _frame(street, index, u, side * rng.uniform(3.3, 3.9))
        h += rng.normal(0.0, 0.03)
        if clear(c, (0.5 * size[0], 0.5 * size[1]), h, 2.0):
            parts.append(_box(c, size, h, z + 0.15, -float(np.arctan(street.slope(s0 + u)))))
    return parts


def raycasting_scene(mesh: "o3d.t.geometry.TriangleMesh") -> "o3d.t.geometry.RaycastingScene":
    """A RaycastingScene holding `mesh` (tensor or legacy TriangleMesh)."""
    if isinstance(mesh, o3d.geometry.TriangleMesh):
        mesh = o3d.t.geometry.TriangleMesh.from_legacy(mesh)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    return scene


def street_path(n_scans: int = 40, spacing: float = 1.5, seed: int = 0, yaw: float = 0.0) -> list[np.ndarray]:
    """Ground-truth T_world_lidar poses every `spacing` m of (horizontal) arc length along the centreline of
    Street(seed), from 5 m past the origin; street_world(seed, (n_scans - 1) * spacing, yaw) holds them.

    The lidar heads along the street (x forward, z up), pitched with the road and LIDAR_HEIGHT above its surface
    along its own z; `yaw` (rad) rotates the path about the world's z like the world.
    """
    street = Street(seed, (n_scans - 1) * spacing)
    s = _PATH_START + spacing * np.arange(n_scans)
    x, y, h = street.at(s)
    z, g = street.z(s), street.slope(s)
    Rw, poses = _rot_z(yaw), []
    for i in range(n_scans):
        T = np.eye(4)
        T[:3, :3] = _rot_z(h[i]) @ _rot_y(-np.arctan(g[i]))
        T[:3, 3] = np.array([x[i], y[i], z[i]]) + LIDAR_HEIGHT * T[:3, 2]
        T[:3, :] = Rw @ T[:3, :]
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


def simulate_dataset(n_scans: int = 40, seed: int = 0, *, spacing: float = 1.5, noise_sigma: float = 0.02,
                     yaw: float = 0.0) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(scans, T_world_lidar poses) of a drive down street_world(seed); deterministic for the seed. The scans are
    those `fieldloc simulate` writes for the same arguments (service/datasets/simulate.py casts them one at a time)."""
    scene, poses, rng = simulation(n_scans, seed, spacing, yaw)
    return [simulate_scan(scene, T, noise_sigma=noise_sigma, rng=rng) for T in poses], poses


def simulation(n_scans: int, seed: int = 0, spacing: float = 1.5, yaw: float = 0.0):
    """(ray-casting scene of the world, T_world_lidar poses, the range-noise Generator) of a drive of n_scans
    `spacing` m apart: what simulate_dataset casts, scan by scan."""
    scene = raycasting_scene(street_world(seed, (n_scans - 1) * spacing, yaw))
    return scene, street_path(n_scans, spacing, seed, yaw), np.random.default_rng([seed, 1])
