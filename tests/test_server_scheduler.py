"""The scheduler with fake lanes and robots (no Zenoh, no tracker process): a lane's robots take turns, a robot
is never on two workers at once, the lane whose robots drop most hands its next tracking robot to the lane that
drops least, and a dead lane's robots move to the other lanes and resume there from their last published poses
(with real Robot objects, fake publishers)."""

import logging
import threading
import time
from collections import deque

from fieldloc.matching.states import State
from fieldloc.service.server.inbox import Limits
from fieldloc.service.server.robot import Context, Robot
from fieldloc.service.server.scheduler import Scheduler
from fieldloc.matching.codes import Code
from fieldloc.service.transport.contract import ErrorRecord, Input
from fieldloc.service.transport.track import Outcome
from fieldloc.service.transport.trackers import FORGET


def wait_until(predicate, timeout: float = 5.0) -> None:
    end = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.002)


class FakeLane:
    def __init__(self, answer=None):
        self.calls: list[tuple[str, str]] = []
        self.answer = answer or (lambda robot, kind: Outcome(State.TRACKING))

    def handle(self, robot: str, kind: str, payload: bytes) -> Outcome:
        self.calls.append((robot, kind))
        return self.answer(robot, kind)

    def close(self) -> None:
        pass


class FakeRobot:
    """A scheduler job: inputs queued in advance; `work` records (robot, kind, lane) and how many workers hold it."""

    def __init__(self, name: str, lane: int, inputs: int = 0, worked: list | None = None, tracking: bool = False,
                 streamed: tuple[int, int] = (0, 0), seconds: float = 0.0):
        self.robot, self.lane, self.scheduled, self.checked_counts = name, lane, False, (0, 0)
        self.queue = deque((Input.SCAN, b"", 0.0) for _ in range(inputs))
        self.worked = worked if worked is not None else []
        self.tracking, self.counts, self.seconds = tracking, streamed, seconds
        self.holders = self.most_holders = 0

    def pending(self) -> bool:
        return bool(self.queue)

    def take(self) -> tuple:
        return self.queue.popleft()

    def work(self, kind, payload, t_received) -> None:
        self.holders += 1
        self.most_holders = max(self.most_holders, self.holders)
        time.sleep(self.seconds)
        self.worked.append((self.robot, kind, self.lane))
        self.holders -= 1

    def streamed(self) -> tuple[int, int]:
        return self.counts

    def resume_from_good_pose(self, t: float) -> bool:
        if self.tracking:
            self.queue.append((Input.RESUME, b"pose", t))
        return self.tracking


def scheduler(lanes, workers, robots, **kw) -> tuple[Scheduler, threading.Lock]:
    lock = threading.Lock()
    return Scheduler(lanes, workers, lock, {r.robot: r for r in robots}, **kw), lock


def test_a_lanes_robots_take_turns_one_input_at_a_time():
    worked = []
    robots = [FakeRobot("a", 0, 3, worked), FakeRobot("b", 0, 3, worked)]
    s, lock = scheduler([FakeLane()], [0], robots)
    with lock:
        for r in robots:
            s.schedule(r)
    s.start()
    wait_until(lambda: len(worked) == 6)
    s.stop()
    assert [w[0] for w in worked] == ["a", "b", "a", "b", "a", "b"]
    assert not any(r.scheduled for r in robots)


def test_a_robot_is_never_on_two_workers():
    worked = []
    robots = [FakeRobot("a", 0, 6, worked, seconds=0.02), FakeRobot("b", 0, 6, worked, seconds=0.02)]
    s, lock = scheduler([FakeLane()], [0, 0, 0, 0], robots)
    s.start()
    with lock:
        for r in robots:
            s.schedule(r)
            s.schedule(r)  # already queued: not twice
    wait_until(lambda: len(worked) == 12)
    s.stop()
    assert [r.most_holders for r in robots] == [1, 1]


def test_new_robots_go_to_the_lane_with_fewest():
    robots = [FakeRobot("a", 0), FakeRobot("b", 0), FakeRobot("c", 1)]
    s, _ = scheduler([FakeLane(), FakeLane(), FakeLane()], [0, 1, 2], robots)
    assert s.lane_for_new() == 2


def test_the_lane_dropping_most_hands_its_next_tracking_robot_over(caplog):
    caplog.set_level(logging.INFO, logger="fieldloc")
    worked = []
    lanes = [FakeLane(), FakeLane()]
    a = FakeRobot("a", 0, 1, worked, tracking=True, streamed=(10, 5))
    b = FakeRobot("b", 0, 1, worked, tracking=True, streamed=(10, 5))
    c = FakeRobot("c", 1, 0, worked, streamed=(10, 0))  # streams without drops, no input in hand
    s, lock = scheduler(lanes, [0, 1], [a, b, c], rebalance_interval=1e-9, rebalance_gap=0.1)
    with lock:
        s.schedule(a)
        s.schedule(b)
    s.start()
    wait_until(lambda: len(worked) == 3)
    s.stop()
    # a moved and resumed in lane 1, its track in lane 0 dropped; b stayed (the next check saw no new drops)
    assert sorted(worked) == [("a", Input.RESUME, 1), ("a", Input.SCAN, 0), ("b", Input.SCAN, 0)]
    assert (a.lane, b.lane, c.lane) == (1, 0, 1)
    assert lanes[0].calls == [("a", FORGET)] and lanes[1].calls == []
    assert "robot a: moved from tracker process 0 to 1 (its scans dropped there)" in caplog.messages


def test_no_rebalancing_with_interval_zero():
    worked = []
    a = FakeRobot("a", 0, 1, worked, tracking=True, streamed=(10, 5))
    b = FakeRobot("b", 0, 1, worked, tracking=True, streamed=(10, 5))
    s, lock = scheduler([FakeLane(), FakeLane()], [0, 1], [a, b], rebalance_interval=0.0)
    with lock:
        s.schedule(a)
        s.schedule(b)
    s.start()
    wait_until(lambda: len(worked) == 2)
    s.stop()
    assert (a.lane, b.lane) == (0, 0)


def test_a_dead_lanes_robots_move_to_the_others_fewest_first():
    worked = []
    a = FakeRobot("a", 0, 0, worked, tracking=True)
    waiting = FakeRobot("w", 0, 1, worked)  # not tracking: moves, no resume
    b, c = FakeRobot("b", 1, 0, worked), FakeRobot("c", 1, 0, worked)
    s, lock = scheduler([FakeLane(), FakeLane(), FakeLane()], [0, 1, 2], [a, waiting, b, c])
    with lock:
        s.schedule(waiting)  # in the dead lane's queue: goes to its new lane's
    s.resume_lane(0)
    assert (a.lane, waiting.lane) == (2, 2)
    s.start()
    wait_until(lambda: len(worked) == 2)
    s.stop()
    assert sorted(worked) == [("a", Input.RESUME, 2), ("w", Input.SCAN, 2)]


def test_with_one_lane_its_robots_resume_in_place():
    worked = []
    a = FakeRobot("a", 0, 0, worked, tracking=True)
    s, _ = scheduler([FakeLane()], [0], [a])
    s.resume_lane(0)
    s.start()
    wait_until(lambda: worked)
    s.stop()
    assert worked == [("a", Input.RESUME, 0)]


class FakePublishers:
    relocalize_key = "fieldloc/a/relocalize"

    def __init__(self, statuses: list):
        self.statuses = statuses

    def pose(self, payload, instance) -> None:
        pass

    def status(self, status: dict) -> None:
        self.statuses.append(status)

    def close(self) -> None:
        pass


def test_a_robot_whose_tracker_died_resumes_in_the_other_lane():
    """Real robots: lane 0 answers a's scan TRACKER_DIED; a, tracking with a published pose, moves to lane 1 and
    resumes there (before its state changed); its statuses say so."""
    def died(robot, kind):
        return Outcome(State.WAITING_FOR_POSE, error=ErrorRecord(Code.TRACKER_DIED, "a/scan: died"))

    lanes = [FakeLane(died), FakeLane(lambda robot, kind: Outcome(State.TRACKING, "resumed"))]
    lock, robots, statuses = threading.Lock(), {}, []
    s = Scheduler(lanes, [0, 1], lock, robots)
    context = Context(lock, Limits(100, 0.0, 4), s.lanes, lambda robot: FakePublishers(statuses), None, None,
                      s.resume_lane, lambda robot: True, lambda robot: None)
    a = robots["a"] = Robot("a", context, 0)
    a.state, a.good_pose = State.TRACKING, b"pose"
    with lock:
        a.offer(Input.SCAN, b"\x00\x01\x00\x00" + bytes(8), time.monotonic())
        s.schedule(a)
    s.start()
    wait_until(lambda: len(statuses) == 2)
    s.stop()
    assert [(st["input"], st["state"], (st["last_error"] or {}).get("code")) for st in statuses] == [
        ("scan", "WAITING_FOR_POSE", "TRACKER_DIED"), ("resume", "TRACKING", None)]
    assert statuses[0]["scans_rejected"] == 1 and statuses[0]["stamp"] == 0.0
    assert a.lane == 1 and lanes[1].calls == [("a", Input.RESUME)]
