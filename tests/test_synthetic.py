import numpy as np

from fieldloc.service.datasets import synthetic as sy


def _pose(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = [x, y, z]
    return T


def _beam_of(points: np.ndarray, beams: int) -> tuple[np.ndarray, np.ndarray]:
    """(beam index, elevation residual in rad) of each point against the designed elevations."""
    p = points.astype(np.float64)
    el = np.arcsin(p[:, 2] / np.linalg.norm(p, axis=1))
    design = np.deg2rad(sy.hdl64_elevations(beams))
    idx = np.argmin(np.abs(el[:, None] - design[None, :]), axis=1)
    return idx, el - design[idx]


def test_flat_ground_ranges_match_analytic():
    h, beams, steps, max_range = 1.73, 64, 360, 30.0
    scene = sy.raycasting_scene(sy.ground_mesh(-200.0, 200.0, -200.0, 200.0))
    pts = sy.simulate_scan(scene, _pose(3.0, -7.0, h, 0.7), beams, steps, max_range, noise_sigma=0.0)
    idx, del_el = _beam_of(pts, beams)
    design = np.deg2rad(sy.hdl64_elevations(beams))
    assert np.abs(del_el).max() < 1e-4
    assert np.allclose(pts[:, 2], -h, atol=1e-4)  # all hits on the ground
    expected = h / np.sin(-design[idx])
    assert np.allclose(np.linalg.norm(pts.astype(np.float64), axis=1), expected, rtol=1e-5, atol=1e-4)
    # every downward beam within max_range returns a full ring; the others (and upward beams) return nothing
    counts = np.bincount(idx, minlength=beams)
    in_range = (design < 0) & (h / np.sin(np.maximum(-design, 1e-9)) <= max_range)
    assert in_range.sum() > 40 and (~in_range).sum() > 3
    assert np.all(counts[in_range] == steps) and np.all(counts[~in_range] == 0)


def test_range_noise_is_along_the_ray_with_sigma():
    h, sigma = 1.73, 0.05
    scene = sy.raycasting_scene(sy.ground_mesh(-200.0, 200.0, -200.0, 200.0))
    pts = sy.simulate_scan(scene, _pose(0.0, 0.0, h, 0.0), noise_sigma=sigma, rng=1)
    idx, del_el = _beam_of(pts, 64)
    assert np.abs(del_el).max() < 1e-4  # the noise keeps the direction
    design = np.deg2rad(sy.hdl64_elevations(64))
    resid = np.linalg.norm(pts.astype(np.float64), axis=1) - h / np.sin(-design[idx])
    assert abs(resid.mean()) < 0.005 and abs(resid.std() / sigma - 1.0) < 0.05


def test_dataset_deterministic_and_dense():
    scans, poses = sy.simulate_dataset(n_scans=4, seed=3)
    scans2, poses2 = sy.simulate_dataset(n_scans=4, seed=3)
    other, _ = sy.simulate_dataset(n_scans=1, seed=4)
    assert len(scans) == len(poses) == 4
    for a, b in zip(scans, scans2):
        assert np.array_equal(a, b)
    for T, T2 in zip(poses, poses2):
        assert np.array_equal(T, T2)
    assert not (scans[0].shape == other[0].shape and np.array_equal(scans[0], other[0]))
    assert all(len(s) > 20_000 for s in scans)
    assert not np.array_equal(sy.street_world(3).vertex.positions.numpy(), sy.street_world(4).vertex.positions.numpy())


def test_path_spacing_height_and_heading():
    poses = sy.street_path(40, 1.5)
    assert len(poses) == 40
    t = np.array([T[:3, 3] for T in poses])
    assert np.allclose(t[:, 2], 1.73)
    step = np.linalg.norm(np.diff(t, axis=0), axis=1)
    assert np.allclose(step, 1.5, atol=2e-3)  # arc-length spacing; chords in the bend are 1.499 m
    for T in poses:
        assert T.dtype == np.float64 and T.shape == (4, 4)
        assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3)) and np.allclose(T[3], [0, 0, 0, 1])
        assert np.allclose(T[:3, 2], [0, 0, 1])  # level
    # heading along the street: +x at the start, +y after the bend, forward axis tangent to the path
    assert np.allclose(poses[0][:3, 0], [1, 0, 0]) and np.allclose(poses[-1][:3, 0], [0, 1, 0])
    fwd = np.array([T[:3, 0] for T in poses])
    chord = np.diff(t, axis=0) / step[:, None]
    assert np.all(np.sum(0.5 * (fwd[:-1] + fwd[1:]) * chord, axis=1) > 0.99)


def test_scan_points_are_float32_finite():
    scene = sy.raycasting_scene(sy.street_world(0))
    T = sy.street_path(40)[25]
    pts = sy.simulate_scan(scene, T, rng=np.random.default_rng(0))
    assert pts.dtype == np.float32 and pts.ndim == 2 and pts.shape[1] == 3 and len(pts) > 20_000
    assert np.all(np.isfinite(pts))
    assert np.linalg.norm(pts, axis=1).max() <= 80.0 + 0.2
    # not only ground: facades, poles and cars rise above it
    assert np.sum(pts[:, 2] > -1.0) > 5_000
