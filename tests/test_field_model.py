"""The field's distances and gradient, the endpoint model against its formula, the matcher's Jacobian."""

import math

import numpy as np
import pytest

from fieldloc.matching import kernels
from fieldloc.matching.cloud import write_pcd
from fieldloc.matching.config import FieldConfig, FieldLevel, ModelConfig
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.field import LikelihoodField
from fieldloc.matching.fieldcache import load_field
from fieldloc.matching.matcher import ScanMatcher
from fieldloc.matching.se3 import pose_error, pose_from_xyzrpy, se3_exp
from fieldloc.matching.sensor import (
    endpoint_log_likelihood,
    endpoint_log_likelihoods,
    likelihood_field_range_finder_model,
)
from fieldloc.service.config import Config

from conftest import plane_points

ONE_LEVEL = FieldConfig(levels=[FieldLevel(resolution=0.1, sigma_hit=0.2)], truncation_sigmas=5.0)


@pytest.fixture(scope="module")
def plane_field():
    # a dense plane z = 0: the distance of (x, y, z) is |z|
    g = np.arange(-3, 3.001, 0.05)
    x, y = np.meshgrid(g, g)
    return LikelihoodField.build(np.c_[x.ravel(), y.ravel(), np.zeros(x.size)], ONE_LEVEL)


def test_distance_to_plane(plane_field):
    grid = plane_field.levels[0]
    z = np.array([0.05, 0.23, 0.5, 0.77, -0.4])
    d, g = grid.distance(np.c_[np.full(5, 0.33), np.full(5, -0.61), z])
    assert np.allclose(d, np.abs(z), atol=2e-3)
    assert np.allclose(g[:, 2], np.sign(z), atol=1e-2) and np.allclose(g[:, :2], 0, atol=1e-2)
    # far away the distance saturates at the truncation, with zero gradient
    d, g = grid.distance(np.array([[0.0, 0.0, 5.0], [100.0, 0, 0]]))
    assert np.allclose(d, grid.truncation) and np.allclose(g, 0)


def test_gradient_matches_finite_differences():
    field = LikelihoodField.build(plane_points(), ONE_LEVEL)
    grid = field.levels[0]
    rng = np.random.default_rng(3)
    p = rng.uniform(0.3, 2.0, (50, 3))
    _, g = grid.distance(p)
    h = 1e-6
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        numeric = (grid.distance(p + e)[0] - grid.distance(p - e)[0]) / (2 * h)
        assert np.allclose(g[:, k], numeric, atol=1e-4)


def test_endpoint_model_hand_value_and_box():
    field = LikelihoodField.build(np.array([[0.0, 0.0, 0.0]]), ONE_LEVEL)
    grid = field.levels[0]
    model = ModelConfig(z_hit=0.8, z_rand=0.2, z_max=10.0)
    # endpoints at 0.3 m and 0.0 m from the single map point (the distance to an isolated point is exact up to
    # the field's quantisation, truncation / 1022 a component), one at max range: skipped
    z = np.array([[0.3, 0.0, 0.0], [0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    s = 0.2
    by_hand = sum(math.log(0.8 * math.exp(-d * d / (2 * s * s)) / math.sqrt(2 * math.pi * s * s) + 0.2 / 10.0)
                  for d in (0.3, 0.0))
    T = np.eye(4)
    # d log p / d dist = -dist / s^2: 7.5 per m at 0.3 m, times at most a step (1 mm) of the distance
    tol = 7.5 * grid.truncation / 1022 * 1.8
    assert likelihood_field_range_finder_model(z, T, grid, 0.8, 0.2, 10.0) == pytest.approx(by_hand, abs=tol)
    assert endpoint_log_likelihood(z, T, grid, model) == pytest.approx(by_hand, abs=tol)


def test_vectorised_model_equals_box():
    field = LikelihoodField.build(plane_points(), ONE_LEVEL)
    grid = field.levels[0]
    model = Config().model
    rng = np.random.default_rng(4)
    z = rng.uniform(0, 5, (300, 3)).astype(np.float32)
    poses = np.stack([pose_from_xyzrpy(*rng.uniform(-0.3, 0.3, 3), *rng.uniform(-0.1, 0.1, 3)) for _ in range(4)])
    batch = endpoint_log_likelihoods(z, poses, grid, model)
    for T, s in zip(poses, batch):
        assert s == pytest.approx(likelihood_field_range_finder_model(z, T, grid, model.z_hit, model.z_rand,
                                                                      model.z_max), rel=1e-9)


@pytest.mark.parametrize("surface", [False, True])
def test_normal_equations_gradient_is_the_cost_derivative(surface):
    """b = sum w J^T r must equal d cost / d xi (right perturbation), checked by finite differences: on a distance
    level (every point looked up) and on a surface level with the points' surfaces held (`associate`), whose
    cost weighs each residual by its surface's spread."""
    level = FieldConfig(levels=[FieldLevel(resolution=0.1, sigma_hit=0.2, surface=surface)], truncation_sigmas=5.0)
    rng = np.random.default_rng(5)
    flat = plane_points()
    bumpy = flat + np.c_[np.zeros((len(flat), 2)), 0.02 * np.sin(flat[:, :1] * 3.0)]  # a spread to weigh
    grid = LikelihoodField.build(bumpy, level).levels[0]
    points = np.ascontiguousarray(np.concatenate([plane_points(200, 9) + rng.normal(0, 0.1, (600, 3))]))
    T = pose_from_xyzrpy(0.2, -0.1, 0.1, 0.02, -0.03, 0.05)
    model = Config().model
    weights = rng.uniform(0.5, 2.0, len(points))
    index = np.empty(len(points) if surface else 0, dtype=np.int64)
    if surface:
        kernels.associate(points, T[:3, :3].copy(), T[:3, 3].copy(), grid.args(), index)
        assert (index >= 0).mean() > 0.9

    def cost(T):
        H, b = np.empty((6, 6)), np.empty(6)
        c, _ = kernels.normal_equations(points, weights, index, T[:3, :3].copy(), T[:3, 3].copy(), grid.args(),
                                        (grid.sigma_hit, model.z_hit, model.z_rand / model.z_max, 0.6, 0.5,
                                         0.01**2), H, b, chunks)
        return c, H, b

    chunks = 1
    c1, H1, b1 = cost(T)
    chunks = 3  # the points summed in three runs on numba's threads: the same sums
    c3, H, b = cost(T)
    assert c3 == pytest.approx(c1, rel=1e-12) and np.allclose(H, H1, rtol=1e-10) and np.allclose(b, b1, rtol=1e-10)
    h = 1e-6
    numeric = np.array([(cost(T @ se3_exp(h * e))[0] - cost(T @ se3_exp(-h * e))[0]) / (2 * h) for e in np.eye(6)])
    assert np.allclose(b, numeric, rtol=1e-3, atol=1e-3)
    assert np.allclose(H, H.T) and np.linalg.eigvalsh(H).min() > 0


@pytest.mark.parametrize("finest_sigma", [0.2, 0.15])
def test_matcher_recovers_a_known_offset(finest_sigma):
    """Three axis-aligned planes. The grid's origin is the map's minimum less the truncation (5 sigma) and a block:
    with sigma 0.2 the planes lie on grid nodes, with 0.15 (the default) 0.05 m off them; the field's distance is
    exact on planes wherever the nodes lie, so both recover the offset to a millimetre."""
    bound = 0.002
    map_points = plane_points(20000, 1)
    levels = [FieldLevel(resolution=r, sigma_hit=r) for r in (2.0, 1.0, 0.5)] + [FieldLevel(resolution=0.2,
                                                                                  sigma_hit=finest_sigma, surface=True)]
    field = LikelihoodField.build(map_points, FieldConfig(levels=levels))
    cfg = Config()
    matcher = ScanMatcher(field, cfg.matcher, cfg.model)
    T_true = pose_from_xyzrpy(2.0, 3.0, 1.0, 0.01, -0.02, 0.3)
    scan = (map_points[::10] - T_true[:3, 3]) @ T_true[:3, :3]  # map points seen from T_true
    start = T_true @ pose_from_xyzrpy(0.6, -0.5, 0.1, 0.01, 0.01, np.radians(4))
    result = matcher.match(scan.astype(np.float32), start)
    _, r = pose_error(T_true, result.T_map_lidar)
    assert np.abs(result.T_map_lidar[:3, 3] - T_true[:3, 3]).max() < bound and r < 0.1
    assert result.converged and result.inlier_fraction > 0.99
    assert np.allclose(result.covariance, np.linalg.inv(result.H) * result.covariance_scale)


def test_too_little_for_the_surfaces_keeps_the_coarser_result():
    """A scan of a few points, or a map with no planes or lines where the scan sees it: the surface level holds
    fewer than matcher.min_surface_points to a surface, and the match keeps the coarser level's pose and H (with
    its own covariance scale), flagged as a fallback; the same scan in full refines as usual."""
    cfg = Config()
    map_points = plane_points(20000, 1)
    field = LikelihoodField.build(map_points, cfg.field)
    matcher = ScanMatcher(field, cfg.matcher, cfg.model)
    T_true = pose_from_xyzrpy(2.0, 3.0, 1.0, 0.01, -0.02, 0.3)
    scan = ((map_points[::10] - T_true[:3, 3]) @ T_true[:3, :3]).astype(np.float32)
    start = T_true @ pose_from_xyzrpy(0.2, -0.1, 0.05, 0.0, 0.0, 0.02)
    full = matcher.match(scan, start)
    few = matcher.match(scan[::100][:cfg.matcher.min_surface_points - 5], start)
    assert not full.fallback and few.fallback
    assert pose_error(T_true, few.T_map_lidar)[0] < 0.3 and np.isfinite(few.covariance).all()
    assert np.allclose(few.covariance, np.linalg.pinv(few.H) * few.covariance_scale)
    rng = np.random.default_rng(3)
    scattered = rng.uniform(-10, 10, (400, 3)) * [1.0, 1.0, 0.2]  # no point has a plane or a line
    sparse = ScanMatcher(LikelihoodField.build(scattered, cfg.field), cfg.matcher, cfg.model)
    assert sparse.field.shapes["point"] == 400 and sparse.match(scattered[:300] + 0.02, np.eye(4)).fallback


def test_cache_roundtrip_and_corrupt_cache(tmp_path, caplog):
    map_file = tmp_path / "map.pcd"
    write_pcd(map_file, plane_points(500))
    field, info = load_field(map_file, ONE_LEVEL)
    assert not info["cached"] and info["cache"].is_file()
    again, info = load_field(map_file, ONE_LEVEL)
    assert info["cached"]
    for a, b in zip(field.levels, again.levels):
        assert np.array_equal(a.blocks, b.blocks) and np.array_equal(a.block_index, b.block_index)
    info["cache"].write_bytes(info["cache"].read_bytes()[:1000])  # truncated cache: rebuilt with a warning
    _, info = load_field(map_file, ONE_LEVEL)
    assert not info["cached"] and "rebuilding" in caplog.text
    with pytest.raises(FieldlocError) as e:
        LikelihoodField.load(tmp_path / "nothing.npz")
    assert e.value.code == "FIELD_CACHE_INVALID"
