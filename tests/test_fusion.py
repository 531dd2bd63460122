"""The smoother: custom factor Jacobians, calibration fits, a synthetic graph, rejected inputs, the real MRCLAM log."""

import dataclasses
import json

import gtsam
import numpy as np
import pytest

from fieldloc.landmarks.calibration import fit_common_instant, fit_scale, fit_sighting_noise
from fieldloc.landmarks.factors import bias_link_factor, sighting_error, sighting_factor
from fieldloc.landmarks.landmark_map import make_landmark_map
from fieldloc.landmarks.observations import Observation
from fieldloc.landmarks.smoother import Fusion, planar
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.motion import increment_covariance, integrate_velocity
from fieldloc.matching.se3 import inverse, pose_from_xyzrpy
from fieldloc.service.config import Config, load_config

from conftest import DATA

MRCLAM = DATA / "mrclam-ds1"


def _numeric_jacobian(f, T, eps=1e-6):
    cols = []
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        plus = (gtsam.Pose3(T) * gtsam.Pose3.Expmap(d)).matrix()
        minus = (gtsam.Pose3(T) * gtsam.Pose3.Expmap(-d)).matrix()
        cols.append((f(plus) - f(minus)) / (2 * eps))
    return np.stack(cols, axis=1)


@pytest.mark.parametrize("z", [np.array([3.0, 0.2]), np.array([3.0, 0.2, 0.1])])
def test_sighting_jacobians_match_finite_differences(z):
    T = pose_from_xyzrpy(1.0, 2.0, 0.3, 0.1, -0.2, 0.7)
    m, bias = np.array([4.0, -1.0, 1.0]), np.array([0.1, 0.02])
    residual, J_pose, J_bias = sighting_error(T, bias, m, z)
    np.testing.assert_allclose(J_pose, _numeric_jacobian(lambda X: sighting_error(X, bias, m, z)[0], T), atol=1e-7)
    np.testing.assert_allclose(J_bias[:2], np.eye(2))
    # the prediction itself, by hand: q = R^T (m - t)
    q = T[:3, :3].T @ (m - T[:3, 3])
    expected = [np.hypot(q[0], q[1]) if len(z) == 2 else np.linalg.norm(q), np.arctan2(q[1], q[0])]
    np.testing.assert_allclose(residual[:2], np.array(expected) + bias - z[:2], atol=1e-12)


def test_custom_factors_linearise_to_their_jacobians():
    T = pose_from_xyzrpy(0.5, -1.0, 0.0, 0.0, 0.0, 0.4)
    values = gtsam.Values()
    values.insert(1, gtsam.Pose3(T))
    values.insert(2, np.array([0.05, -0.01]))
    values.insert(3, np.array([0.02, 0.03]))
    factor = sighting_factor(gtsam.noiseModel.Unit.Create(2), 1, 2, np.array([3.0, 1.0, 0.0]), np.array([2.5, 0.1]))
    A = factor.linearize(values).jacobian()[0]
    _, J_pose, J_bias = sighting_error(T, np.array([0.05, -0.01]), np.array([3.0, 1.0, 0.0]), np.array([2.5, 0.1]))
    np.testing.assert_allclose(A, np.hstack([J_pose, J_bias]), atol=1e-12)
    link = bias_link_factor(2, 3, np.array([0.5, 0.8]), np.array([0.1, 0.01]))
    residual = np.array([0.02 - 0.5 * 0.05, 0.03 + 0.8 * 0.01])
    sigma = np.array([0.1, 0.01]) * np.sqrt(1.0 - np.array([0.5, 0.8]) ** 2)
    assert link.error(values) == pytest.approx(0.5 * np.sum((residual / sigma) ** 2), rel=1e-12)
    A, b = link.linearize(values).jacobian()  # whitened [d/d b_(k-1), d/d b_k] and minus the whitened residual
    np.testing.assert_allclose(A, np.hstack([-np.diag([0.5, 0.8]), np.eye(2)]) / sigma[:, None], rtol=1e-12)
    np.testing.assert_allclose(b, -residual / sigma, rtol=1e-12)


def test_command_scale_and_gauss_markov_noise_are_recovered():
    assert fit_scale(np.array([1.0, 2.0, 3.0]), np.array([0.9, 1.8, 2.7])) == pytest.approx(0.9)
    rng = np.random.default_rng(1)
    times, ids, errors = [], [], []
    for landmark in range(30):  # each landmark's error: bias + AR(1) (sigma_c, tau) + white
        t = np.cumsum(rng.uniform(0.1, 2.0, 200))
        c = np.zeros(len(t))
        c[0] = rng.normal(0, 0.08)
        for k in range(1, len(t)):
            phi = np.exp(-(t[k] - t[k - 1]) / 5.0)
            c[k] = phi * c[k - 1] + rng.normal(0, 0.08 * np.sqrt(1 - phi**2))
        times.append(t)
        ids.append(np.full(len(t), landmark))
        errors.append(0.02 + c + rng.normal(0, 0.04, len(t)))
    fit = fit_sighting_noise(np.concatenate(times), np.concatenate(ids), np.concatenate(errors))
    assert fit.bias == pytest.approx(0.02, abs=0.01)
    assert fit.sigma_correlated == pytest.approx(0.08, rel=0.25) and fit.sigma == pytest.approx(0.04, rel=0.35)
    assert fit.tau == pytest.approx(5.0, rel=0.5)


def test_common_error_of_an_instant_is_recovered():
    rng = np.random.default_rng(2)
    times, ids, errors, groups = [], [], [], []
    for group in range(3):  # per robot: 400 instants, 2-4 landmarks each, sharing N(0, 0.01) plus their own 0.02
        for t in np.cumsum(rng.uniform(0.1, 1.0, 400)):
            k = rng.integers(2, 5)
            times.append(np.full(k, t))
            ids.append(rng.choice(10, k, replace=False))
            errors.append(0.005 * group + rng.normal(0, 0.01) + rng.normal(0, 0.02, k))
            groups.append(np.full(k, group))
    sigma = fit_common_instant(*(np.concatenate(a) for a in (times, ids, errors, groups)))
    assert sigma == pytest.approx(0.01, rel=0.25)
    assert fit_common_instant(np.arange(10.0), np.zeros(10), np.zeros(10), np.zeros(10)) == 0.0  # no pairs


def test_range_slope_state_linearises_and_is_learned():
    """The sensor's range-error slope against the bearing: its Jacobian is the range-bias column times the measured
    bearing, and on a synthetic circle whose ranges are 4% per radian of bearing off it is learned online."""
    T, m, z = pose_from_xyzrpy(0.5, -1.0, 0.0, 0.0, 0.0, 0.4), np.array([3.0, 1.0, 0.0]), np.array([2.5, 0.3])
    values = gtsam.Values()
    values.insert(1, gtsam.Pose3(T))
    values.insert(4, np.array([0.03]))
    factor = sighting_factor(gtsam.noiseModel.Unit.Create(2), 1, None, m, z, True, slope_key=4)
    residual, J_pose, J_bias = sighting_error(T, np.array([0.03 * z[1], 0.0]), m, z, True)
    np.testing.assert_allclose(factor.unwhitenedError(values), residual, atol=1e-12)
    np.testing.assert_allclose(factor.linearize(values).jacobian()[0], np.hstack([J_pose, J_bias[:, :1] * z[1]]),
                               atol=1e-12)
    rng = np.random.default_rng(5)
    marks, truth, sightings = _circle_world(rng)
    sightings = [[dataclasses.replace(o, range=o.range * (1.0 + 0.04 * o.bearing)) for o in step] for step in sightings]
    lm = Config().landmarks.model_copy(update={
        "range": Config().landmarks.range.model_copy(update={"sigma": 0.01}), "range_relative": True,
        "range_slope_sigma": 0.05, "adapt_count": 0.0, "reassociate": False})
    fusion = Fusion(Config().model_copy(update={"landmarks": lm}),
                    make_landmark_map([(str(k), p, 0.0) for k, p in enumerate(marks)], "synthetic"))
    poses = [pose_from_xyzrpy(x[0], x[1], 0.0, 0.0, 0.0, x[2]) for x in truth]
    fusion.reset(poses[0], np.eye(6) * 1e-6, 0.0)
    for k in range(1, len(truth)):
        fusion.predict(inverse(poses[k - 1]) @ poses[k], np.eye(6) * 1e-4, float(k))
        fusion.observe(sightings[k])
        fusion.update()
    assert abs(fusion.slope - 0.04) < 0.01, fusion.slope


@pytest.mark.parametrize("z", [np.array([3.0, 0.2]), np.array([3.0, 0.2, 0.1])])
def test_landmark_position_state_linearises_to_its_numerical_jacobian(z):
    T, m = pose_from_xyzrpy(1.0, 2.0, 0.3, 0.1, -0.2, 0.7), np.array([4.0, -1.0, 1.0])
    values = gtsam.Values()
    values.insert(1, gtsam.Pose3(T))
    values.insert(2, gtsam.Point3(*m))
    factor = sighting_factor(gtsam.noiseModel.Unit.Create(len(z)), 1, None, np.zeros(3), z, landmark_key=2)
    np.testing.assert_allclose(factor.unwhitenedError(values), sighting_error(T, np.zeros(2), m, z)[0], atol=1e-12)
    A = factor.linearize(values).jacobian()[0]
    numeric = np.stack([(sighting_error(T, np.zeros(2), m + d, z)[0] - sighting_error(T, np.zeros(2), m - d, z)[0])
                        / 2e-6 for d in np.eye(3) * 1e-6], axis=1)
    np.testing.assert_allclose(A[:, 6:], numeric, atol=1e-7)


def test_an_uncertain_map_bounds_how_well_the_pose_is_known():
    """Seen again and again, a landmark known to 0.3 m cannot place the robot better than 0.3 m (its position is a
    state, so repeated sightings do not average its error down); an exact one places it to the sightings' noise.
    A map sigma under landmarks.map_sigma_min is taken as exact."""
    def final_sigma(map_sigma: float, minimum: float = 0.001) -> float:
        lm = Config().landmarks.model_copy(update={"range": Config().landmarks.range.model_copy(update={"sigma": 0.02}),
                                                   "bearing": Config().landmarks.bearing.model_copy(update={"sigma": 0.01}),
                                                   "map_sigma_min": minimum, "adapt_count": 0.0})
        fusion = Fusion(Config().model_copy(update={"landmarks": lm}),
                        make_landmark_map([("a", [3.0, 0.0], map_sigma)], "one"))
        fusion.reset(np.eye(4), np.diag([1e-6, 1e-6, 1e-6, 1.0, 1.0, 1e-6]), 0.0)
        for k in range(1, 60):
            fusion.predict(np.eye(4), np.eye(6) * 1e-8, 0.5 * k)
            fusion.observe([Observation("a", 3.0, 0.0)])
            _, cov = fusion.update()
        return float(np.sqrt(cov[3, 3]))  # along the line of sight (body x = map x)
    assert 0.28 < final_sigma(0.3) < 0.31
    assert final_sigma(0.0) < 0.03
    assert final_sigma(0.3, minimum=0.5) < 0.03


def test_common_error_of_an_instant_is_not_averaged_down_by_more_landmarks():
    """A bearing error shared by the landmarks seen together turns the heading like a heading error does: with it
    modelled, the heading stays as uncertain as that error however many landmarks are seen."""
    marks = np.array([[4.0, 0.0], [0.0, 4.0], [-4.0, 0.0], [0.0, -4.0], [3.0, 3.0], [-3.0, 3.0]])
    landmark_map = make_landmark_map([(str(k), m, 0.0) for k, m in enumerate(marks)], "six")
    sightings = [Observation(str(k), float(np.hypot(*m)), float(np.arctan2(m[1], m[0]))) for k, m in enumerate(marks)]
    sigmas = []
    for fast in (0.0, 0.02):
        lm = Config().landmarks.model_copy(update={"common_fast_sigma": [0.0, fast], "common_state": True,
                                                   "offset_state": False, "adapt_count": 0.0})
        fusion = Fusion(Config().model_copy(update={"landmarks": lm}), landmark_map)
        fusion.reset(np.eye(4), np.diag([1e-2, 1e-2, 1.0, 1.0, 1.0, 1e-2]), 0.0)
        fusion.predict(np.eye(4), np.eye(6) * 1e-8, 0.1)
        fusion.observe(sightings)
        _, cov = fusion.update()
        sigmas.append(np.sqrt(planar(np.eye(4), cov)[1][2, 2]))
    assert sigmas[0] < 0.015 and sigmas[1] > 0.02, sigmas


def _circle_world(rng, steps=150):
    """A robot on a 3 m circle; odometry 10% long and noisy; three of six landmarks seen each step."""
    marks = np.array([[4.0, 0.0], [0.0, 4.5], [-4.0, 0.5], [0.5, -4.0], [3.0, 3.0], [-3.0, -3.0]])
    angles = np.linspace(0, 1.6 * np.pi, steps)
    truth = np.column_stack([3 * np.cos(angles), 3 * np.sin(angles), angles + np.pi / 2])
    sightings = []
    for x in truth:
        d = marks - x[:2]
        near = np.argsort(np.hypot(*d.T))[:3]
        sightings.append([Observation(str(k), float(np.hypot(*d[k]) + rng.normal(0, 0.05)),
                                      float(np.arctan2(d[k, 1], d[k, 0]) - x[2] + rng.normal(0, 0.02)))
                          for k in near])
    return marks, truth, sightings


def _run(config, marks, truth, sightings, odometry_sigma, rng):
    landmark_map = make_landmark_map([(str(k), m, 0.0) for k, m in enumerate(marks)], "synthetic")
    fusion = Fusion(config, landmark_map)
    pose = lambda x: pose_from_xyzrpy(x[0], x[1], 0.0, 0.0, 0.0, x[2])  # noqa: E731
    fusion.reset(pose(truth[0]), np.eye(6) * 1e-6, 0.0)
    errors, dead = [], pose(truth[0])
    for k in range(1, len(truth)):
        true_inc = inverse(pose(truth[k - 1])) @ pose(truth[k])
        noisy = true_inc.copy()
        noisy[:2, 3] *= 1.1
        noisy[:2, 3] += rng.normal(0, 0.01, 2)
        noisy = noisy @ pose_from_xyzrpy(0, 0, 0, 0, 0, rng.normal(0, 0.01))
        dead = dead @ noisy
        cov = np.diag([1e-4, 1e-4, odometry_sigma[1] ** 2, odometry_sigma[0] ** 2, odometry_sigma[0] ** 2, 1e-4])
        fusion.predict(noisy, cov, float(k))
        fusion.observe(sightings[k])
        T, _ = fusion.update()
        errors.append([np.hypot(*(T[:2, 3] - truth[k, :2])), np.hypot(*(dead[:2, 3] - truth[k, :2]))])
    e = np.array(errors)
    return np.sqrt(np.mean(e**2, axis=0))


def test_fused_estimate_beats_odometry_alone_and_landmarks_alone():
    rng = np.random.default_rng(3)
    marks, truth, sightings = _circle_world(rng)
    lm = Config().landmarks.model_copy(update={"range": Config().landmarks.range.model_copy(update={"sigma": 0.05}),
                                               "bearing": Config().landmarks.bearing.model_copy(update={"sigma": 0.02}),
                                               "reassociate": False})
    config = Config().model_copy(update={"landmarks": lm})
    fused, dead = _run(config, marks, truth, sightings, (0.02, 0.015), np.random.default_rng(4))
    landmarks_only, _ = _run(config, marks, truth, sightings, (10.0, 10.0), np.random.default_rng(4))
    assert dead > 0.3, dead
    assert fused < 0.8 * landmarks_only and fused < 0.2 * dead, (fused, landmarks_only, dead)


def test_rejected_sightings_never_touch_the_smoother():
    config = Config()
    landmark_map = make_landmark_map([("a", [3.0, 0.0], 0.0), ("b", [0.0, 3.0], 0.0)], "two")
    fusion = Fusion(config, landmark_map)
    fusion.reset(np.eye(4), np.eye(6) * 1e-4, 0.0)
    inc = pose_from_xyzrpy(0.1, 0, 0, 0, 0, 0)
    fusion.predict(inc, increment_covariance(inc, 0.1, config.motion), 0.1)
    before = fusion.T.copy()
    fusion.observe([Observation("robot2", 1.0, 0.0), Observation("a", 0.5, 1.0)])  # unknown id, far off its gate
    T, cov = fusion.update()
    np.testing.assert_allclose(T, before, atol=1e-9)
    assert fusion.rejected["unknown_id"] == 1 and fusion.rejected["gate"] == 1 and fusion.accepted == 0
    with pytest.raises(FieldlocError) as e:
        fusion.predict(inc, increment_covariance(inc, 0.1, config.motion), 0.05)
    assert e.value.code == "OUT_OF_ORDER"
    fusion.predict(inc, increment_covariance(inc, 0.1, config.motion), 0.2)
    fusion.observe([Observation("a", 2.8, 0.0)])
    T, cov = fusion.update()
    assert fusion.accepted == 1 and np.all(np.linalg.eigvalsh(cov) > 0)


def test_a_landmarks_states_leave_the_window_once_its_bias_no_longer_links():
    lm = Config().landmarks
    lm = lm.model_copy(update={"range": lm.range.model_copy(update={"sigma_correlated": 0.05, "tau": 1.0}),
                               "bearing": lm.bearing.model_copy(update={"sigma_correlated": 0.01, "tau": 0.5})})
    fusion = Fusion(Config().model_copy(update={"landmarks": lm}),
                    make_landmark_map([("a", [3.0, 0.0], 0.01), ("b", [0.0, 3.0], 0.0)], "two"))
    fusion.reset(np.eye(4), np.eye(6) * 1e-4, 0.0)
    still = np.eye(4)
    span = -np.log(1e-3) * 1.0  # the longer time constant: a sighting after this is no longer linked
    stamps = np.arange(0.5, span + 2.0, 0.5)
    for stamp in stamps:
        fusion.predict(still, np.eye(6) * 1e-6, float(stamp))
        fusion.observe([Observation("a", 3.0, 0.0)] if stamp == 0.5 else [Observation("b", 3.0, np.pi / 2)])
        fusion.update()
    assert fusion.accepted == len(stamps)
    # a's only bias state and its position state (its map sigma 0.01 m), both made at 0.5 s, are marginalised out
    estimate = fusion._isam.calculateEstimate()
    assert not estimate.exists(gtsam.symbol_shorthand.B(0)) and not estimate.exists(gtsam.symbol_shorthand.M(0))
    assert fusion.map.index("a") not in fusion._bias and fusion.map.index("a") not in fusion._landmark
    fusion.predict(still, np.eye(6) * 1e-6, float(stamps[-1] + 0.5))
    fusion.observe([Observation("a", 3.0, 0.0)])  # fresh states from the priors, not links to gone ones
    T, cov = fusion.update()
    assert fusion.accepted == len(stamps) + 1 and np.all(np.linalg.eigvalsh(cov) > 0)
    assert fusion._isam.calculateEstimate().exists(gtsam.symbol_shorthand.M(1))


def test_planar_covariance_of_a_rotated_pose():
    T = pose_from_xyzrpy(1.0, 2.0, 0.0, 0.0, 0.0, np.pi / 2)
    cov = np.diag([1e-6, 1e-6, 0.01, 0.04, 0.01, 1e-6])  # body x sigma 0.2, body y 0.1
    x, c = planar(T, cov)
    np.testing.assert_allclose(x, [1.0, 2.0, np.pi / 2])
    np.testing.assert_allclose(np.diag(c), [0.01, 0.04, 0.01], atol=1e-12)  # body x is map y after 90 deg


def test_integrate_velocity_is_exact_on_a_circle():
    commands = np.array([[0.0, 1.0, 0.5], [1.0, 1.0, 0.5], [2.0, 1.0, 0.5]])
    x = integrate_velocity(commands, np.zeros(3), np.array([0.0, 1.5, 4.0]))
    r = 2.0  # v / w; centre (0, 2)
    for (px, py, th), t in zip(x, (0.0, 1.5, 4.0)):
        assert th == pytest.approx(np.arctan2(np.sin(0.5 * t), np.cos(0.5 * t)))
        assert np.hypot(px, py - r) == pytest.approx(r)
        assert px == pytest.approx(r * np.sin(0.5 * t))


@pytest.mark.slow
@pytest.mark.skipif(not MRCLAM.is_dir(), reason="shared MRCLAM data not found")
def test_real_mrclam_first_minutes_of_robot1_within_bounds():
    from fieldloc.service.bench import landmarks as bl
    from fieldloc.service.datasets.mrclam import open_mrclam

    log = open_mrclam(MRCLAM)
    config = bl.fit_leave_one_out(log, 1, Config())
    r = log.robots[1]
    end = r.odometry[0, 0] + 300.0
    short = dataclasses.replace(r, odometry=r.odometry[r.odometry[:, 0] < end],
                                measurements=r.measurements[r.measurements[:, 0] < end])
    log.robots = {**log.robots, 1: short}
    run = bl.run_fused(log, 1, config, log.landmarks)
    score = bl.score_fused(log, 1, run)
    dead = bl.score_dead_reckoning(log, 1)
    assert score["epochs_scored"] > 500
    assert dead["ate_rmse_m"] > 0.5 and score["ate_rmse_m"] < 0.08, (score, dead)
    assert run["rejected"]["other_robot"] > 0 and 1.0 < score["nees_mean"] < 20.0


@pytest.fixture(scope="module")
def small_mrclam(tmp_path_factory):
    """The first 200 s of robots 1-3 of the real log, unzipped into a folder."""
    from fieldloc.service.datasets.mrclam import _read_files

    out = tmp_path_factory.mktemp("mrclam")
    texts = _read_files(MRCLAM)
    for name in ("Barcodes.dat", "Landmark_Groundtruth.dat"):
        (out / name).write_text(texts[name])
    start = np.loadtxt(texts["Robot1_Odometry.dat"].splitlines(), comments="#")[0, 0]
    for n in (1, 2, 3):
        for kind in ("Odometry", "Measurement", "Groundtruth"):
            table = np.loadtxt(texts[f"Robot{n}_{kind}.dat"].splitlines(), comments="#")
            np.savetxt(out / f"Robot{n}_{kind}.dat", table[table[:, 0] < start + 200], fmt="%.6f")
    return out


@pytest.mark.slow
@pytest.mark.skipif(not MRCLAM.is_dir(), reason="shared MRCLAM data not found")
def test_cli_bench_landmarks_and_calibrate(small_mrclam, tmp_path):
    from conftest import fieldloc

    out = fieldloc("bench-landmarks", small_mrclam, "--robot", 2, "--json", tmp_path / "b.json",
                   "--plot", tmp_path / "b.png")
    assert out.returncode == 0, out.stderr
    result = json.loads((tmp_path / "b.json").read_text())
    assert result["robot"] == 2 and set(result["rejected"]) >= {"other_robot", "unknown_barcode", "gate"}
    for name in ("fused", "fused_corrected"):
        assert set(result[name]) >= {"ate_rmse_m", "ate_rmse_10hz_m", "mean_yaw_err_deg", "nees_mean", "nees_median",
                                     "nees_xy_mean", "ms_per_update", "outliers_rejected"}
        assert result[name]["ate_rmse_m"] < result["dead_reckoning"]["ate_rmse_m"]
    assert (tmp_path / "b.png").read_bytes()[:4] == b"\x89PNG" and "fused" in out.stdout
    out = fieldloc("calibrate", "motion", small_mrclam, "--exclude", 1, "-o", tmp_path / "fit.yaml")
    assert out.returncode == 0, out.stderr
    fitted = load_config(tmp_path / "fit.yaml")
    assert 0.7 < fitted.motion.velocity_scale[0] < 1.0 and fitted.landmarks.bearing.sigma > 0
    bad = fieldloc("bench-landmarks", small_mrclam, "--robot", 9)
    assert bad.returncode != 0 and "ROBOT_UNKNOWN" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    missing = fieldloc("bench-landmarks", tmp_path)
    assert missing.returncode != 0 and "DATASET_INVALID" in missing.stderr and "Barcodes.dat" in missing.stderr
