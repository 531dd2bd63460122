"""The localisation service: one Zenoh session, one shared likelihood field, per robot a latest-only scan slot,
an inbox, counters and a track (track.py) in one of the server's lanes (trackers.py: this process or a tracker
process), and worker threads that take the robots in turn. Zenoh callbacks only hand payloads over (or reject them
at the limits: size, rate, robot count); decoding and tracking run in the lanes. With service.state_dir each
published pose is logged and the last TRACKING pose checkpointed first (journal.py)."""

import json
import logging
import signal
import threading
import time
from collections import Counter, deque
from pathlib import Path
from typing import Callable

import numpy as np
import zenoh

from fieldloc.matching.config import Config
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.field import LikelihoodField
from fieldloc.matching.fieldcache import load_field
from fieldloc.matching.ground import GroundMap
from fieldloc.matching.states import State
from fieldloc.matching.maps import load_map
from fieldloc.landmarks.landmark_map import load_landmark_map
from fieldloc.service.transport.balance import lane_to_relieve
from fieldloc.service.transport.cluster import Cluster, assign, describe
from fieldloc.service.transport.codecs import check_robot_id, encode_json, encode_scan, key, peek_stamp
from fieldloc.service.transport.journal import Journal
from fieldloc.service.transport.session import endpoints, open_session
from fieldloc.service.transport.track import Outcome, warm_up, warm_up_scan
from fieldloc.service.transport.trackers import LocalTracks, SharedField, TrackerProcess

log = logging.getLogger("fieldloc")

# answers are small and wanted now: express (no batching), above bulk data (scans go at DATA). Congestion control
# stays DROP: a worker must never block on one robot's congested link while other robots wait for it.
POSE_QOS = dict(priority=zenoh.Priority.INTERACTIVE_HIGH, express=True, congestion_control=zenoh.CongestionControl.DROP)
STATUS_QOS = dict(priority=zenoh.Priority.INTERACTIVE_LOW, express=True, congestion_control=zenoh.CongestionControl.DROP)
DEBUG_QOS = dict(priority=zenoh.Priority.BACKGROUND, congestion_control=zenoh.CongestionControl.DROP)  # for the view


def map_info(points_map: np.ndarray, field: LikelihoodField) -> dict:
    """The `<prefix>/map/info` reply: point count, bounds (m, map frame), finest field resolution, frame id."""
    return {"frame_id": "map", "points": int(len(points_map)),
            "bounds": {"min": points_map.min(axis=0).tolist(), "max": points_map.max(axis=0).tolist()},
            "voxel_size": field.levels[-1].resolution, "field_resolutions": [g.resolution for g in field.levels],
            "field_bytes": int(field.nbytes)}


def debug_replies(points_map: np.ndarray | None, config: Config) -> dict[str, bytes]:
    """With service.debug, the view's map replies: `cloud`, the map's points (a stride to service.debug_map_points at
    most) as PointCloud2 CDR in the map frame, and `landmarks`, JSON {"ids", "positions"} of the landmark map when
    fusion has one."""
    replies = {}
    if points_map is not None:
        stride = -(-len(points_map) // config.service.debug_map_points)
        replies["cloud"] = encode_scan(points_map[::stride], 0.0, frame_id="map")
    if config.fusion.enabled and config.landmarks.map:
        lm = load_landmark_map(config.landmarks.map)
        replies["landmarks"] = encode_json({"ids": list(lm.ids), "positions": lm.positions.tolist()})
    return replies


def ground_map(points: np.ndarray, config: Config) -> GroundMap | None:
    """The map's ground map, for relocalisation; None (logged: robots then need an initial pose) without ground."""
    try:
        return GroundMap.from_points(points, config.ground)
    except FieldlocError as e:
        log.warning("%s: relocalisation is off, robots need an initial pose", e)
        return None


def _number(value) -> float | None:
    return float(value) if value is not None and np.isfinite(value) else None


class Robot:
    """One robot: a latest-only slot for scans, a bounded inbox for initial poses and landmarks, a bounded queue of
    the rejections still to answer, its counters and publishers. Its track lives in one of the server's lanes
    (`lane`); the server's workers take its inputs one at a time (never two workers on one robot)."""

    def __init__(self, robot: str, server: "Server", lane: int):
        self.robot, self.server, self.lane = robot, server, lane
        self.counts = Counter(scans_received=0, scans_processed=0, scans_dropped=0, scans_rejected=0,
                              messages_rejected=0, messages_dropped=0, state_log_failures=0)
        self.rejected: Counter = Counter()  # rejections at the limits, by code
        self.landmarks_rejected: Counter = Counter()
        self.last_input = time.monotonic()  # when its last message arrived (for service.stale_after)
        self.freeing = False  # a "forget" (stale) is queued
        self.good_pose: bytes | None = None  # the last pose published as TRACKING (a dead tracker's resume)
        self.state_log: dict | None = None  # the trajectory log's error while it fails, else None
        self._accepted: deque = deque()  # receipt times of the scans accepted within the last second
        self.last_status: dict | None = None
        self.latencies: deque = deque(maxlen=1000)  # (monotonic s, latency ms) of processed scans, for the log
        self.state = "starting"  # the track's state after the robot's last input
        self.reason = ""  # ... and why it is in that state
        self.transitions: list = []  # the changes of state the last input caused
        self.checked_counts = (0, 0)  # scans received and dropped at the server's last balance check
        self.started = False  # publishers declared, by the first worker that takes this robot
        self.scheduled = False  # in the server's ready queue or being worked on
        self._scan = None  # (payload, receipt time): the newest scan not yet taken
        self._inbox: deque = deque()
        self._rejections: deque = deque(maxlen=server.config.service.inbox)  # (kind, error) to answer

    # ---- under the server's lock ----

    def offer(self, kind: str, payload: zenoh.ZBytes | bytes, t_received: float) -> bool:
        """Put a scan into the slot (replacing a stale one, counted as dropped) or a message into the inbox; a
        message over service.max_payload_bytes, or a scan beyond service.max_scan_rate, is rejected instead. False
        when it was not kept (rejected, or the inbox full: dropped, counted)."""
        limits = self.server.config.service
        if kind in (*Server.TOPICS, "relocalize"):
            self.last_input = t_received
        if kind == "scan":
            self.counts["scans_received"] += 1
        if not isinstance(payload, zenoh.Query) and len(payload) > limits.max_payload_bytes:
            return self.reject(kind, "PAYLOAD_TOO_LARGE",
                               f"{self.robot}/{kind}: {len(payload)} bytes, limit {limits.max_payload_bytes} "
                               "(config service.max_payload_bytes)")
        if kind == "scan":
            while self._accepted and self._accepted[0] <= t_received - 1.0:
                self._accepted.popleft()
            if limits.max_scan_rate and len(self._accepted) >= limits.max_scan_rate:
                return self.reject(kind, "RATE_LIMITED", f"{self.robot}/scan: more than {limits.max_scan_rate:g} "
                                                         "scans within 1 s (config service.max_scan_rate)")
            self._accepted.append(t_received)
            if self._scan is not None:
                self.counts["scans_dropped"] += 1
            self._scan = (payload, t_received)
        elif len(self._inbox) >= self.server.config.service.inbox:
            self.counts["messages_dropped"] += 1
            return False
        else:
            self._inbox.append((kind, payload, t_received))
        return True

    def reject(self, kind: str, code: str, message: str) -> bool:
        """Count a rejection at a limit and queue its error status (the payload is not kept). With service.inbox
        rejections unanswered, the oldest of them goes unanswered (it stays counted)."""
        self.counts["scans_rejected" if kind == "scan" else "messages_rejected"] += 1
        self.rejected[code] += 1
        self._rejections.append((kind, {"code": code, "message": message}))
        return False

    def release(self) -> None:
        """The robot moved to another instance: its waiting inputs are that instance's now (it keeps the newest
        scan of every robot too)."""
        self._scan = None
        self._inbox = deque(item for item in self._inbox if item[0] == "relocalize")  # a query is answered here

    def pending(self) -> bool:
        return self._scan is not None or bool(self._inbox) or bool(self._rejections)

    def take(self) -> tuple[str, zenoh.ZBytes, float]:
        """The next input: rejections to answer first, then queued initial poses and landmarks, then the scan in
        the slot."""
        if self._rejections:
            return "rejected", self._rejections.popleft(), time.monotonic()
        if self._inbox:
            return self._inbox.popleft()
        (payload, t_received), self._scan = self._scan, None
        return "scan", payload, t_received

    # ---- on a worker ----

    def start(self) -> None:
        session, prefix = self.server.session, self.server.prefix
        self._pose_pub = session.declare_publisher(key(prefix, self.robot, "pose"), **POSE_QOS)
        self._status_pub = session.declare_publisher(key(prefix, self.robot, "status"), **STATUS_QOS)
        self._debug_pub = (session.declare_publisher(key(prefix, self.robot, "debug/scan"), **DEBUG_QOS)
                           if self.server.config.service.debug else None)
        self.started = True

    def close(self) -> None:
        if self.started:
            self._pose_pub.undeclare()
            self._status_pub.undeclare()
            if self._debug_pub is not None:
                self._debug_pub.undeclare()
            self.started = False

    def _free(self) -> None:
        """A stale robot: its last status says STALE, then its track, log file, publishers and counters go (its
        checkpoint stays)."""
        silent = time.monotonic() - self.last_input
        log.info("robot %s: stale (no input for %.0f s, config service.stale_after): state freed", self.robot, silent)
        self.server.lanes[self.lane].handle(self.robot, "forget", b"")
        if self.server.journal is not None:
            self.server.journal.close_robot(self.robot)
        self.state, self.reason, self.transitions = "STALE", f"no input for {silent:.0f} s", []
        if self.server.cluster is None or self.robot in self.server.owned:  # not a robot another instance serves
            self._publish_status("stale", None)
        self.close()
        self.server.forget(self)

    def handle(self, kind: str, payload: zenoh.ZBytes | zenoh.Query, t_received: float) -> None:
        """Process one input in the robot's lane and publish its answer: a processed scan gets a status (and a
        pose, unless it is relocalising without a candidate), every failure one error status, so an accepted scan
        is always answered; a relocalise request (its Zenoh query) gets its reply and a status."""
        if kind == "rejected":  # at a limit, in the callback: its answer only
            rejected_kind, error = payload
            return self._publish_status(rejected_kind, None, error)
        if kind == "forget":
            return self._free()
        wait_ms = (time.monotonic() - t_received) * 1e3  # in the slot, while this robot's previous input ran
        query = payload if kind == "relocalize" else None
        data = b"" if query is not None else payload if isinstance(payload, bytes) else payload.to_bytes()
        try:
            outcome = self.server.lanes[self.lane].handle(self.robot, kind, data)
        except Exception as e:  # a bug must not kill the robot's worker: report it, go on
            log.exception("%s/%s: internal error", self.robot, kind)
            outcome = Outcome(self.state, error={"code": "INTERNAL_ERROR",
                                                 "message": f"{self.robot}/{kind}: {type(e).__name__}: {e}"})
        if kind == "scan" and outcome.error is not None and outcome.error["code"] in ("TRACKER_DIED", "INTERNAL_ERROR"):
            outcome.stamp = outcome.stamp if outcome.stamp is not None else peek_stamp(data)  # failed undecoded
        if outcome.error is not None and outcome.error["code"] == "TRACKER_DIED":
            self.server.resume_lane(self.lane)  # before this robot's state changes: it was tracked there too
        self.state = outcome.state
        self.landmarks_rejected.update(outcome.landmarks_rejected)
        self.reason, self.transitions = outcome.reason, outcome.transitions
        for t in outcome.transitions:
            log.info("robot %s: %s -> %s (%s)", self.robot, t["from"], t["to"], t["reason"])
        if query is not None:
            if outcome.error is not None:
                query.reply_err(encode_json(outcome.error))
            else:
                query.reply(key(self.server.prefix, self.robot, "relocalize"), encode_json(outcome.reply))
            query.drop()  # the reply is final (the asker stops waiting)
        if outcome.error is not None:
            with self.server.lock:
                self.counts["scans_rejected" if kind == "scan" else "messages_rejected"] += 1
            self._publish_status(kind, outcome.stamp, outcome.error)
        elif kind == "scan":
            latency_ms = (time.monotonic() - t_received) * 1e3
            if outcome.pose is not None:
                self._journal(outcome.pose, outcome.state)  # on disk (the OS's) before it is on the wire
                self._pose_pub.put(outcome.pose, attachment=self.server.instance)
                if outcome.state == State.TRACKING:
                    self.good_pose = outcome.pose
            if outcome.debug_scan is not None:
                self._debug_pub.put(outcome.debug_scan)
            with self.server.lock:
                self.counts["scans_processed"] += 1
            self.latencies.append((time.monotonic(), latency_ms))
            self._publish_status(kind, outcome.stamp, None, outcome.score, outcome.inlier_fraction, latency_ms,
                                 outcome.step_ms, wait_ms)
        elif kind in ("initialpose", "resume", "relocalize"):
            self._publish_status(kind, outcome.stamp)

    def _journal(self, pose: bytes, state: str) -> None:
        """Log the pose; a failing disk is reported in the status (`state_log`) and on the log, never in the way."""
        journal = self.server.journal
        if journal is None:
            return
        try:
            journal.record(self.robot, pose, state)
        except FieldlocError as e:
            if self.state_log is None:
                log.error("robot %s: %s (localisation goes on)", self.robot, e)
            self.state_log = {"code": e.code, "message": e.message}
            with self.server.lock:
                self.counts["state_log_failures"] += 1
            return
        if self.state_log is not None:
            log.info("robot %s: trajectory log writes again", self.robot)
        self.state_log = None

    def _publish_status(self, kind: str, stamp: float | None, error: dict | None = None, score=None,
                        inlier_fraction=None, latency_ms=None, step_ms=None, wait_ms=None) -> None:
        """The status JSON; all but the state and counters describe the input it answers (`input`, `stamp`)."""
        with self.server.lock:
            counts, rejected = dict(self.counts), dict(self.rejected)
        status = {"robot": self.robot, "state": self.state, "reason": self.reason, "transitions": self.transitions,
                  "input": kind, "stamp": stamp,
                  "score": _number(score), "inlier_fraction": _number(inlier_fraction),
                  "latency_ms": _number(latency_ms), "step_ms": _number(step_ms), "wait_ms": _number(wait_ms),
                  **counts, "last_error": error, "state_log": self.state_log}
        if rejected:
            status["rejected"] = rejected
        if self.server.instance is not None:
            status["instance"] = self.server.instance
        if self.landmarks_rejected:
            status["landmarks_rejected"] = dict(self.landmarks_rejected)
        self.last_status = status
        self._status_pub.put(encode_json(status))


class Server:
    """Serves any number of robots over one Zenoh session against one likelihood field; use as a context manager.

    The robots' tracks live in lanes: with `service.processes` 0 one lane in this process, worked by
    `service.workers` threads; else one tracker process per lane, each worked by one thread, and a new robot joins
    the lane with the fewest robots. A lane's workers take its ready robots in turn (round robin), one input at a
    time, so a robot never waits behind another robot's backlog and a slow robot holds at most one worker. Every
    service.rebalance_interval s the lanes' drop rates are compared (balance.py); when one's is too high, its next
    tracking robot moves to the least loaded lane and resumes there from its last published pose.
    `warm_up_points` (the map's points) warms every lane up before the first input; with service.debug they are
    also the map/cloud reply."""

    TOPICS = ("scan", "initialpose", "landmarks")

    def __init__(self, session: zenoh.Session, field: LikelihoodField, config: Config, info: dict,
                 warm_up_points: np.ndarray | None = None, cluster: Cluster | None = None):
        self.session, self.config, self.info, self.cluster = session, config, info, cluster
        self.prefix = config.service.prefix
        state_dir = config.service.state_dir
        self.journal = Journal(state_dir, config.service.state_sync) if state_dir else None
        if self.journal is not None:
            log.info("trajectory logs and checkpoints in %s (config service.state_dir)", config.service.state_dir)
        self.instance = cluster.id if cluster is not None else None
        warm = warm_up_scan(warm_up_points, config) if warm_up_points is not None else None
        ground = ground_map(warm_up_points, config) if warm_up_points is not None else None
        n = config.service.processes
        self.shared: SharedField | None = None
        if n:
            t0 = time.perf_counter()
            self.shared = SharedField(field)
            self.lanes = []
            try:
                if warm is not None:  # compiles (or loads) the kernels once, here, before the children load them,
                    # on the read-only mapped arrays they get
                    log.info("warmed up in %.1f s", warm_up(self.shared.field, config, *warm, ground))
                for k in range(n):
                    self.lanes.append(TrackerProcess(k, self.shared.path, config, warm, ground))
                for lane in self.lanes:
                    lane.ready()
            except BaseException:
                for lane in self.lanes:
                    lane.close()
                self.shared.close()
                raise
            log.info("field shared with the tracker processes: %s (%.1f MB, mapped read-only)", self.shared.path,
                     field.nbytes / 1e6)
            workers = list(range(n))
            log.info("%d tracker processes (pids %s) ready in %.1f s", n, ", ".join(str(p.pid) for p in self.lanes),
                     time.perf_counter() - t0)
        else:
            self.lanes = [LocalTracks(field, config, ground)]
            workers = [0] * config.service.workers
            if warm is not None:
                log.info("warmed up in %.1f s", self.lanes[0].warm_up(*warm))
        self.robots: dict[str, Robot] = {}
        self.invalid_ids: Counter = Counter()
        self.lock = threading.Lock()  # guards robots, their slots, inboxes and counters, the ready queues, and
        # with a cluster: the known robots, the owned ones, the kept poses and scans
        self.known: dict[str, float] = {}  # robot id -> monotonic s of its last input (any instance's robot)
        self.owned: set[str] = set()
        self.kept_poses: dict[str, tuple[float, bytes]] = {}  # robot id -> (stamp, CDR): the last pose any instance
        # published for it, or its initial pose when that came later
        self.kept_scans: dict[str, tuple[zenoh.ZBytes, float]] = {}  # robot id -> (its newest scan, receipt time)
        self._foreign: Counter = Counter()  # robot id -> poses another instance published while this one owned it
        self._yielded: set[str] = set()  # robots left to an older instance that also claimed them (see _keep_pose)
        self._ready = [deque() for _ in self.lanes]  # per lane, the robots with input waiting
        self._ready_cond = [threading.Condition(self.lock) for _ in self.lanes]
        self._stopped = threading.Event()
        self._relieve: tuple[int, int] | None = None  # (from, to) lanes: the next tracking robot of `from` moves
        self._checked = time.monotonic()  # the last balance check
        self._threads = [threading.Thread(target=self._work, args=(lane,), name=f"fieldloc-worker-{k}", daemon=True)
                         for k, lane in enumerate(workers)]
        self._threads.append(threading.Thread(target=self._housekeeping, name="fieldloc-log", daemon=True))
        if cluster is not None:
            self._threads.append(threading.Thread(target=self._expire_loop, name="fieldloc-cluster", daemon=True))
        for t in self._threads:
            t.start()
        self._declared = [session.declare_subscriber(f"{self.prefix}/*/{topic}", self._callback(topic))
                          for topic in self.TOPICS]
        if cluster is not None:
            self._join(cluster)
        self._declared += [session.declare_queryable(f"{self.prefix}/map/info", self._reply_map_info),
                           session.declare_queryable(f"{self.prefix}/*/state", self._reply_state),
                           session.declare_queryable(f"{self.prefix}/robots", self._reply_robots),
                           session.declare_queryable(f"{self.prefix}/*/relocalize", self._relocalize)]
        if config.service.debug:  # the view's keys (docs/service.md); off by default
            for name, reply in debug_replies(warm_up_points, config).items():
                self._declared.append(session.declare_queryable(
                    f"{self.prefix}/map/{name}", lambda q, r=reply: q.reply(q.key_expr, r)))
            log.info("debug keys on (service.debug): %s/map/{cloud,landmarks}, %s/<robot>/debug/scan at %g Hz",
                     self.prefix, self.prefix, config.service.debug_rate)
        if self.journal is not None:  # eagerly: each track is ready before its robot's first scan arrives
            for robot_id in sorted(self.journal.checkpoints()):
                if self.journal.checkpoint(robot_id, config.service.resume_max_age) is None:
                    continue  # too old to resume: the robot starts as any new one when it speaks
                with self.lock:
                    robot = self._robot(robot_id)
                    if robot is not None:
                        self._schedule(robot)

    def __enter__(self) -> "Server":
        return self

    def __exit__(self, *_) -> None:
        self.close()

    def close(self) -> None:
        """Stop taking input (and leave the cluster), let the workers finish the inputs they hold, stop the log and
        the lanes."""
        if self.cluster is not None:
            self.cluster.leave()
        for d in self._declared:
            d.undeclare()
        self._declared = []
        with self.lock:
            self._stopped.set()
            for cond in self._ready_cond:
                cond.notify_all()
        for t in self._threads:
            t.join()
        for robot in self.robots.values():
            robot.close()
        for lane in self.lanes:
            lane.close()
        if self.shared is not None:
            self.shared.close()
        if self.journal is not None:
            self.journal.close()

    # ---- the workers ----

    def _work(self, lane: int) -> None:
        ready, cond = self._ready[lane], self._ready_cond[lane]
        while True:
            with self.lock:
                while not ready and not self._stopped.is_set():
                    cond.wait()
                if self._stopped.is_set():
                    return
                robot = ready.popleft()
                if not robot.pending():  # released to another instance while it waited
                    robot.scheduled = False
                    continue
                kind, payload, t_received = robot.take()
            if not robot.started:
                robot.start()
            robot.handle(kind, payload, t_received)
            with self.lock:
                self._check_balance()
                moved = self._move_if_relieving(robot, lane)
                robot.scheduled = False
                if robot.pending():  # to the back of its lane's queue: robots take turns
                    self._schedule(robot)
            if moved:  # its track in this lane is stale now
                self.lanes[lane].handle(robot.robot, "forget", b"")

    # ---- rebalancing (under the lock) ----

    def _check_balance(self) -> None:
        """Every service.rebalance_interval s: which lane is to hand a robot to which (balance.lane_to_relieve),
        from the scans each lane's robots received and dropped since the last check (a robot's count goes to the
        lane it is in now) and the robots that sent any."""
        interval = self.config.service.rebalance_interval
        now = time.monotonic()
        if len(self.lanes) < 2 or not interval or now < self._checked + interval:
            return
        self._checked = now
        received, dropped, members = [0] * len(self.lanes), [0] * len(self.lanes), [0] * len(self.lanes)
        for r in self.robots.values():
            counts = (r.counts["scans_received"], r.counts["scans_dropped"])
            received[r.lane] += counts[0] - r.checked_counts[0]
            dropped[r.lane] += counts[1] - r.checked_counts[1]
            members[r.lane] += counts[0] > r.checked_counts[0]  # robots streaming now, not idle ones
            r.checked_counts = counts
        self._relieve = lane_to_relieve(received, dropped, members, self.config.service.rebalance_gap)

    def _move_if_relieving(self, robot: Robot, lane: int) -> bool:
        """Move `robot` (just worked on in `lane`) to the lane that relieves it, if `lane` is to hand one over and
        the robot can resume (tracking, with a published pose): its track restarts there from that pose."""
        if self._relieve is None or self._relieve[0] != lane or robot.good_pose is None or robot.state != "TRACKING":
            return False
        if not robot.offer("resume", robot.good_pose, time.monotonic()):  # a full inbox: it stays
            return False
        target = self._relieve[1]
        self._relieve = None
        log.info("robot %s: moved from tracker process %d to %d (its scans dropped there)", robot.robot, lane, target)
        robot.lane = target
        return True

    # ---- Zenoh callbacks: hand over, never work ----

    def _robot(self, robot_id: str) -> Robot | None:
        """The robot, created on its first message (its track resumed from its checkpoint when that is at most
        service.resume_max_age old); None for an id the contract refuses (logged; beyond service.max_robots also
        a TOO_MANY_ROBOTS status on the robot's status key). Under the lock."""
        robot = self.robots.get(robot_id)
        if robot is not None or self._stopped.is_set():
            return robot
        try:
            check_robot_id(robot_id)
            if len(self.robots) >= self.config.service.max_robots:
                raise FieldlocError("TOO_MANY_ROBOTS", f"robot {robot_id!r}: limit {self.config.service.max_robots}"
                                                       " (config service.max_robots)")
        except FieldlocError as e:
            self.invalid_ids[robot_id] += 1
            if self.invalid_ids[robot_id] in (1, 10, 100) or self.invalid_ids[robot_id] % 1000 == 0:
                log.warning("%s (%d messages so far, ignored)", e, self.invalid_ids[robot_id])
            if e.code == "TOO_MANY_ROBOTS":  # a valid id: the robot can be told (no robot, so no worker: put here)
                self.session.put(key(self.prefix, robot_id, "status"), encode_json(
                    {"robot": robot_id, "state": "REFUSED", "reason": e.message, "stamp": None,
                     "messages_refused": self.invalid_ids[robot_id],
                     "last_error": {"code": e.code, "message": e.message}}), **STATUS_QOS)
            return None
        members = Counter(r.lane for r in self.robots.values())
        lane = min(range(len(self.lanes)), key=lambda k: members[k])
        robot = self.robots[robot_id] = Robot(robot_id, self, lane)
        where = f"; tracker process {lane}" if len(self.lanes) > 1 else ""
        kept = self.journal.checkpoint(robot_id, self.config.service.resume_max_age) if self.journal else None
        if kept is not None:
            robot.offer("resume", kept, time.monotonic())
            log.info("robot %s: resuming from its checkpoint%s", robot_id, where)
        else:
            log.info("robot %s: first message%s", robot_id, where)
        return robot

    def _callback(self, topic: str):
        def on_sample(sample: zenoh.Sample) -> None:
            t_received = time.monotonic()  # the size check (in offer) reads len(), never the bytes
            robot_id = str(sample.key_expr).split("/")[-2]
            with self.lock:
                if self.cluster is not None and not self._mine(robot_id, topic, sample.payload, t_received):
                    return
                robot = self._robot(robot_id)
                if robot is None:
                    return
                robot.offer(topic, sample.payload, t_received)
                self._schedule(robot)
        return on_sample

    def resume(self, robot_id: str, pose: bytes) -> bool:
        """Start (or restart) a robot's track from a pose the service kept for it (the PoseWithCovarianceStamped it
        last published, from a checkpoint or another instance): queued like an initial pose, answered with a status
        whose `input` is "resume" and reason "resumed". False when the robot id is refused."""
        with self.lock:
            return self._resume(robot_id, pose)

    def _resume(self, robot_id: str, pose: bytes) -> bool:
        robot = self._robot(robot_id)
        if robot is None:
            return False
        robot.offer("resume", pose, time.monotonic())
        self._schedule(robot)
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
                if robot.state == State.TRACKING and robot.good_pose is not None:
                    robot.offer("resume", robot.good_pose, now)
                if robot.pending():
                    self._schedule(robot)

    def forget(self, robot: Robot) -> None:
        """After a stale robot's state was freed: it goes, unless input came meanwhile (then it starts over, from
        its checkpoint when recent)."""
        with self.lock:
            robot.freeing = False
            robot.counts = Counter({k: 0 for k in robot.counts})
            robot.rejected.clear()
            robot.good_pose = None
            if not robot.pending():
                if self.robots.get(robot.robot) is robot:
                    del self.robots[robot.robot]
                return
            kept = self.journal.checkpoint(robot.robot, self.config.service.resume_max_age) if self.journal else None
            if kept is not None:
                robot._inbox.appendleft(("resume", kept, time.monotonic()))

    # ---- the cluster (cluster.py): which robots are this instance's, handing them over ----

    def _join(self, cluster: Cluster) -> None:
        """Start with what the other instances know (robots, last poses), then join: keep every robot's last pose,
        take the robots the rule gives this instance."""
        now = time.monotonic()
        robots, poses = cluster.check()
        with self.lock:
            self.known.update({r: now for r in robots})
            self.kept_poses.update(poses)
        cluster.robots = lambda: sorted(self.known)
        cluster.poses = lambda: dict(self.kept_poses)
        cluster.owned = lambda: sorted(self.owned)
        cluster.on_change = self._membership_changed
        self._declared.append(self.session.declare_subscriber(f"{self.prefix}/*/pose", self._keep_pose))
        cluster.join()
        self._membership_changed()

    def _membership_changed(self) -> None:
        with self.lock:
            self._yielded.clear()
            self._reassign()

    def _mine(self, robot_id: str, topic: str, payload: zenoh.ZBytes, t_received: float) -> bool:
        """Note an input of any robot (a new id changes the assignment) and keep its newest scan; True when the
        robot is this instance's. Under the lock, on a Zenoh thread: a dict lookup unless the robot is new."""
        if robot_id not in self.known:
            try:
                check_robot_id(robot_id)
            except FieldlocError:
                return True  # refused (and counted) by _robot, as without a cluster
            self.known[robot_id] = t_received
            self._reassign()
        self.known[robot_id] = t_received
        if topic == "scan":
            self.kept_scans[robot_id] = (payload, t_received)
        elif topic == "initialpose":  # a (re)start: where the robot's owner, whichever it becomes, begins
            data = payload.to_bytes()
            self.kept_poses[robot_id] = (peek_stamp(data) or 0.0, data)
        return robot_id in self.owned

    def _reassign(self) -> None:
        """Apply the rule to the live instances and known robots: release the robots that went to another instance,
        resume the ones that came here from their last pose (and answer their newest scan if it is newer). Under
        the lock."""
        owners = assign(self.known, self.cluster.members)
        owned = {r for r, i in owners.items() if i == self.instance} - self._yielded
        if owned == self.owned:
            return
        gained, lost = owned - self.owned, self.owned - owned
        self.owned = owned
        log.info("cluster %s: %d instances, %d robots; %s", self.cluster.name, len(self.cluster.members),
                 len(owners), describe(owners))
        for r in sorted(lost):
            if r in self.robots:
                self.robots[r].release()
            self._foreign[r] = 0
        for r in sorted(gained):
            kept = self.kept_poses.get(r)
            if kept is None:  # a new robot, or one no instance published a pose of: its own inputs start it
                continue
            stamp, pose = kept
            if not self._resume(r, pose):
                continue
            scan = self.kept_scans.get(r)
            if scan is not None and (peek_stamp(scan[0].to_bytes()) or 0.0) > stamp:
                self.robots[r].offer("scan", *scan)  # accepted by the instance before, not answered yet
            log.info("robot %s: now on this instance, resumed from its pose at %.3f s", r, stamp)

    def _keep_pose(self, sample: zenoh.Sample) -> None:
        """Keep the newest pose of every robot (any instance's), for taking the robot over. A pose of a robot this
        instance owns, from another instance, more than once (one in flight at a hand-over is normal) is two
        owners: views of the membership differ; the younger instance leaves the robot to the older one until the
        membership changes again."""
        robot_id = str(sample.key_expr).split("/")[-2]
        payload = sample.payload.to_bytes()
        stamp = peek_stamp(payload)
        sender = sample.attachment.to_bytes().decode() if sample.attachment is not None else None
        with self.lock:
            if stamp is not None:  # the newest to arrive: an initial pose after it starts the robot again
                self.kept_poses[robot_id] = (stamp, payload)
            if robot_id not in self.owned or sender in (None, self.instance):
                return
            self._foreign[robot_id] += 1
            if self._foreign[robot_id] < 2:
                return
            log.warning("ROBOT_TWO_OWNERS: robot %s: instance %s publishes its poses too (%d)", robot_id, sender,
                        self._foreign[robot_id])
            if sender < self.instance:
                self._yielded.add(robot_id)
                self._reassign()

    def _expire_loop(self) -> None:
        """Forget robots with no input for service.cluster_robot_timeout s (every instance sees the same inputs, so
        they forget them together), which rebalances the others."""
        timeout = self.config.service.cluster_robot_timeout
        while not self._stopped.wait(1.0):
            with self.lock:
                old = [r for r, t in self.known.items() if t < time.monotonic() - timeout]
                for r in old:
                    del self.known[r]
                    self.kept_scans.pop(r, None)
                if old:
                    log.info("cluster %s: no input from %s for %g s", self.cluster.name, ", ".join(old), timeout)
                    self._reassign()

    def _schedule(self, robot: Robot) -> None:
        """Put a robot with input into its lane's ready queue, unless it is there or being worked on. Under the lock."""
        if not robot.scheduled:
            robot.scheduled = True
            self._ready[robot.lane].append(robot)
            self._ready_cond[robot.lane].notify()

    def _reply_map_info(self, query: zenoh.Query) -> None:
        query.reply(query.key_expr, encode_json(self.info))

    def _reply_state(self, query: zenoh.Query) -> None:
        replied = False
        with self.lock:
            robots = [(r, robot) for r, robot in self.robots.items() if self.cluster is None or r in self.owned]
            known = bool(self.known) and any(query.key_expr.intersects(key(self.prefix, r, "state")) for r in self.known)
        for robot_id, robot in robots:
            state_key = key(self.prefix, robot_id, "state")
            if robot.last_status is not None and query.key_expr.intersects(state_key):
                query.reply(state_key, encode_json(robot.last_status))
                replied = True
        if not replied and not known and "*" not in str(query.key_expr):
            query.reply_err(encode_json({"code": "ROBOT_UNKNOWN", "message": f"{query.key_expr}: no status yet"}))

    def _relocalize(self, query: zenoh.Query) -> None:
        """Hand a relocalise request to the robot's lane (replied there, after the robot's earlier inputs)."""
        robot_id = str(query.key_expr).split("/")[-2]
        with self.lock:
            if self.cluster is not None and robot_id not in self.owned:
                # another instance's robot; an unknown one is answered by the oldest instance alone
                if robot_id in self.known or self.instance != min(self.cluster.members):
                    return
            robot = self.robots.get(robot_id)
            if robot is not None:
                robot.offer("relocalize", query, time.monotonic())
                self._schedule(robot)
        if robot is None:
            query.reply_err(encode_json({"code": "ROBOT_UNKNOWN", "message": f"{query.key_expr}: no such robot"}))

    def _reply_robots(self, query: zenoh.Query) -> None:
        with self.lock:  # a cluster's instances all answer with every robot they know
            robots = sorted(self.robots) if self.cluster is None else sorted(self.known)
        query.reply(query.key_expr, encode_json(robots))

    # ---- housekeeping: stale robots; the log, one line per robot every service.log_interval seconds ----

    def _housekeeping(self) -> None:
        interval, stale_after = self.config.service.log_interval, self.config.service.stale_after
        tick = min(interval, stale_after / 4) if stale_after else interval
        logged = time.monotonic()
        while not self._stopped.wait(tick):
            now = time.monotonic()
            with self.lock:
                if stale_after:
                    for robot in self.robots.values():
                        if not robot.freeing and not robot.scheduled and now - robot.last_input > stale_after:
                            robot.freeing = True
                            robot._inbox.append(("forget", b"", now))
                            self._schedule(robot)
                robots = sorted((r, robot) for r, robot in self.robots.items()
                                if self.cluster is None or r in self.owned)
            if now - logged < interval:
                continue
            logged = now
            for robot_id, robot in robots:
                recent = [ms for t, ms in list(robot.latencies) if t > now - interval]
                lat = (f"latency p50 {np.percentile(recent, 50):.0f} ms, p99 {np.percentile(recent, 99):.0f} ms"
                       if recent else "no poses")
                c = dict(robot.counts)
                log.info("robot %s: %.1f Hz, %s, %s; received %d, processed %d, dropped %d, rejected %d", robot_id,
                         len(recent) / interval, lat, robot.state,
                         c["scans_received"], c["scans_processed"], c["scans_dropped"], c["scans_rejected"])

def open_cluster_session(zconfig: zenoh.Config, name: str) -> zenoh.Session:
    """A session for `serve --cluster`: a router that cannot be reached is CLUSTER_UNREACHABLE, never a solo service."""
    try:
        return open_session(zconfig)
    except FieldlocError as e:
        raise FieldlocError("CLUSTER_UNREACHABLE", f"cluster {name}: {e.message}") from None


def start_server(session: zenoh.Session, map_file: Path, config: Config, echo: Callable[[str], None],
                 cluster: Cluster | None = None) -> Server:
    """Load (or build and cache) the map's field and serve it on `session` (in `cluster` when given). With tracker
    processes the loaded field goes when this returns: the server keeps only its mapping of the shared file, so
    this process adds no copy of its own."""
    field, info = load_field(map_file, config.field)
    points = load_map(map_file)
    echo(f"{map_file}: {len(points)} points; field {'loaded' if info['cached'] else 'built'} in "
         f"{info['seconds']:.1f} s ({info['cache']}), {field.nbytes / 1e6:.1f} MB")
    return Server(session, field, config, map_info(points, field), points, cluster)


def serve(map_file: Path, config: Config, zconfig: zenoh.Config, echo: Callable[[str], None],
          cluster_name: str | None = None) -> None:
    """`fieldloc serve`: serve the map until SIGINT or SIGTERM, stop cleanly. With `cluster_name`, first reach the
    site's router and check the cluster's map, then serve the robots the cluster's rule gives this instance."""
    session = open_cluster_session(zconfig, cluster_name) if cluster_name else None
    try:
        cluster = None
        if session is not None:
            cluster = Cluster(session, zconfig, config.service.prefix, cluster_name, map_file,
                              config.service.cluster_connect_timeout)
            cluster.check()  # a map mismatch fails now, before the field is loaded
        stop = threading.Event()
        previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
        session = session or open_session(zconfig)
        try:
            with start_server(session, map_file, config, echo, cluster):
                mode = json.loads(zconfig.get_json("mode"))
                echo(f"fieldloc service ({mode}) listening on {', '.join(endpoints(zconfig, 'listen')) or 'nothing'}"
                     f"{'; connecting to ' + ', '.join(endpoints(zconfig, 'connect')) if endpoints(zconfig, 'connect') else ''}"
                     f"; keys {config.service.prefix}/<robot>/{{scan,initialpose,landmarks,pose,status,state,relocalize}}"
                     + (f"; cluster {cluster_name} as instance {cluster.id}" if cluster else ""))
                while not stop.wait(0.2):
                    if cluster is not None and cluster.failed is not None:
                        raise cluster.failed
                echo("stopping: finishing the inputs in hand")
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)
    finally:
        if session is not None:
            session.close()
    echo("stopped")
