"""The scores of offline/metrics.py against hand-computed values: ATE, the success and false-tracking thresholds,
P2's figures and evo's APE on trajectories with known errors."""

import numpy as np
import pytest

from fieldloc.matching.se3 import pose_from_xyzrpy
from fieldloc.service.offline.metrics import (
    DIVERGED_M,
    GLOBAL_SUCCESS_DEG,
    GLOBAL_SUCCESS_M,
    SUCCESS_DEG,
    SUCCESS_M,
    ate_rmse,
    evo_scores,
    p2_scores,
    signed_error,
    within,
    wrong,
)


def test_the_protocol_thresholds():
    assert (SUCCESS_M, SUCCESS_DEG, DIVERGED_M) == (0.25, 1.0, 1.0)  # data README's P1 and divergence
    assert (GLOBAL_SUCCESS_M, GLOBAL_SUCCESS_DEG) == (0.5, 2.0)  # SPEC's bench-global


def test_ate_is_the_rmse_of_the_translation_errors():
    assert ate_rmse([3.0, 4.0]) == pytest.approx(np.sqrt(12.5), rel=1e-12)
    assert ate_rmse([0.1] * 5) == pytest.approx(0.1, rel=1e-12)


def test_within_and_wrong_at_their_bounds():
    T = pose_from_xyzrpy(10.0, -4.0, 1.0, 0, 0, 0.3)
    assert within(T, T @ pose_from_xyzrpy(0.49, 0, 0, 0, 0, 0), 0.5, 2.0)
    assert not within(T, T @ pose_from_xyzrpy(0.51, 0, 0, 0, 0, 0), 0.5, 2.0)
    assert not within(T, T @ pose_from_xyzrpy(0, 0, 0, 0, 0, np.radians(2.1)), 0.5, 2.0)
    assert not within(T, None, 0.5, 2.0)  # no pose: no success
    assert not wrong(T, T @ pose_from_xyzrpy(0.9, 0, 0, 0, 0, np.radians(4.9)))
    assert wrong(T, T @ pose_from_xyzrpy(0, 1.1, 0, 0, 0, 0))
    assert wrong(T, T @ pose_from_xyzrpy(0, 0, 0, np.radians(5.5), 0, 0))


def test_p2_scores_by_hand():
    """Errors 0.1, 0.2, 2.0 m: ATE sqrt((0.01 + 0.04 + 4) / 3), max 2.0, diverged with one scan over 1 m."""
    errors = {1: (0.1, 0.5), 3: (0.2, 1.0), 5: (2.0, 3.0)}
    T = np.eye(4)
    signed = {1: signed_error(T, pose_from_xyzrpy(0.1, 0, 0, 0, 0, 0)),
              3: signed_error(T, pose_from_xyzrpy(0, -0.2, 0, 0, 0, 0)),
              5: signed_error(T, pose_from_xyzrpy(2.0, 0, 0, 0, 0, 0))}
    p2 = p2_scores(errors, [1.0, 3.0, 2.0], [4.0, 6.0, 5.0], signed, [1.0, 2.0, 9.0])
    assert p2["ate_rmse_m"] == pytest.approx(np.sqrt(4.05 / 3), rel=1e-12)
    assert p2["max_err_m"] == 2.0 and p2["mean_rot_deg"] == pytest.approx(1.5)
    assert p2["diverged"] is True and p2["scans_over_1m"] == 1
    np.testing.assert_allclose(p2["mean_error_xyz_m"], [0.7, -0.2 / 3, 0.0], atol=1e-12)
    assert (p2["median_ms"], p2["median_step_ms"], p2["nees_mean"], p2["nees_median"]) == (2.0, 5.0, 4.0, 2.0)


def test_evo_scores_on_known_errors():
    """A straight 100-pose path, every estimate 0.2 m to the side and one 1.5 m off: APE RMSE by hand, success is
    within 0.25 m and 1 deg (99 of 100), diverged by the one."""
    truth = [pose_from_xyzrpy(2.0 * k, 0, 0, 0, 0, 0) for k in range(100)]
    est = [T @ pose_from_xyzrpy(0, 1.5 if k == 40 else 0.2, 0, 0, 0, 0) for k, T in enumerate(truth)]
    m, errors = evo_scores(truth, est)
    assert m["ape_trans_rmse_m"] == pytest.approx(np.sqrt((99 * 0.04 + 2.25) / 100), rel=1e-9)
    assert m["ape_rot_mean_deg"] == pytest.approx(0.0, abs=1e-6)
    assert m["success_rate"] == pytest.approx(0.99) and m["max_err_m"] == pytest.approx(1.5)
    assert m["diverged"] is True and m["scans_over_1m"] == 1
    np.testing.assert_allclose(errors[[0, 40]], [0.2, 1.5], atol=1e-9)
    # a constant offset has no relative error: pairs 100 m apart all move together, but the 1.5 m pose does not
    assert m["rpe_trans_pct"] is not None and m["rpe_trans_pct"] > 0
    short, _ = evo_scores(truth[:10], est[:10])  # 18 m of path: no pair 100 m apart
    assert short["rpe_trans_pct"] is None and short["diverged"] is False
