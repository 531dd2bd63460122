import gtsam
import numpy as np
import pytest
import yaml

from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.se3 import inverse, pose_error, pose_from_xyzrpy, se3_exp, se3_log
from fieldloc.service.config import Config, load_config

from conftest import ROOT


def test_exp_log_match_gtsam():
    rng = np.random.default_rng(1)
    for _ in range(20):
        xi = rng.normal(0, 1, 6)
        assert np.allclose(se3_exp(xi), gtsam.Pose3.Expmap(xi).matrix(), atol=1e-12)
        assert np.allclose(se3_log(se3_exp(xi)), gtsam.Pose3.Logmap(gtsam.Pose3(se3_exp(xi))), atol=1e-9)
    assert np.allclose(se3_exp(np.array([1e-12, 0, 0, 1, 2, 3]))[:3, 3], [1, 2, 3])


def test_pose_helpers():
    T = pose_from_xyzrpy(1, 2, 3, 0.1, -0.2, 0.3)
    assert np.allclose(T @ inverse(T), np.eye(4))
    # R = Rz(yaw) Ry(pitch) Rx(roll), as GTSAM's Rot3.Ypr(yaw, pitch, roll)
    assert np.allclose(T[:3, :3], gtsam.Rot3.Ypr(0.3, -0.2, 0.1).matrix())
    t, r = pose_error(T, T @ pose_from_xyzrpy(0.3, 0.4, 0, 0, 0, np.radians(2)))
    assert t == pytest.approx(0.5) and r == pytest.approx(2.0)


def test_default_yaml_equals_defaults():
    data = yaml.safe_load((ROOT / "configs" / "default.yaml").read_text())
    assert Config.model_validate(data) == Config()


def test_override_and_unknown_key(tmp_path):
    good = tmp_path / "good.yaml"
    good.write_text("matcher:\n  query_voxel: 0.5\n")
    cfg = load_config(good)
    assert cfg.matcher.query_voxel == 0.5 and cfg.matcher.max_iterations == Config().matcher.max_iterations
    bad = tmp_path / "bad.yaml"
    bad.write_text("matcher:\n  query_voxl: 0.5\n")
    with pytest.raises(FieldlocError, match=r"bad.yaml: matcher.query_voxl: unknown key") as e:
        load_config(bad)
    assert e.value.code == "CONFIG_INVALID"
