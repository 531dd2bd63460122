"""The fused tracker on the synthetic street: started from landmark bearings alone, then scans and sightings."""

import numpy as np
import pytest

from fieldloc.landmarks.fused import FusedLocalizer, make_tracker
from fieldloc.landmarks.landmark_map import make_landmark_map
from fieldloc.landmarks.observations import LandmarkMessage, Observation, parse_landmark_message
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.field import LikelihoodField
from fieldloc.matching.localizer import Localizer
from fieldloc.matching.maps import merge_scans
from fieldloc.matching.se3 import inverse, pose_error
from fieldloc.matching.states import State
from fieldloc.service.config import Config
from fieldloc.service.datasets.synthetic import LIDAR_HEIGHT, simulate_dataset

POLES = np.array([[2.0, -6.0], [12.0, 6.5], [20.0, -6.0], [28.0, 7.0], [36.0, -6.5]])


@pytest.fixture(scope="module")
def street():
    scans, poses = simulate_dataset(14, seed=0)
    config = Config()
    map_points = merge_scans(zip(scans[0::2], poses[0::2]), config.map.voxel, 1.5, 80.0)
    return LikelihoodField.build(map_points, config.field), scans[1::2], poses[1::2]


def _sightings(T_map_lidar, rng, stamp):
    observations = []
    for k, (x, y) in enumerate(POLES):
        p = inverse(T_map_lidar) @ np.array([x, y, LIDAR_HEIGHT, 1.0])
        r = float(np.hypot(p[0], p[1]))
        if r < 30:
            observations.append(Observation(f"pole{k}", r + rng.normal(0, 0.05),
                                            float(np.arctan2(p[1], p[0])) + rng.normal(0, 0.01)))
    return LandmarkMessage(stamp, observations)


def test_fused_localizer_starts_from_landmarks_and_tracks(street):
    field, scans, poses = street
    landmark_map = make_landmark_map([(f"pole{k}", [x, y, LIDAR_HEIGHT], 0.0) for k, (x, y) in enumerate(POLES)],
                                     "poles")
    config = Config()
    tracker = FusedLocalizer(field, config, landmark_map)
    rng = np.random.default_rng(0)
    assert tracker.state == State.WAITING_FOR_POSE
    assert tracker.add_landmarks(_sightings(poses[0], rng, 0.0)) == {}
    assert tracker.state == State.TRACKING
    start = tracker.fusion.T
    assert pose_error(poses[0], start)[0] < 0.5 and pose_error(poses[0], start)[1] < 2.0
    errors = []
    for k, (points, T_gt) in enumerate(zip(scans, poses)):
        if k:
            tracker.add_landmarks(_sightings(T_gt, rng, 0.2 * k - 0.05))
        est = tracker.step(points, f"sim{k}", stamp=0.2 * k)
        errors.append(pose_error(T_gt, est.T_map_lidar)[0])
        assert np.all(np.linalg.eigvalsh(est.covariance) > 0)
    assert max(errors) < 0.3, errors  # the matcher alone is about 0.15 m off along this street
    assert tracker.fusion.accepted > 10 and tracker.fusion.rejected["gate"] <= 2
    with pytest.raises(FieldlocError) as e:
        tracker.step(scans[0], "late", stamp=0.1)
    assert e.value.code == "OUT_OF_ORDER"
    assert tracker.add_landmarks(parse_landmark_message({"stamp": 0.0, "observations": [
        {"id": "pole0", "range": 3.0, "bearing": 0.1}, {"id": "x", "range": -1.0, "bearing": 0.0}]}, "m")) == {
        "OBSERVATION_INVALID": 1, "OUT_OF_ORDER": 1}


def test_make_tracker_follows_the_config(street, tmp_path):
    """The factory wraps the config's tracker in the recovery state machine; only the fused one takes landmarks,
    and a plain one refuses them. Without a ground map there is no relocaliser."""
    field = street[0]
    plain = make_tracker(field, Config())
    assert isinstance(plain.tracker, Localizer) and plain.relocalizer is None and not plain.fuses_landmarks
    with pytest.raises(FieldlocError) as e:
        plain.add_landmarks(LandmarkMessage(0.0, [], []))
    assert e.value.code == "LANDMARKS_UNUSED"
    (tmp_path / "poles.csv").write_text("id,x,y\na,1,2\n")
    config = Config.model_validate({"fusion": {"enabled": True}, "landmarks": {"map": str(tmp_path / "poles.csv")}})
    recovering = make_tracker(field, config)
    tracker = recovering.tracker
    assert recovering.fuses_landmarks and not hasattr(recovering, "fusion")
    assert isinstance(tracker, FusedLocalizer) and tracker.fusion.map.ids == ("a",)
    with pytest.raises(FieldlocError) as e:
        tracker.localizer.reset(np.eye(4)) or tracker.step(street[1][0], "s")
    assert e.value.code == "STAMP_MISSING"


def test_localizer_falls_back_to_constant_velocity_when_kiss_slips(street):
    """KISS-ICP sees almost no motion along this street (the synthetic corridor). Predicting from its own increment
    (odometry.predict_from_track off), it slips; with stamps, the Localizer matches from the track's constant
    velocity too, keeps the likelier match and restarts the odometry. With the default, KISS-ICP is predicted from
    the track's velocity and does not slip: no restart. A dropped scan (a gap of two intervals) is bridged both
    ways."""
    field, scans, poses = street
    keep = [0, 1, 2, 4, 5, 6]  # scan 3 dropped
    own = Config.model_validate({"odometry": {"predict_from_track": False}})
    for config, stamps, restarts in ((own, True, "some"), (own, False, "none"), (Config(), True, "none")):
        localizer = Localizer(field, config)
        localizer.reset(poses[0])
        errors = [pose_error(poses[k], localizer.step(scans[k], f"sim{k}", 0.2 * k if stamps else None).T_map_lidar)[0]
                  for k in keep]
        if stamps:
            assert max(errors) < 0.3, errors
        # without stamps there is no velocity to fall back on
        assert (localizer.odometry_restarts >= 1) if restarts == "some" else localizer.odometry_restarts == 0


def test_sightings_moved_into_the_scan_frame():
    """A sighting taken from pose A, moved into pose B's frame, equals the sighting taken from B (planar and 3D)."""
    from fieldloc.landmarks.fused import sightings_in_frame
    from fieldloc.matching.se3 import pose_from_xyzrpy

    landmark = np.array([12.0, 4.0, 1.5])
    A = pose_from_xyzrpy(1.0, 0.5, 1.5, 0.0, 0.0, 0.3)
    B = A @ pose_from_xyzrpy(1.2, 0.1, 0.0, 0.0, 0.0, 0.08)  # 0.1 s later at 12 m/s, turning

    def seen(T, elevation):
        p = inverse(T) @ np.append(landmark, 1.0)
        if not elevation:
            return Observation("l", float(np.hypot(p[0], p[1])), float(np.arctan2(p[1], p[0])))
        r = float(np.linalg.norm(p[:3]))
        return Observation("l", r, float(np.arctan2(p[1], p[0])), float(np.arcsin(p[2] / r)))

    for elevation in (False, True):
        moved = sightings_in_frame([seen(A, elevation)], inverse(B) @ A)[0]
        direct = seen(B, elevation)
        assert moved.range == pytest.approx(direct.range, abs=1e-9)
        assert moved.bearing == pytest.approx(direct.bearing, abs=1e-12)
        assert moved.id == "l" and (moved.elevation is None) == (not elevation)
        if elevation:
            assert moved.elevation == pytest.approx(direct.elevation, abs=1e-12)
    assert abs(seen(A, False).bearing - seen(B, False).bearing) > 0.05  # the motion matters
