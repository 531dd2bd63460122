"""`fieldloc calibrate sensor`: bad input, a small real run (KITTI scans 30-41), and the angle-dependent endpoint
model's weights in the matcher."""

import math
import shutil

import numpy as np
import pytest
import yaml

from fieldloc.matching.config import AngleBin, FieldConfig, FieldLevel, MatcherConfig, ModelConfig
from fieldloc.matching.field import LikelihoodField
from fieldloc.matching.matcher import ScanMatcher
from fieldloc.service.config import load_config

from conftest import fieldloc

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def kitti12_map(kitti12, tmp_path_factory):
    path = tmp_path_factory.mktemp("calibrate") / "map.pcd"
    run = fieldloc("map", "build", kitti12, "--every", "2", "-o", path)
    assert run.returncode == 0, run.stderr
    return path


def test_no_poses_is_one_line_and_writes_nothing(kitti12, kitti12_map, tmp_path):
    folder = tmp_path / "noposes"
    shutil.copytree(kitti12 / "scans", folder / "scans")
    out = tmp_path / "out.yaml"
    run = fieldloc("calibrate", "sensor", folder, "--map", kitti12_map, "-o", out)
    assert run.returncode == 2 and "CALIBRATION_NO_POSES" in run.stderr
    assert len(run.stderr.strip().splitlines()) == 1 and not out.exists()


def test_missing_map_and_bad_scan_ranges_are_errors(kitti12, kitti12_map, tmp_path):
    out = tmp_path / "out.yaml"
    run = fieldloc("calibrate", "sensor", kitti12, "--map", tmp_path / "nothing.pcd", "-o", out)
    assert run.returncode == 2 and "MAP_UNREADABLE" in run.stderr and not out.exists()
    for bad in ("1:5", "13-21"):  # not A-B; beyond the 12 scans
        run = fieldloc("calibrate", "sensor", kitti12, "--map", kitti12_map, "--learn", bad, "-o", out)
        assert run.returncode == 2 and "CALIBRATION_SCANS" in run.stderr and not out.exists()


def test_small_real_run(kitti12, kitti12_map, tmp_path):
    out, plots = tmp_path / "sensor.yaml", tmp_path / "plots"
    # learn on the odd scans 1-5, score on 7-11; so few samples a bin that every bin is merged into one, and said
    run = fieldloc("calibrate", "sensor", kitti12, "--map", kitti12_map, "--learn", "1-5", "--evaluate", "7-11",
                   "--beams", "400", "--by-angle", "--min-samples", "100000", "--plot", plots, "-o", out,
                   "--json", tmp_path / "fit.json")
    assert run.returncode == 0, run.stderr
    assert run.stderr.count("merged with") == 5
    config = load_config(out)  # loads as a config; only the fitted sections are in it
    assert set(yaml.safe_load(out.read_text())) == {"beam", "model", "field"}
    b = config.beam
    assert b.z_hit + b.z_short + b.z_max + b.z_rand == pytest.approx(1.0)
    assert b.z_max == pytest.approx(0.0, abs=1e-6)  # the scans are cropped at 80 m: no max-range readings
    assert 0.02 < b.sigma_hit < 2.0 and 0.02 < config.field.levels[-1].sigma_hit < 0.5
    assert [a.up_to_deg for a in config.beam.by_angle] == [90.0] and len(config.model.by_angle) == 1
    report = yaml.safe_load((tmp_path / "fit.json").read_text())
    assert report["learn_beams"] == 3 * 400 and report["evaluate_beams"] == 3 * 400
    # the fit beats the defaults on the scans it was not learned on
    for name in ("beam", "endpoint"):
        ll = report[name]["log_likelihood"]
        assert ll["learned"] > ll["default"]
    assert sorted(p.name for p in plots.iterdir()) == ["beam_0-90deg.png", "beam_all_angles.png",
                                                       "endpoint_0-90deg.png", "endpoint_all_angles.png"]


def test_angle_weights_of_the_matcher():
    g = np.arange(-10, 10.001, 0.1)
    x, y = np.meshgrid(g, g)
    field = LikelihoodField.build(np.c_[x.ravel(), y.ravel(), np.zeros(x.size)],
                                  FieldConfig(levels=[FieldLevel(resolution=0.2, sigma_hit=0.15, surface=True)]))
    bins = [AngleBin(up_to_deg=45, sigma_hit=0.1, z_hit=0.9, z_rand=0.1),
            AngleBin(up_to_deg=90, sigma_hit=0.3, z_hit=0.9, z_rand=0.1)]
    matcher = ScanMatcher(field, MatcherConfig(), ModelConfig(by_angle=bins))
    T = np.eye(4)
    T[2, 3] = 2.0
    a = math.radians(60)  # 60 deg from the normal: the plane at 2 / cos(60 deg) = 4 m
    points = np.array([[0.0, 0.0, -2.0], [4 * math.sin(a), 0.0, -4 * math.cos(a)], [5.0, 0.0, 0.0]])
    w = matcher.angle_weights(field.levels[-1], points, T)
    # straight down: (0.15 / 0.1)^2; at 60 deg: (0.15 / 0.3)^2; level, 2 m above the plane (saturated): 1
    assert w == pytest.approx([2.25, 0.25, 1.0], abs=1e-6)
