"""The server's robots by id: a robot is made on its first message (in the lane with the fewest robots, resumed
from its checkpoint when recent), an id the contract refuses is counted and logged (beyond service.max_robots
the robot is told, REFUSED), and a stale robot goes once its state was freed. The caller holds the lock where a
method says so."""

import logging
import time
from collections import Counter
from typing import Callable

from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.service.server.robot import Context, Robot
from fieldloc.service.server.scheduler import Scheduler
from fieldloc.service.transport.codecs import check_robot_id
from fieldloc.service.transport.contract import ErrorRecord, Input, Refusal
from fieldloc.service.transport.journal import Journal

log = logging.getLogger("fieldloc")


class Roster:
    """The server's `robots` (robot id -> Robot, guarded by the context's lock), made with `context` and scheduled
    on `scheduler`; `refuse(robot id, status dict)` tells a refused robot. Implements ownership.Handover."""

    def __init__(self, context: Context, scheduler: Scheduler, robots: dict[str, Robot],
                 refuse: Callable[[str, dict], None], max_robots: int, resume_max_age: float):
        self.context, self.scheduler, self.robots, self.refuse = context, scheduler, robots, refuse
        self.max_robots, self.resume_max_age = max_robots, resume_max_age
        self.invalid_ids: Counter = Counter()

    @property
    def journal(self) -> Journal | None:
        return self.context.journal

    def checkpoint(self, robot_id: str) -> bytes | None:
        """The robot's checkpointed pose when it is recent enough to resume from (service.resume_max_age)."""
        return self.journal.checkpoint(robot_id, self.resume_max_age) if self.journal else None

    def robot(self, robot_id: str) -> Robot | None:
        """The robot, made on its first message (its track resumed from its checkpoint when that is at most
        service.resume_max_age old); None for an id the contract refuses (logged; beyond service.max_robots also
        a TOO_MANY_ROBOTS status on the robot's status key) and once the server stopped. Under the lock."""
        robot = self.robots.get(robot_id)
        if robot is not None or self.scheduler.stopped.is_set():
            return robot
        try:
            check_robot_id(robot_id)
            if len(self.robots) >= self.max_robots:
                raise FieldlocError(Code.TOO_MANY_ROBOTS, f"robot {robot_id!r}: limit {self.max_robots}"
                                                       " (config service.max_robots)")
        except FieldlocError as e:
            self._refused(robot_id, e)
            return None
        lane = self.scheduler.lane_for_new()
        robot = self.robots[robot_id] = Robot(robot_id, self.context, lane)
        where = f"; tracker process {lane}" if len(self.scheduler.lanes) > 1 else ""
        kept = self.checkpoint(robot_id)
        if kept is not None:
            robot.offer(Input.RESUME, kept, time.monotonic())
            log.info("robot %s: resuming from its checkpoint%s", robot_id, where)
        else:
            log.info("robot %s: first message%s", robot_id, where)
        return robot

    def _refused(self, robot_id: str, e: FieldlocError) -> None:
        self.invalid_ids[robot_id] += 1
        if self.invalid_ids[robot_id] in (1, 10, 100) or self.invalid_ids[robot_id] % 1000 == 0:
            log.warning("%s (%d messages so far, ignored)", e, self.invalid_ids[robot_id])
        if e.code == Code.TOO_MANY_ROBOTS:  # a valid id: the robot can be told (no robot, so no worker: put here)
            self.refuse(robot_id, Refusal(robot_id, e.message, self.invalid_ids[robot_id],
                                          ErrorRecord.of(e)).to_json())

    # ---- ownership.Handover (under the lock) ----

    def resume(self, robot_id: str, pose: bytes) -> bool:
        """Start (or restart) a robot's track from a pose the service kept for it: queued like an initial pose,
        answered with a status whose `input` is "resume". False when the robot id is refused."""
        robot = self.robot(robot_id)
        if robot is None:
            return False
        robot.offer(Input.RESUME, pose, time.monotonic())
        self.scheduler.schedule(robot)
        return True

    def release(self, robot_id: str) -> None:
        if robot_id in self.robots:
            self.robots[robot_id].inbox.release()

    def offer(self, robot_id: str, kind: str, payload, t_received: float) -> None:
        self.robots[robot_id].offer(kind, payload, t_received)

    # ---- takes the lock ----

    def forget(self, robot: Robot) -> None:
        """After a stale robot's state was freed: it goes, unless input came meanwhile (then it starts over, from
        its checkpoint when recent)."""
        with self.context.lock:
            robot.freeing = False
            robot.inbox.reset_counts()
            robot.good_pose = None
            if not robot.pending():
                if self.robots.get(robot.robot) is robot:
                    del self.robots[robot.robot]
                return
            kept = self.checkpoint(robot.robot)
            if kept is not None:
                robot.inbox.push(Input.RESUME, kept, time.monotonic(), first=True)
