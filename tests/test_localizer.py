"""The Localizer's wider search on real KITTI scans: a prediction far off in yaw and position is recovered when the
match fits poorly, and only then."""

import numpy as np
import pytest

from fieldloc.matching.config import Config
from fieldloc.matching.field import LikelihoodField
from fieldloc.matching.localizer import Localizer
from fieldloc.matching.se3 import pose_error, pose_from_xyzrpy
from fieldloc.service.dataset import dataset_map, open_dataset

from conftest import KITTI


@pytest.fixture(scope="module")
def kitti_field(kitti12):
    ds = open_dataset(kitti12)
    config = Config()
    points = dataset_map(ds, range(0, len(ds), 2), config.map.voxel, 1.5, 80.0, progress=False)
    return ds, LikelihoodField.build(points, config.field)


@pytest.mark.parametrize("yaw_deg, dx", [(100.0, 2.0), (-75.0, -3.0)])
def test_search_recovers_a_prediction_far_off(kitti_field, yaw_deg, dx):
    ds, field = kitti_field
    start = ds.poses[1] @ pose_from_xyzrpy(dx, 1.0, 0.0, 0.0, 0.0, np.radians(yaw_deg))
    off = Config().model_copy(update={"localizer": Config().localizer.model_copy(update={"search_below": 0.0})})
    plain = Localizer(field, off)
    plain.reset(start)
    est = plain.step(ds.scan(1), "scan1")
    assert pose_error(ds.poses[1], est.T_map_lidar)[0] > 1.0 and est.match.inlier_fraction < 0.8  # no search
    localizer = Localizer(field, Config())
    localizer.reset(start)
    est = localizer.step(ds.scan(1), "scan1")
    t_err, r_err = pose_error(ds.poses[1], est.T_map_lidar)
    assert t_err < 0.2 and r_err < 1.0 and localizer.searches == 1 and est.match.inlier_fraction > 0.9
    for i in (3, 5):  # tracking goes on from there, without searching
        est = localizer.step(ds.scan(i), f"scan{i}")
        assert pose_error(ds.poses[i], est.T_map_lidar)[0] < 0.2
    assert localizer.searches == 1


@pytest.fixture(scope="module")
def third_turn():
    """The shared keyframes around the third turn: the map of the even scans 150..178 and the dataset."""
    ds = open_dataset(KITTI)
    config = Config()
    points = dataset_map(ds, range(150, 180, 2), config.map.voxel, 1.5, 80.0, progress=False)
    return ds, LikelihoodField.build(points, config.field)


@pytest.mark.parametrize("dropped", [(165, 167), (165, 167, 169), (165, 167, 169, 171, 173)])
def test_dropped_scans_in_a_turn(third_turn, dropped):
    """Odd keyframes through the third turn with 2-5 in a row dropped (6.8-17 m and up to 70 deg between the scans
    matched), as a latest-only service drops them when steps are slow: the track holds."""
    ds, field = third_turn
    localizer = Localizer(field, Config())
    localizer.reset(ds.poses[153])
    for i in range(153, 180, 2):
        if i in dropped:
            continue
        est = localizer.step(ds.scan(i), f"scan{i}", stamp=ds.stamp(i))
        assert pose_error(ds.poses[i], est.T_map_lidar)[0] < 0.3, i


def test_odometry_guess_follows_the_stamps(kitti_field):
    """KISS-ICP's prediction: its last increment scaled to the gap between stamps (twice the gap, twice the
    motion), left to KISS-ICP when off; a restarted KISS-ICP gets the track's constant velocity."""
    ds, field = kitti_field
    localizer = Localizer(field, Config())
    localizer.reset(ds.poses[0])
    for i in range(3):
        localizer.step(ds.scan(i), f"scan{i}", stamp=0.1 * i)
    increment = localizer._odometry.last_increment
    T_cv = localizer._constant_velocity(0.4)  # scan 4 after a dropped scan 3
    guess = localizer._odometry_guess(T_cv, 0.4)
    assert np.linalg.norm(guess[:3, 3]) == pytest.approx(2 * np.linalg.norm(increment[:3, 3]), rel=0.02)
    t_err, r_err = pose_error(guess, increment @ increment)  # exp(2 xi) = exp(xi)^2
    assert t_err < 1e-6 and r_err < 1e-6
    off = Localizer(field, Config.model_validate({"odometry": {"stamp_scaled": False}}))
    off.reset(ds.poses[0])
    for i in range(3):
        off.step(ds.scan(i), f"scan{i}", stamp=0.1 * i)
    assert off._odometry_guess(off._constant_velocity(0.4), 0.4) is None
    localizer._odometry_fresh = True  # as after a restart: the track's motion to the scan's stamp
    assert np.allclose(localizer._odometry_guess(T_cv, 0.4), np.linalg.inv(localizer._T_map_lidar) @ T_cv)
