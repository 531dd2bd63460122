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
