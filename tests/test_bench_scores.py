"""`fieldloc bench`'s scores on hand-made poses: the lidar-frame mean error, the NEES with the ground truth's noise,
groundtruth.yaml (no bench run: the pure helpers of offline/metrics.py and the dataset reader)."""

import shutil

import numpy as np
import pytest

from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.se3 import pose_error, pose_from_xyzrpy, se3_exp
from fieldloc.service.bench.matching import format_table
from fieldloc.service.datasets.kitti import open_dataset, read_groundtruth_noise
from fieldloc.service.offline.metrics import (
    groundtruth_covariance,
    mean_signed_error,
    nees,
    p1_scores,
    p2_scores,
    signed_error,
)

from conftest import KITTI


def test_signed_error_is_in_the_lidar_frame_of_the_ground_truth():
    """Ground truth yawed 90 deg, the estimate 0.1 m ahead along the lidar's x: world +y, lidar [0.1, 0, 0]."""
    T_gt = pose_from_xyzrpy(5.0, -3.0, 1.0, 0, 0, np.pi / 2)
    T_est = T_gt @ pose_from_xyzrpy(0.1, 0, 0, 0, 0, 0)
    np.testing.assert_allclose(T_est[:3, 3] - T_gt[:3, 3], [0, 0.1, 0], atol=1e-12)  # the world-frame offset
    xyz, rot = signed_error(T_gt, T_est)
    np.testing.assert_allclose(xyz, [0.1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(rot, [0, 0, 0], atol=1e-12)
    # a signed rotation: the estimate yawed -0.5 deg and pitched +0.2 deg about the ground truth's lidar axes
    xyz, rot = signed_error(T_gt, T_gt @ pose_from_xyzrpy(0, 0, 0, 0, 0, np.radians(-0.5)))
    np.testing.assert_allclose(rot, [0, 0, -0.5], atol=1e-9)
    xyz, rot = signed_error(T_gt, T_gt @ pose_from_xyzrpy(0, 0, 0, 0, np.radians(0.2), 0))
    np.testing.assert_allclose(rot, [0, 0.2, 0], atol=1e-9)


def test_mean_signed_error_keeps_the_sign_and_p1_scores_successes_only():
    truth = [pose_from_xyzrpy(2.0 * k, 0, 0, 0, 0, yaw) for k, yaw in enumerate([0, np.pi / 2, np.pi, -np.pi / 2])]
    offsets = [(0.1, -0.02, 0.0), (0.1, 0.02, 0.01), (0.1, 0.0, -0.01), (3.0, 0.0, 0.0)]  # the last one fails P1
    est = [T @ pose_from_xyzrpy(*d, 0, 0, 0) for T, d in zip(truth, offsets)]
    errors = {i: pose_error(a, b) for i, (a, b) in enumerate(zip(truth, est))}
    signed = {i: signed_error(a, b) for i, (a, b) in enumerate(zip(truth, est))}
    assert mean_signed_error([]) == (None, None)
    p1 = p1_scores(errors, [1.0] * 4, [0.5] * 4, signed)
    assert p1["failed"] == [3] and p1["success_rate"] == 0.75
    np.testing.assert_allclose(p1["mean_error_xyz_m"], [0.1, 0, 0], atol=1e-12)  # not the world frame's ~[0, 0, 0]
    np.testing.assert_allclose(p1["mean_error_rpy_deg"], [0, 0, 0], atol=1e-12)
    p2 = p2_scores(errors, [1.0] * 4, [2.0] * 4, signed)  # every scored scan, the failure included
    np.testing.assert_allclose(p2["mean_error_xyz_m"], [0.825, 0, 0], atol=1e-12)
    assert "nees_mean" not in p2 and "nees_median" not in p2  # no covariance, no NEES
    p2 = p2_scores(errors, [1.0] * 4, [2.0] * 4, signed, [1.0, 2.0, 6.0, 7.0])
    assert p2["nees_mean"] == 4.0 and p2["nees_median"] == 4.0
    p1_none = p1_scores({0: (1.0, 0.0)}, [1.0], [1.0], {0: signed[0]})
    assert p1_none["mean_error_xyz_m"] is None and p1_none["mean_error_rpy_deg"] is None
    result = {"dataset": "d", "hard": False, "queries_scored": 4, "map": {"points": 1, "build_s": 0.0},
              "field": {"bytes": 1, "build_s": 0.0, "load_s": 0.0}, "groundtruth_sigma": {"trans_m": 0.03,
                                                                                          "rot_deg": 0.15},
              "methods": {"fieldloc": {"p1": p1, "p2": p2}}, "skipped": {}}
    table = format_table(result)
    assert "P2 NEES" in table and "    4.00" in table and "P2 [+0.825, +0.000, +0.000]" in table
    assert "0.03 m, 0.15 deg" in table


def test_nees_against_a_hand_computed_value():
    T_est = pose_from_xyzrpy(10.0, 4.0, 0.5, 0.01, -0.02, 1.3)
    xi = np.array([0.01, 0.0, 0.0, 0.1, 0.0, 0.0])  # (rx, ry, rz, x, y, z), right perturbation
    T_gt = T_est @ se3_exp(xi)
    P = np.diag([1e-4, 1e-4, 1e-4, 0.01, 0.01, 0.01])
    assert nees(T_est, T_gt, P) == pytest.approx(0.01**2 / 1e-4 + 0.1**2 / 0.01, rel=1e-9)  # = 2, exact poses
    assert nees(T_est, T_gt, P, None) == pytest.approx(2.0, rel=1e-9)
    rot_var, trans_var = np.radians(0.15) ** 2, 0.03**2  # the shared KITTI folder's groundtruth.yaml
    expected = 0.01**2 / (1e-4 + rot_var) + 0.1**2 / (0.01 + trans_var)
    assert expected == pytest.approx(1.853, abs=1e-3)
    assert nees(T_est, T_gt, P, (0.03, 0.15)) == pytest.approx(expected, rel=1e-9)
    np.testing.assert_allclose(np.diag(groundtruth_covariance((0.03, 0.15))), [rot_var] * 3 + [trans_var] * 3)
    assert not groundtruth_covariance(None).any()
    # a correlated covariance: against the textbook e^T P^-1 e
    A = np.random.default_rng(3).normal(size=(6, 6))
    P = A @ A.T * 1e-3 + np.eye(6) * 1e-4
    assert nees(T_est, T_gt, P, (0.03, 0.15)) == pytest.approx(
        xi @ np.linalg.inv(P + np.diag([rot_var] * 3 + [trans_var] * 3)) @ xi, rel=1e-9)


def test_groundtruth_yaml_read_and_refused(tmp_path):
    assert open_dataset(KITTI).gt_sigma == (0.03, 0.15)  # the shared key frames' file
    root = tmp_path / "data"
    (root / "scans").mkdir(parents=True)
    shutil.copy(KITTI / "scans" / "000000.laz", root / "scans")
    assert open_dataset(root).gt_sigma is None  # no file: exact poses
    gt = root / "groundtruth.yaml"
    gt.write_text("sigma_trans_m: 0.05\nsigma_rot_deg: 0\n")
    assert open_dataset(root).gt_sigma == (0.05, 0.0)
    assert read_groundtruth_noise(gt) == (0.05, 0.0)
    bad = {"sigma_trans_m: [0.03\n": "not valid YAML",
           "": "expected a mapping",
           "- 0.03\n- 0.15\n": "expected a mapping",
           "sigma_trans_m: 0.03\n": "missing key 'sigma_rot_deg'",
           "sigma_rot_deg: 0.15\n": "missing key 'sigma_trans_m'",
           "sigma_trans_m: 0.03\nsigma_rot_deg: 0.15\nsigma_z_m: 0.1\n": "unknown key 'sigma_z_m'",
           "sigma_trans_m: -0.03\nsigma_rot_deg: 0.15\n": "sigma_trans_m: expected a finite number >= 0",
           "sigma_trans_m: 0.03\nsigma_rot_deg: -1\n": "sigma_rot_deg: expected a finite number >= 0",
           "sigma_trans_m: .nan\nsigma_rot_deg: 0.15\n": "sigma_trans_m: expected a finite number >= 0",
           "sigma_trans_m: 0.03\nsigma_rot_deg: .inf\n": "sigma_rot_deg: expected a finite number >= 0",
           "sigma_trans_m: '0.03'\nsigma_rot_deg: 0.15\n": "sigma_trans_m: expected a number",
           "sigma_trans_m: true\nsigma_rot_deg: 0.15\n": "sigma_trans_m: expected a number"}
    for text, why in bad.items():
        gt.write_text(text)
        for read in (lambda: read_groundtruth_noise(gt), lambda: open_dataset(root)):
            with pytest.raises(FieldlocError) as e:
                read()
            assert e.value.code == "GROUNDTRUTH_INVALID", text
            assert str(gt) in e.value.message and why in e.value.message, (text, e.value.message)
            assert "\n" not in str(e.value), text
    gt.unlink()
    gt.mkdir()  # unreadable: a folder
    with pytest.raises(FieldlocError) as e:
        open_dataset(root)
    assert e.value.code == "GROUNDTRUTH_INVALID" and "unreadable" in e.value.message and str(gt) in e.value.message
    gt.rmdir()
    gt.write_bytes(b"\xff\xfe\x00bad")  # not text
    with pytest.raises(FieldlocError) as e:
        read_groundtruth_noise(gt)
    assert e.value.code == "GROUNDTRUTH_INVALID" and str(gt) in e.value.message
