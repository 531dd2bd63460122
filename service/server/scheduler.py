"""Where the robots' inputs run: the lanes (one interface for the tracks of this process, trackers.LocalTracks,
and of a tracker process, trackers.TrackerProcess), one ready queue per lane, worker threads that take a lane's
ready robots in turn, rebalancing between tracker processes (balance.py) and the resume of a dead lane's robots."""

import logging
import threading
import time
from collections import Counter, deque
from typing import Mapping, Protocol, Sequence

import numpy as np

from fieldloc.matching.field import LikelihoodField
from fieldloc.matching.ground import GroundMap
from fieldloc.service.config import Config
from fieldloc.service.transport.balance import lane_to_relieve
from fieldloc.service.transport.track import Outcome, warm_up
from fieldloc.service.transport.trackers import FORGET, LocalTracks, SharedField, TrackerProcess

log = logging.getLogger("fieldloc")


class Lane(Protocol):
    """Holds tracks, one per robot: answers one input at a time (kind trackers.FORGET drops the robot's track)."""

    def handle(self, robot: str, kind: str, payload: bytes) -> Outcome: ...

    def close(self) -> None: ...


class Job(Protocol):
    """What the scheduler needs of a robot (robot.Robot); all but `work` under the scheduler's lock."""

    robot: str
    lane: int
    scheduled: bool  # in a ready queue or being worked on
    checked_counts: tuple[int, int]  # streamed() at the last balance check

    def pending(self) -> bool: ...

    def take(self) -> tuple: ...

    def work(self, kind: str, payload, t_received: float) -> None: ...

    def streamed(self) -> tuple[int, int]: ...

    def resume_from_good_pose(self, t: float) -> bool: ...


def open_lanes(field: LikelihoodField, config: Config, warm: tuple[np.ndarray, np.ndarray] | None,
               ground: GroundMap | None) -> tuple[list[Lane], list[int], SharedField | None]:
    """(lanes, the lane of each worker thread, the shared field or None): with service.processes 0 one lane in
    this process worked by service.workers threads; else one tracker process per lane mapping the shared field,
    each worked by one thread. Everything started is stopped again if one fails to start."""
    n = config.service.processes
    if not n:
        lane = LocalTracks(field, config, ground)
        if warm is not None:
            log.info("warmed up in %.1f s", lane.warm_up(*warm))
        return [lane], [0] * config.service.workers, None
    t0 = time.perf_counter()
    shared = SharedField(field)
    lanes = []
    try:
        if warm is not None:  # compiles (or loads) the kernels once, here, before the children load them,
            # on the read-only mapped arrays they get
            log.info("warmed up in %.1f s", warm_up(shared.field, config, *warm, ground))
        for k in range(n):
            lanes.append(TrackerProcess(k, shared.path, config, warm, ground))
        for lane in lanes:
            lane.ready()
    except BaseException:
        for lane in lanes:
            lane.close()
        shared.close()
        raise
    log.info("field shared with the tracker processes: %s (%.1f MB, mapped read-only)", shared.path,
             field.nbytes / 1e6)
    log.info("%d tracker processes (pids %s) ready in %.1f s", n, ", ".join(str(p.pid) for p in lanes),
             time.perf_counter() - t0)
    return lanes, list(range(n)), shared


class Scheduler:
    """The lanes and their workers. A lane's workers take its ready robots in turn (round robin), one input at a
    time, so a robot never waits behind another robot's backlog and a slow robot holds at most one worker; a robot
    is never on two workers. Every `rebalance_interval` s (0: never) the lanes' drop rates are compared; when one's
    is more than `rebalance_gap` above another's, its next tracking robot moves there and resumes from its last
    published pose. `robots` is the server's robots by id, read under `lock`."""

    def __init__(self, lanes: Sequence[Lane], workers: list[int], lock: threading.Lock, robots: Mapping[str, Job],
                 rebalance_interval: float = 0.0, rebalance_gap: float = 0.0):
        self.lanes, self.lock, self.robots = list(lanes), lock, robots
        self.rebalance_interval, self.rebalance_gap = rebalance_interval, rebalance_gap
        self.stopped = threading.Event()
        self._ready = [deque() for _ in self.lanes]  # per lane, the robots with input waiting
        self._ready_cond = [threading.Condition(lock) for _ in self.lanes]
        self._relieve: tuple[int, int] | None = None  # (from, to) lanes: the next tracking robot of `from` moves
        self._checked = time.monotonic()  # the last balance check
        self._threads = [threading.Thread(target=self._work, args=(lane,), name=f"fieldloc-worker-{k}", daemon=True)
                         for k, lane in enumerate(workers)]

    def start(self) -> None:
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        """Stop the workers once they have finished the input in hand."""
        with self.lock:
            self.stopped.set()
            for cond in self._ready_cond:
                cond.notify_all()
        for t in self._threads:
            t.join()

    def close(self) -> None:
        for lane in self.lanes:
            lane.close()

    def lane_for_new(self) -> int:
        """The lane with the fewest robots (the first of them), for a new robot. Under the lock."""
        members = Counter(r.lane for r in self.robots.values())
        return min(range(len(self.lanes)), key=lambda k: members[k])

    def schedule(self, robot: Job) -> None:
        """Put a robot with input into its lane's ready queue, unless it is there or being worked on. Under the
        lock."""
        if not robot.scheduled:
            robot.scheduled = True
            self._ready[robot.lane].append(robot)
            self._ready_cond[robot.lane].notify()

    def _work(self, lane: int) -> None:
        ready, cond = self._ready[lane], self._ready_cond[lane]
        while True:
            with self.lock:
                while not ready and not self.stopped.is_set():
                    cond.wait()
                if self.stopped.is_set():
                    return
                robot = ready.popleft()
                if not robot.pending():  # released to another instance while it waited
                    robot.scheduled = False
                    continue
                kind, payload, t_received = robot.take()
            robot.work(kind, payload, t_received)
            with self.lock:
                self._check_balance()
                moved = self._move_if_relieving(robot, lane)
                robot.scheduled = False
                if robot.pending():  # to the back of its lane's queue: robots take turns
                    self.schedule(robot)
            if moved:  # its track in this lane is stale now
                self.lanes[lane].handle(robot.robot, FORGET, b"")

    # ---- rebalancing (under the lock) ----

    def _check_balance(self) -> None:
        """Every rebalance_interval s: which lane is to hand a robot to which (balance.lane_to_relieve), from the
        scans each lane's robots received and dropped since the last check (a robot's count goes to the lane it is
        in now) and the robots that sent any."""
        now = time.monotonic()
        if len(self.lanes) < 2 or not self.rebalance_interval or now < self._checked + self.rebalance_interval:
            return
        self._checked = now
        received, dropped, members = [0] * len(self.lanes), [0] * len(self.lanes), [0] * len(self.lanes)
        for r in self.robots.values():
            counts = r.streamed()
            received[r.lane] += counts[0] - r.checked_counts[0]
            dropped[r.lane] += counts[1] - r.checked_counts[1]
            members[r.lane] += counts[0] > r.checked_counts[0]  # robots streaming now, not idle ones
            r.checked_counts = counts
        self._relieve = lane_to_relieve(received, dropped, members, self.rebalance_gap)

    def _move_if_relieving(self, robot: Job, lane: int) -> bool:
        """Move `robot` (just worked on in `lane`) to the lane that relieves it, if `lane` is to hand one over and
        the robot can resume (tracking, with a published pose): its track restarts there from that pose."""
        if self._relieve is None or self._relieve[0] != lane:
            return False
        if not robot.resume_from_good_pose(time.monotonic()):  # not tracking, or a full inbox: it stays
            return False
        target = self._relieve[1]
        self._relieve = None
        log.info("robot %s: moved from tracker process %d to %d (its scans dropped there)", robot.robot, lane, target)
        robot.lane = target
        return True

    def resume_lane(self, lane: int) -> None:
        """After the lane's tracker process died (a new one is starting): its robots move to the other lanes (the
        fewest robots first), so they need not wait for the new child, and each TRACKING one resumes there from its
        last published pose (queued before its next scan). With one lane they stay, and resume in the new child."""
        now = time.monotonic()
        with self.lock:
            others = [k for k in range(len(self.lanes)) if k != lane]
            members = Counter(r.lane for r in self.robots.values())
            for robot in self.robots.values():
                if robot.lane != lane:
                    continue
                if others:
                    target = min(others, key=lambda k: members[k])
                    members[target] += 1
                    if robot in self._ready[lane]:  # waiting in the dead lane's queue: to the new lane's
                        self._ready[lane].remove(robot)
                        robot.scheduled = False
                    log.info("robot %s: moved from dead tracker process %d to %d", robot.robot, lane, target)
                    robot.lane = target
                robot.resume_from_good_pose(now)
                if robot.pending():
                    self.schedule(robot)
