"""The Localizer's wider search on real KITTI scans: a prediction far off in yaw and position is recovered when the
match fits poorly, and only then."""

import numpy as np
import pytest

from fieldloc.matching.field import LikelihoodField
from fieldloc.matching.localizer import Localizer
from fieldloc.matching.se3 import pose_error, pose_from_xyzrpy, se3_exp
from fieldloc.service.config import Config
from fieldloc.service.datasets.kitti import dataset_map, open_dataset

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


@pytest.mark.slow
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


def test_odometry_velocity_follows_the_stamps(kitti_field):
    """KISS-ICP's prediction: its last increment over the gap between stamps (twice the gap, twice the motion),
    left to KISS-ICP when off; a restarted KISS-ICP, or any with odometry.predict_from_track (the default), gets
    the track's constant velocity."""
    ds, field = kitti_field
    tracked = Localizer(field, Config())
    tracked.reset(ds.poses[0])
    for i in range(3):
        tracked.step(ds.scan(i), f"scan{i}", stamp=0.1 * i)
    guess = se3_exp(tracked._odometry_velocity(0.4) * 0.2)
    assert np.allclose(guess, np.linalg.inv(tracked._T_map_lidar) @ tracked._constant_velocity(0.4))
    localizer = Localizer(field, Config.model_validate({"odometry": {"predict_from_track": False,
                                                                     "max_iterations": 500}}))
    localizer.reset(ds.poses[0])
    for i in range(3):
        localizer.step(ds.scan(i), f"scan{i}", stamp=0.1 * i)
    increment = localizer._odometry.last_increment
    guess = se3_exp(localizer._odometry_velocity(0.4) * 0.2)  # scan 4 after a dropped scan 3
    assert np.linalg.norm(guess[:3, 3]) == pytest.approx(2 * np.linalg.norm(increment[:3, 3]), rel=1e-3)
    t_err, r_err = pose_error(guess, increment @ increment)  # exp(2 xi) = exp(xi)^2
    assert t_err < 1e-6 and r_err < 1e-6
    off = Localizer(field, Config.model_validate({"odometry": {"stamp_scaled": False, "predict_from_track": False,
                                                               "max_iterations": 500}}))
    off.reset(ds.poses[0])
    for i in range(3):
        off.step(ds.scan(i), f"scan{i}", stamp=0.1 * i)
    assert off._odometry_velocity(0.4) is None
    localizer._restart_odometry(ds.scan(2), None)  # after a restart: the track's own motion to the scan's stamp
    guess = se3_exp(localizer._odometry_velocity(0.4) * 0.2)
    assert np.allclose(guess, np.linalg.inv(localizer._T_map_lidar) @ localizer._constant_velocity(0.4))


@pytest.mark.slow
def test_deskew_by_the_sweep_not_the_gap(kitti_field):
    """A real scan distorted as if taken over a 0.1 s sweep at 10 m/s and 0.5 rad/s: deskewed with the true
    velocity it is the scan seen from the end of the sweep, whatever the gap since the last scan."""
    from scipy.spatial import cKDTree

    from fieldloc.matching.odometry import KissOdometry
    from fieldloc.matching.se3 import se3_log
    ds, _ = kitti_field
    world = ds.scan(0).astype(np.float64)
    world = world[(np.linalg.norm(world, axis=1) > 3.0) & (np.linalg.norm(world, axis=1) < 70.0)]
    times = 0.1 * (np.arctan2(world[:, 1], world[:, 0]) + np.pi) / (2 * np.pi)
    velocity = se3_log(pose_from_xyzrpy(1.0, 0.0, 0.0, 0.0, 0.0, 0.05)) / 0.1
    seen = np.array([np.linalg.inv(se3_exp(velocity * t)) @ np.r_[p, 1.0] for p, t in zip(world, times)])[:, :3]
    end = np.linalg.inv(se3_exp(velocity * np.ptp(times)))  # KISS-ICP deskews to the sweep's last point
    expected = world @ end[:3, :3].T + end[:3, 3]
    deskewed = KissOdometry(Config().odometry).deskew(seen, times, velocity)
    distance, _ = cKDTree(expected).query(deskewed)
    assert len(deskewed) > 0.99 * len(world) and np.median(distance) < 1e-3
    raw, _ = cKDTree(expected).query(seen)
    assert np.median(raw) > 0.05  # the distortion was real (nearest neighbours of a dense scan: a low bound)


def test_odometry_no_match_corrects_keeps_kiss_icps_own_bound():
    """The Localizer's KISS-ICP is bounded (the match corrects it); the relocaliser's and the bench peers' are not."""
    from kiss_icp.config import KISSConfig

    from fieldloc.matching.odometry import KissOdometry, uncorrected
    config = Config().odometry
    full = uncorrected(config)
    assert config.max_iterations == 3 and full.max_iterations == KISSConfig().registration.max_num_iterations
    assert full.model_dump() | {"max_iterations": 3} == config.model_dump()
    assert KissOdometry(full)._kiss.config.registration.max_num_iterations == full.max_iterations
