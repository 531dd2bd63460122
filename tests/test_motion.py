import math

import numpy as np
import pytest

from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.motion import (
    motion_model_odometry,
    motion_model_odometry_vec,
    motion_model_velocity,
    motion_model_velocity_vec,
    normalize_angle,
    odometry_deltas,
    odometry_increment_covariance,
    planar_increment_pose3_covariance,
    prob_normal_distribution,
    prob_triangular_distribution,
    sample_motion_model_odometry,
    sample_motion_model_velocity,
    sample_normal_distribution,
    sample_normal_distribution_vec,
    sample_triangular_distribution,
    sample_triangular_distribution_vec,
)

SAMPLERS = [sample_normal_distribution, sample_triangular_distribution,
            sample_normal_distribution_vec, sample_triangular_distribution_vec]
ALPHA4 = np.array([0.1, 0.05, 0.05, 0.05])


def test_densities_match_hand_values():
    assert prob_normal_distribution(1.0, 2.0) == pytest.approx(math.exp(-1 / 8) / math.sqrt(8 * math.pi), rel=1e-12)
    assert prob_triangular_distribution(1.0, 2.0) == pytest.approx(1 / (2 * math.sqrt(6)) - 1 / 24, rel=1e-12)
    assert prob_triangular_distribution(2.0 * math.sqrt(6) + 1e-9, 2.0) == 0.0  # support is +-sqrt(6) b
    p = prob_normal_distribution(np.zeros((2, 3)), np.array([1.0, 2.0, 4.0]))
    assert p.shape == (2, 3) and p[0, 2] == pytest.approx(1 / math.sqrt(2 * math.pi * 16))


@pytest.mark.parametrize("prob", [prob_normal_distribution, prob_triangular_distribution])
def test_densities_integrate_to_one_with_variance_b_squared(prob):
    b = 0.7
    a = np.linspace(-10, 10, 200_001)
    p = prob(a, b)
    da = a[1] - a[0]
    assert np.sum(p) * da == pytest.approx(1.0, abs=1e-6)
    assert np.sum(a**2 * p) * da == pytest.approx(b**2, rel=1e-5)


def test_zero_std_is_the_dirac_limit_and_negative_std_is_refused():
    assert prob_normal_distribution(0.1, 0.0) == 0.0
    assert prob_normal_distribution(0.0, 0.0) == math.inf
    with pytest.raises(FieldlocError) as err:
        prob_normal_distribution(0.0, -1.0)
    assert err.value.code == "MOTION_BAD_INPUT"


@pytest.mark.parametrize("sample", SAMPLERS)
def test_samplers_have_zero_mean_and_std_b(sample):
    rng = np.random.default_rng(1)
    b = 0.3
    draws = sample(np.full(200_000, b), rng)
    assert abs(draws.mean()) < 4 * b / math.sqrt(draws.size)
    assert draws.std() == pytest.approx(b, rel=0.01)
    assert isinstance(sample(b, rng), float)
    assert np.shape(sample(np.full((2, 3), b), rng)) == (2, 3)


def test_triangular_samplers_stay_in_support():
    rng = np.random.default_rng(2)
    for sample in (sample_triangular_distribution, sample_triangular_distribution_vec):
        assert np.max(np.abs(sample(np.ones(50_000), rng))) <= math.sqrt(6)


def test_odometry_model_of_the_exact_motion_is_the_product_of_three_densities_at_zero():
    x_prev = np.array([1.0, -2.0, 0.4])
    u = (np.array([5.0, 5.0, -1.0]), np.array([5.6, 5.8, -0.2]))  # the odometry frame differs from the world's
    delta_rot1, delta_trans, delta_rot2 = odometry_deltas(*u)
    heading = x_prev[2] + delta_rot1
    x = np.array([x_prev[0] + delta_trans * math.cos(heading), x_prev[1] + delta_trans * math.sin(heading),
                  x_prev[2] + delta_rot1 + delta_rot2])
    a1, a2, a3, a4 = ALPHA4
    expected = (prob_normal_distribution(0, a1 * abs(delta_rot1) + a2 * delta_trans)
                * prob_normal_distribution(0, a3 * delta_trans + a4 * (abs(delta_rot1) + abs(delta_rot2)))
                * prob_normal_distribution(0, a1 * abs(delta_rot2) + a2 * delta_trans))
    assert motion_model_odometry(x, x_prev, u, ALPHA4) == pytest.approx(expected, rel=1e-9)
    assert motion_model_odometry(x + [0.3, 0, 0], x_prev, u, ALPHA4) < 0.1 * expected


@pytest.mark.parametrize("prob", [prob_normal_distribution, prob_triangular_distribution])
def test_odometry_model_vectorised_equals_the_box(prob):
    rng = np.random.default_rng(3)
    u = (np.array([0.0, 0.0, 3.0]), np.array([-0.8, 0.3, -2.9]))  # headings across the +-pi seam
    x_prev = np.array([2.0, 1.0, 3.1])
    x = sample_motion_model_odometry(u, x_prev, ALPHA4 * 0.7, rng, n=50, sample=sample_triangular_distribution_vec)
    vec = motion_model_odometry_vec(x, x_prev, u, ALPHA4, prob)
    box = [motion_model_odometry(xi, x_prev, u, ALPHA4, prob) for xi in x]
    np.testing.assert_allclose(vec, box, rtol=1e-12)
    assert np.count_nonzero(vec) > 25


@pytest.mark.parametrize("delta_trans", [1.0, 2.0])
def test_odometry_model_integrates_over_x_to_delta_trans(delta_trans):
    # The box is a product of densities in (rot1, trans, rot2); dx dy dtheta = trans drot1 dtrans drot2, so its
    # integral over x is about delta_trans: 1 for a 1 m move. Only about, as the stds depend on the hypothesis
    # (a few per cent here; more when rot1 or rot2 is near 0, where |rot| has its kink).
    rot1, rot2 = 0.5, 0.3
    end = delta_trans * np.array([math.cos(rot1), math.sin(rot1)])
    u = (np.zeros(3), np.array([end[0], end[1], rot1 + rot2]))
    alpha = np.array([0.05, 0.05, 0.05, 0.02])
    xs = np.linspace(end[0] - 0.6 * delta_trans, end[0] + 0.6 * delta_trans, 81)
    ys = np.linspace(end[1] - 0.6 * delta_trans, end[1] + 0.6 * delta_trans, 81)
    ts = np.linspace(rot1 + rot2 - 0.8, rot1 + rot2 + 0.8, 81)
    grid = np.stack(np.meshgrid(xs, ys, ts, indexing="ij"), axis=-1).reshape(-1, 3)
    p = motion_model_odometry_vec(grid, np.zeros(3), u, alpha)
    integral = p.sum() * (xs[1] - xs[0]) * (ys[1] - ys[0]) * (ts[1] - ts[0])
    assert integral == pytest.approx(delta_trans, rel=0.03)


@pytest.mark.parametrize("sample", SAMPLERS)
def test_sample_motion_model_odometry_moments(sample):
    rng = np.random.default_rng(4)
    u = (np.array([0.0, 0.0, 0.0]), np.array([1.0, 1.0, 1.2]))
    x = np.array([-3.0, 2.0, -2.0])
    samples = sample_motion_model_odometry(u, x, ALPHA4, rng, n=100_000, sample=sample)
    assert samples.shape == (100_000, 3)
    delta_rot1, delta_trans, delta_rot2 = odometry_deltas(*u)
    r1, t, r2 = odometry_deltas(x, samples)
    a1, a2, a3, a4 = ALPHA4
    assert normalize_angle(r1 - delta_rot1).std() == pytest.approx(a1 * abs(delta_rot1) + a2 * delta_trans, rel=0.02)
    assert (t - delta_trans).std() == pytest.approx(a3 * delta_trans + a4 * (abs(delta_rot1) + abs(delta_rot2)),
                                                    rel=0.02)
    assert normalize_angle(r2 - delta_rot2).std() == pytest.approx(a1 * abs(delta_rot2) + a2 * delta_trans, rel=0.02)
    assert abs(np.mean(t) - delta_trans) < 0.005


def test_sample_motion_model_odometry_shapes_and_noise_free_motion():
    rng = np.random.default_rng(5)
    u = (np.array([1.0, 1.0, 0.5]), np.array([2.0, 1.0, 0.0]))
    particles = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, math.pi / 2]])
    out = sample_motion_model_odometry(u, particles, np.zeros(4), rng)
    # the odometry moved 1 m at -0.5 rad from its heading and turned -0.5 rad in all
    np.testing.assert_allclose(out[0], [math.cos(-0.5), math.sin(-0.5), -0.5], atol=1e-12)
    np.testing.assert_allclose(out[1], [1 + math.cos(math.pi / 2 - 0.5), 2 + math.sin(math.pi / 2 - 0.5),
                                        math.pi / 2 - 0.5], atol=1e-12)
    assert sample_motion_model_odometry(u, particles[0], ALPHA4, rng).shape == (1, 3)
    with pytest.raises(FieldlocError):
        sample_motion_model_odometry(u, particles, ALPHA4, rng, n=5)


def test_increment_covariance_matches_sampled_covariance():
    rng = np.random.default_rng(6)
    alpha = np.array([0.05, 0.03, 0.02, 0.01])
    x_prev = np.array([1.0, -2.0, 0.7])
    delta_rot1, delta_trans, delta_rot2 = 0.4, 2.0, -0.3
    u = (np.zeros(3), np.array([delta_trans * math.cos(delta_rot1), delta_trans * math.sin(delta_rot1),
                                delta_rot1 + delta_rot2]))
    samples = sample_motion_model_odometry(u, x_prev, alpha, rng, n=200_000)
    c, s = math.cos(x_prev[2]), math.sin(x_prev[2])
    d = samples[:, :2] - x_prev[:2]
    increments = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1],
                           normalize_angle(samples[:, 2] - x_prev[2])], axis=1)
    sampled = np.cov(increments.T)
    predicted = odometry_increment_covariance(delta_rot1, delta_trans, delta_rot2, alpha)
    assert np.linalg.norm(predicted - sampled) / np.linalg.norm(sampled) < 0.10
    np.testing.assert_allclose(np.diag(predicted), np.diag(sampled), rtol=0.10)
    assert abs(predicted[0, 1]) > 0.1 * math.sqrt(predicted[0, 0] * predicted[1, 1])  # a real correlation


def test_pose3_covariance_matches_gtsam_logmap_of_sampled_increments():
    gtsam = pytest.importorskip("gtsam")
    rng = np.random.default_rng(7)
    alpha = np.array([0.05, 0.02, 0.05, 0.02])
    delta_rot1, delta_trans, delta_rot2 = 0.4, 2.0, 0.5
    u = (np.zeros(3), np.array([delta_trans * math.cos(delta_rot1), delta_trans * math.sin(delta_rot1),
                                delta_rot1 + delta_rot2]))
    sigma_z, sigma_rp = 0.02, 0.01
    n = 20_000
    planar = sample_motion_model_odometry(u, np.zeros(3), alpha, rng, n=n)
    z, roll, pitch = rng.normal(0, sigma_z, n), rng.normal(0, sigma_rp, n), rng.normal(0, sigma_rp, n)
    measured = gtsam.Pose3(gtsam.Rot3.Ypr(delta_rot1 + delta_rot2, 0, 0), np.append(u[1][:2], 0.0))
    xi = np.array([gtsam.Pose3.Logmap(measured.between(gtsam.Pose3(
        gtsam.Rot3.Ypr(planar[i, 2], pitch[i], roll[i]), np.array([planar[i, 0], planar[i, 1], z[i]]))))
        for i in range(n)])
    sampled = np.cov(xi.T)
    cov3 = odometry_increment_covariance(delta_rot1, delta_trans, delta_rot2, alpha)
    predicted = planar_increment_pose3_covariance(cov3, delta_rot1 + delta_rot2, sigma_z, sigma_rp)
    assert np.linalg.norm(predicted - sampled) / np.linalg.norm(sampled) < 0.10
    np.testing.assert_allclose(np.diag(predicted), np.diag(sampled), rtol=0.10)


def test_velocity_model_is_a_straight_line_for_w_zero():
    rng = np.random.default_rng(8)
    x = np.array([1.0, 2.0, 0.3])
    v, dt = 1.5, 0.4
    out = sample_motion_model_velocity((v, 0.0), x, dt, np.zeros(6), rng)[0]
    np.testing.assert_allclose(out, [1 + v * dt * math.cos(0.3), 2 + v * dt * math.sin(0.3), 0.3], atol=1e-12)
    alpha = np.array([0.1, 0.01, 0.01, 0.1, 0.01, 0.01])
    peak = (prob_normal_distribution(0, math.sqrt(alpha[0] * v**2)) * prob_normal_distribution(
        0, math.sqrt(alpha[2] * v**2)) * prob_normal_distribution(0, math.sqrt(alpha[4] * v**2)))
    assert motion_model_velocity(out, x, (v, 0.0), dt, alpha) == pytest.approx(peak, rel=1e-9)
    # and the w -> 0 limit is continuous
    assert motion_model_velocity(out, x, (v, 1e-9), dt, alpha) == pytest.approx(peak, rel=1e-6)


@pytest.mark.parametrize("u", [(1.0, 0.5), (1.0, -0.5), (-1.0, 0.5), (0.8, 2.5)])
def test_velocity_model_of_the_noise_free_arc_is_its_peak(u):
    # right turns forward and reversing too: the book's v_hat has the wrong sign there (errata)
    rng = np.random.default_rng(9)
    x_prev, dt = np.array([0.5, -1.0, 2.8]), 0.9
    alpha = np.array([0.1, 0.02, 0.02, 0.1, 0.01, 0.01])
    x = sample_motion_model_velocity(u, x_prev, dt, np.zeros(6), rng)[0]
    v, w = u
    sv, sw, sg = (math.sqrt(alpha[0] * v**2 + alpha[1] * w**2), math.sqrt(alpha[2] * v**2 + alpha[3] * w**2),
                  math.sqrt(alpha[4] * v**2 + alpha[5] * w**2))
    peak = prob_normal_distribution(0, sv) * prob_normal_distribution(0, sw) * prob_normal_distribution(0, sg)
    assert motion_model_velocity(x, x_prev, u, dt, alpha) == pytest.approx(peak, rel=1e-9)
    # a pure heading offset is only gamma: gamma_hat = 0.05 / dt
    x_off = x + [0, 0, 0.05]
    expected = peak / prob_normal_distribution(0, sg) * prob_normal_distribution(0.05 / dt, sg)
    assert motion_model_velocity(x_off, x_prev, u, dt, alpha) == pytest.approx(expected, rel=1e-9)


def test_velocity_model_vectorised_equals_the_box_and_sampler_moments():
    rng = np.random.default_rng(10)
    x_prev, dt, u = np.array([0.0, 0.0, -3.0]), 0.5, (1.2, 0.8)
    alpha = np.array([0.1, 0.02, 0.02, 0.1, 0.01, 0.01])
    for sample in SAMPLERS:
        xs = sample_motion_model_velocity(u, x_prev, dt, alpha, rng, n=100_000, sample=sample)
        v, w = u
        var_turn = (alpha[2] * v**2 + alpha[3] * w**2 + alpha[4] * v**2 + alpha[5] * w**2) * dt**2
        turn = normalize_angle(xs[:, 2] - x_prev[2])
        assert turn.mean() == pytest.approx(w * dt, abs=0.003)
        assert turn.var() == pytest.approx(var_turn, rel=0.03)
    vec = motion_model_velocity_vec(xs[:40], x_prev, u, dt, alpha)
    box = [motion_model_velocity(x, x_prev, u, dt, alpha) for x in xs[:40]]
    np.testing.assert_allclose(vec, box, rtol=1e-12)
    assert np.all(np.isfinite(motion_model_velocity_vec(np.vstack([x_prev, x_prev]), x_prev, u, dt, alpha)))


def test_bad_alpha_and_dt_are_refused():
    with pytest.raises(FieldlocError):
        motion_model_odometry(np.zeros(3), np.zeros(3), (np.zeros(3), np.ones(3)), np.ones(3))
    with pytest.raises(FieldlocError):
        motion_model_velocity(np.zeros(3), np.zeros(3), (1.0, 0.0), 0.0, np.ones(6))
