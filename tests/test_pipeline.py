"""The offline pipeline (service/offline/pipeline.py, selection.py) with a fake tracker: the stream stepped in
order, the observers around each step, stopping, held poses, landmark feeding, progress, scan selection and the
initial pose."""

from dataclasses import dataclass, field

import numpy as np
import pytest

from fieldloc.landmarks.observations import LandmarkMessage
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.localizer import Estimate
from fieldloc.matching.se3 import parse_initial_pose, pose_from_xyzrpy
from fieldloc.matching.states import State
from fieldloc.matching.tracker import Tracker
from fieldloc.service.offline.pipeline import Landmarks, Observer, Progress, Scan, run, trajectory
from fieldloc.service.offline.selection import initial_pose, select_scans


class FakeTracker(Tracker):
    """Moves 1 m along x a scan; gives no estimate for the scans named in `blind` (as relocalising without a
    candidate does); takes landmarks."""

    fuses_landmarks = True

    def __init__(self, blind=()):
        self.state, self.blind, self.log = State.WAITING_FOR_POSE, set(blind), []
        self.T = None

    def reset(self, T_map_lidar, covariance=None):
        self.T, self.state = np.array(T_map_lidar, dtype=float), State.TRACKING

    def step(self, points_lidar, name="scan", stamp=None, times=None):
        if self.T is None:
            raise FieldlocError("NO_INITIAL_POSE", f"{name}: no initial pose yet")
        self.log.append(("step", name, stamp, len(points_lidar)))
        self.T = self.T @ pose_from_xyzrpy(1.0, 0, 0, 0, 0, 0)
        if name in self.blind:
            self.state = State.RELOCALISING
            return None
        self.state = State.TRACKING
        return Estimate(self.T.copy(), np.eye(6), None, self.state, 1.0, 0.1, 0.5, 0, stamp)

    def add_landmarks(self, message):
        self.log.append(("landmarks", message.stamp))
        return {}


@dataclass
class Recorder(Observer):
    """Records every hook call."""

    calls: list = field(default_factory=list)

    def before(self, tracker, scan):
        self.calls.append(("before", scan.name))

    def after(self, step):
        self.calls.append(("after", step.k, step.scan.name, step.state))

    def finish(self):
        self.calls.append(("finish",))


def _scans(n):
    return [Scan(10 + k, np.zeros((k + 1, 3)), f"s{k}", 0.1 * k) for k in range(n)]


def test_run_steps_in_order_with_the_observers_around_each_step():
    tracker, recorder = FakeTracker(blind={"s1"}), Recorder()
    tracker.reset(np.eye(4))
    steps = run(tracker, _scans(3), [recorder])
    assert [entry[1:] for entry in tracker.log] == [("s0", 0.0, 1), ("s1", 0.1, 2), ("s2", pytest.approx(0.2), 3)]
    assert recorder.calls == [("before", "s0"), ("after", 0, "s0", State.TRACKING),
                              ("before", "s1"), ("after", 1, "s1", State.RELOCALISING),
                              ("before", "s2"), ("after", 2, "s2", State.TRACKING), ("finish",)]
    assert [s.scan.index for s in steps] == [10, 11, 12] and steps[1].estimate is None
    assert all(s.seconds >= 0 for s in steps)
    # the step without an estimate holds the pose before it; the first holds the start
    poses = trajectory(steps, np.eye(4))
    assert [T[0, 3] for T in poses] == [1.0, 1.0, 3.0]
    assert run(FakeTracker(), [], []) == []  # an empty stream gives no steps
    tracker = FakeTracker(blind={"s0"})
    tracker.reset(pose_from_xyzrpy(5.0, 0, 0, 0, 0, 0))
    assert trajectory(run(tracker, _scans(1)), pose_from_xyzrpy(5.0, 0, 0, 0, 0, 0))[0][0, 3] == 5.0


def test_run_stops_after_until_and_finishes_on_an_error():
    tracker, recorder = FakeTracker(), Recorder()
    tracker.reset(np.eye(4))
    steps = run(tracker, _scans(5), [recorder], until=lambda s: s.estimate.T_map_lidar[0, 3] >= 2.0)
    assert len(steps) == 2 and recorder.calls[-1] == ("finish",)
    recorder = Recorder()
    with pytest.raises(FieldlocError):  # the tracker's error goes through, the observers are finished
        run(FakeTracker(), _scans(2), [recorder])  # never reset: the fake fails on its first step
    assert recorder.calls == [("before", "s0"), ("finish",)]


def test_landmarks_are_fed_up_to_each_scan_stamp_in_order():
    tracker = FakeTracker()
    tracker.reset(np.eye(4))
    messages = [LandmarkMessage(t, []) for t in (-1.0, 0.0, 0.05, 0.1, 0.25)]
    feed = Landmarks(messages)
    seen = []

    class Seen(Observer):
        def after(self, step):
            seen.append([m.stamp for m in feed.seen])

    run(tracker, _scans(3), [feed, Seen()])
    assert [e for e in tracker.log if e[0] == "landmarks"] == [("landmarks", -1.0), ("landmarks", 0.0),
                                                              ("landmarks", 0.05), ("landmarks", 0.1)]
    assert tracker.log.index(("landmarks", 0.1)) < [e[1] for e in tracker.log].index("s1")
    assert seen == [[-1.0, 0.0], [0.05, 0.1], []]
    assert [m.stamp for m in feed.messages] == [0.25]  # after the last scan: never fed
    assert len(messages) == 5  # the caller's list is left as it was


def test_progress_reports_each_step():
    reports = []
    tracker = FakeTracker()
    tracker.reset(np.eye(4))
    run(tracker, _scans(3), [Progress(3, "p", lambda done, total: reports.append((done, total)))])
    assert reports == [(1, 3), (2, 3), (3, 3)]
    assert Progress(3, "p", disable=True).bar is None


@dataclass
class FakeDataset:
    root: str
    n: int
    poses: list | None

    def __len__(self):
        return self.n


def test_scan_selection_and_the_initial_pose():
    poses = [pose_from_xyzrpy(k, 0, 0, 0, 0, 0) for k in range(7)]
    ds = FakeDataset("data", 7, poses)
    assert select_scans(ds, 2, 1) == [1, 3, 5]
    with pytest.raises(FieldlocError) as e:
        select_scans(ds, 1, 7)
    assert e.value.code == "DATASET_EMPTY" and e.value.message == "data: no scans selected (offset 7, every 1)"
    assert initial_pose(ds, [3, 5], None) is poses[3]
    np.testing.assert_allclose(initial_pose(ds, [3], "1 2 3 0 0 90"), pose_from_xyzrpy(1, 2, 3, 0, 0, np.pi / 2),
                               atol=1e-12)
    with pytest.raises(FieldlocError) as e:
        initial_pose(FakeDataset("data", 7, None), [3], None)
    assert e.value.code == "INITIAL_POSE_MISSING"


def test_the_initial_pose_string_in_degrees():
    """R = Rz(yaw) Ry(pitch) Rx(roll), degrees: a yaw of 90 turns x to y, a pitch of 90 turns x to -z."""
    T = parse_initial_pose("1 -2 0.5 0 0 90")
    np.testing.assert_allclose(T[:3, 3], [1, -2, 0.5])
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(parse_initial_pose([0, 0, 0, 0, 90, 0])[:3, :3] @ [1, 0, 0], [0, 0, -1], atol=1e-12)
    T = parse_initial_pose("0 0 0 10 20 30")
    np.testing.assert_allclose(T[:3, :3], pose_from_xyzrpy(0, 0, 0, *np.radians([10, 20, 30]))[:3, :3])
    for bad in ("1 2 3", "1 2 3 4 5 6 7", "a b c d e f", ""):
        with pytest.raises(FieldlocError) as e:
            parse_initial_pose(bad, "--near")
        assert e.value.code == "INITIAL_POSE_INVALID"
        assert e.value.message == f"--near {bad!r}: expected 'x y z roll pitch yaw'"
