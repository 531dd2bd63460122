"""The beam model: ray-cast expected ranges against hand-computed cases, each term against its formula, the mixture
integrating to 1, the vectorised form against the book's box; the config's weights summing to 1."""

import math

import numpy as np
import pytest
from pydantic import ValidationError

from fieldloc.matching.beam import (
    beam_densities,
    beam_log_likelihoods,
    beam_range_finder_model,
    expected_ranges,
    ray_cast,
)
from fieldloc.matching.config import AngleBin, BeamConfig, FieldConfig, FieldLevel
from fieldloc.matching.field import LikelihoodField
from fieldloc.matching.se3 import pose_from_xyzrpy

from conftest import plane_points

FINEST = FieldConfig(levels=[FieldLevel(resolution=0.2, sigma_hit=0.15, surface=True)])
THRESHOLD = 0.1


@pytest.fixture(scope="module")
def ground():
    """The plane z = 0 over x, y in [-10, 10] m (points 0.1 m apart), its finest level."""
    g = np.arange(-10, 10.001, 0.1)
    x, y = np.meshgrid(g, g)
    return LikelihoodField.build(np.c_[x.ravel(), y.ravel(), np.zeros(x.size)], FINEST).levels[0]


def _cast(grid, origin, direction, max_range=50.0):
    u = np.asarray(direction, float) / np.linalg.norm(direction)
    box = ray_cast(np.asarray(origin, float), u, grid, max_range, THRESHOLD)
    T = np.eye(4)
    T[:3, 3] = origin
    r, c = expected_ranges(u[None], T, grid, max_range, THRESHOLD)
    assert r[0, 0] == pytest.approx(box[0], abs=1e-9) and c[0, 0] == pytest.approx(box[1], abs=1e-9)
    return box


@pytest.mark.slow
def test_expected_range_of_a_plane(ground):
    # straight down from 2 m, and at 45 deg: 2 and 2 sqrt(2) m; incidence cosines 1 and 1 / sqrt(2)
    r, c = _cast(ground, [0.3, -0.7, 2.0], [0, 0, -1])
    assert r == pytest.approx(2.0, abs=0.005) and c == pytest.approx(1.0, abs=0.01)
    r, c = _cast(ground, [0.3, -0.7, 2.0], [1, 0, -1])
    assert r == pytest.approx(2 * math.sqrt(2), abs=0.01) and c == pytest.approx(1 / math.sqrt(2), abs=0.01)


def test_a_beam_that_misses_everything_expects_max_range(ground):
    assert _cast(ground, [0.0, 0.0, 2.0], [0, 0, 1]) == (50.0, 0.0)  # up
    assert _cast(ground, [0.0, 0.0, 2.0], [1, 0.3, 0]) == (50.0, 0.0)  # level, 2 m above the plane
    # the plane's hit lies beyond the max range: 2 / sin(5 deg) = 22.9 m > 20 m
    assert _cast(ground, [0.0, 0.0, 2.0], [math.cos(math.radians(5)), 0, -math.sin(math.radians(5))], 20.0)[0] == 20.0


def test_grazing_beams(ground):
    # 10 deg below level from 1 m: the plane at 1 / sin(10 deg) = 5.759 m
    a = math.radians(10)
    r, c = _cast(ground, [-5.0, 0.0, 1.0], [math.cos(a), 0, -math.sin(a)])
    assert r == pytest.approx(1 / math.sin(a), abs=0.03) and c == pytest.approx(math.sin(a), abs=0.01)
    # 2 deg below level from 0.5 m (incidence 88 deg, grazing: not moved onto the plane): sphere tracing on a plane
    # steps by the height, h_k = 0.5 (1 - sin a)^k; past the threshold it goes on to within 1 mm of the plane, so
    # it stops short of 0.5 / sin a = 14.33 m by less than 1 mm / sin a = 0.029 m
    a = math.radians(2)
    r, c = _cast(ground, [-7.0, 0.0, 0.5], [math.cos(a), 0, -math.sin(a)])
    assert 0.5 / math.sin(a) - 0.03 < r <= 0.5 / math.sin(a) + 0.005 and c < 0.1
    # level, 0.05 m above the plane's edge: the distance is sqrt(0.05^2 + (x + 10.4)^2) beyond its last points
    # (x = -10, discs of 0.4 m), below the threshold from x = -10.487; it falls to 0.05 m at x = -10.4, then stays:
    # the beam passes the surface by and stops where it first comes nearest, 12 - 10.4 = 1.6 m, then moves by at
    # most a threshold over the cosine towards the disc's edge as seen from 0.1 m back
    r, c = _cast(ground, [-12.0, 0.0, 0.05], [1, 0, 0])
    assert r == pytest.approx(1.6, abs=0.1)
    # level 0.15 m above the plane (over the threshold): no hit
    assert _cast(ground, [-12.0, 0.0, 0.15], [1, 0, 0])[0] == 50.0


def test_each_term_against_its_formula():
    sigma, lam, z_max = 0.5, 0.3, 10.0
    phi = lambda x: 0.5 * (1 + math.erf(x / math.sqrt(2)))  # noqa: E731
    # r = 4 against z* = 5: every term
    p = beam_densities(np.array([4.0]), np.array([5.0]), sigma, lam, z_max)[0]
    eta_hit = 1 / (phi((z_max - 5) / sigma) - phi(-5 / sigma))
    assert p[0] == pytest.approx(eta_hit * math.exp(-0.5 * (1 / sigma) ** 2) / math.sqrt(2 * math.pi * sigma**2))
    assert p[1] == pytest.approx(lam * math.exp(-lam * 4) / (1 - math.exp(-lam * 5)))
    assert p[2] == 0.0 and p[3] == pytest.approx(1 / z_max)
    # z* near the max range: p_hit's normaliser is 1 / (Phi((10 - 9.8) / 0.5) - Phi(-9.8 / 0.5)) = 1 / 0.6554
    p = beam_densities(np.array([9.9]), np.array([9.8]), sigma, lam, z_max)[0]
    assert p[0] == pytest.approx(math.exp(-0.5 * 0.04) / math.sqrt(2 * math.pi * 0.25) / phi(0.4), rel=1e-9)
    # past z*: no short reading; at the max range: the point mass only
    assert beam_densities(np.array([6.0]), np.array([5.0]), sigma, lam, z_max)[0, 1] == 0.0
    p = beam_densities(np.array([10.0]), np.array([5.0]), sigma, lam, z_max)[0]
    assert p[2] == 1.0 and p[3] == 0.0 and p[1] == 0.0


@pytest.mark.parametrize("z_star", [0.4, 5.0, 9.9, 10.0])
def test_mixture_integrates_to_one(z_star):
    w = np.array([0.6, 0.2, 0.05, 0.15])
    z_max = 10.0
    r = np.linspace(0, z_max, 400_001)[:-1]  # [0, z_max): the densities; the point mass at z_max apart
    p = beam_densities(r, np.full_like(r, z_star), 0.3, 0.5, z_max) @ w
    mass = np.sum(p) * (r[1] - r[0])
    point = beam_densities(np.array([z_max]), np.array([z_star]), 0.3, 0.5, z_max)[0, 2] * w[2]
    assert mass + point == pytest.approx(1.0, abs=2e-3)


def test_vectorised_model_equals_box():
    grid = LikelihoodField.build(plane_points(), FINEST).levels[0]
    beam = BeamConfig(z_hit=0.6, z_short=0.2, z_max=0.05, z_rand=0.15, sigma_hit=0.3, lambda_short=0.4,
                      max_range=30.0)
    rng = np.random.default_rng(5)
    T_true = pose_from_xyzrpy(4.0, 5.0, 1.5, 0.02, -0.03, 0.4)
    u = rng.normal(size=(60, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    z_star, _ = expected_ranges(u, T_true, grid, beam.max_range, beam.hit_threshold)
    r = np.clip(z_star[0] + rng.normal(0, 0.2, 60), 0.5, beam.max_range)
    r[:5] = beam.max_range  # max-range readings
    r[5:10] = rng.uniform(0.5, 3.0, 5)  # short ones
    z = u * r[:, None]
    poses = np.stack([T_true, pose_from_xyzrpy(4.2, 4.9, 1.5, 0.0, 0.0, 0.45), pose_from_xyzrpy(3, 6, 2, 0, 0, 0)])
    vectorised = beam_log_likelihoods(z, poses, grid, beam)
    args = (beam.z_hit, beam.z_short, beam.z_max, beam.z_rand, beam.sigma_hit, beam.lambda_short, beam.max_range,
            beam.hit_threshold)
    box = [beam_range_finder_model(z, T, grid, *args) for T in poses]
    assert np.allclose(vectorised, box, rtol=1e-9, atol=1e-9)
    assert vectorised[0] > vectorised[1] > vectorised[2]  # the true pose is the likeliest


def test_by_angle_scores_each_beam_with_its_bin():
    grid = LikelihoodField.build(plane_points(), FINEST).levels[0]
    base = dict(z_hit=0.6, z_short=0.2, z_max=0.05, z_rand=0.15, sigma_hit=0.3, lambda_short=0.4, max_range=30.0)
    rng = np.random.default_rng(6)
    T = pose_from_xyzrpy(4.0, 5.0, 1.5, 0.02, -0.03, 0.4)
    u = rng.normal(size=(80, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    z_star, cos = expected_ranges(u, T, grid, 30.0, 0.05)
    z = u * np.clip(z_star[0] + rng.normal(0, 0.2, 80), 0.5, 30.0)[:, None]
    bins = [AngleBin(up_to_deg=40, z_hit=0.8, z_short=0.1, z_max=0.0, z_rand=0.1, sigma_hit=0.1, lambda_short=1.0),
            AngleBin(up_to_deg=90, z_hit=0.5, z_short=0.3, z_max=0.1, z_rand=0.1, sigma_hit=0.5, lambda_short=0.2)]
    scored = beam_log_likelihoods(z, T, grid, BeamConfig(**base, by_angle=bins))[0]
    # by hand: each beam through the box with its bin's parameters (the global ones where it hits nothing)
    angle = np.degrees(np.arccos(np.clip(cos[0], 0, 1)))
    by_hand = 0.0
    for k in range(80):
        b = base if z_star[0, k] >= 30.0 else bins[0 if angle[k] < 40 else 1].model_dump()
        by_hand += beam_range_finder_model(z[k:k + 1], T, grid, b["z_hit"], b["z_short"], b["z_max"], b["z_rand"],
                                           b["sigma_hit"], b["lambda_short"], 30.0, 0.05)
    assert 0 < np.count_nonzero(angle < 40) < 80 and scored == pytest.approx(by_hand, rel=1e-9)
    assert scored != pytest.approx(beam_log_likelihoods(z, T, grid, BeamConfig(**base))[0], rel=1e-3)


def test_weights_must_sum_to_one():
    with pytest.raises(ValidationError, match="must be 1"):
        BeamConfig(z_hit=0.7, z_short=0.2, z_max=0.1, z_rand=0.1)
    assert BeamConfig(z_hit=0.5, z_short=0.2, z_max=0.1, z_rand=0.2).z_hit == 0.5
