"""The localisation service: one Zenoh session, one shared likelihood field, per robot a latest-only scan slot,
an inbox, counters and a track (track.py) in one of the server's lanes (trackers.py: this process or a tracker
process), and worker threads that take the robots in turn. Zenoh callbacks only hand payloads over;
decoding and tracking run in the lanes."""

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
from fieldloc.matching.maps import load_map
from fieldloc.landmarks.landmark_map import load_landmark_map
from fieldloc.service.transport.cluster import Cluster, assign, describe
from fieldloc.service.transport.codecs import check_robot_id, encode_json, encode_scan, key, peek_stamp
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
    """One robot: a latest-only slot for scans, a bounded inbox for initial poses and landmarks, its counters and
    publishers. Its track lives in one of the server's lanes (`lane`); the server's workers take its inputs one at
    a time (never two workers on one robot)."""

    def __init__(self, robot: str, server: "Server", lane: int):
        self.robot, self.server, self.lane = robot, server, lane
        self.counts = Counter(scans_received=0, scans_processed=0, scans_dropped=0, scans_rejected=0,
                              messages_rejected=0, messages_dropped=0)
        self.landmarks_rejected: Counter = Counter()
        self.last_status: dict | None = None
        self.latencies: deque = deque(maxlen=1000)  # (monotonic s, latency ms) of processed scans, for the log
        self.state = "starting"  # the track's state after the robot's last input
        self.reason = ""  # ... and why it is in that state
        self.transitions: list = []  # the changes of state the last input caused
        self.started = False  # publishers declared, by the first worker that takes this robot
        self.scheduled = False  # in the server's ready queue or being worked on
        self._scan = None  # (payload, receipt time): the newest scan not yet taken
        self._inbox: deque = deque()

    # ---- under the server's lock ----

    def offer(self, kind: str, payload: zenoh.ZBytes | bytes, t_received: float) -> None:
        """Put a scan into the slot (replacing a stale one, counted as dropped) or a message into the inbox."""
        if kind == "scan":
            self.counts["scans_received"] += 1
            if self._scan is not None:
                self.counts["scans_dropped"] += 1
            self._scan = (payload, t_received)
        elif len(self._inbox) >= self.server.config.service.inbox:
            self.counts["messages_dropped"] += 1
        else:
            self._inbox.append((kind, payload, t_received))

    def release(self) -> None:
        """The robot moved to another instance: its waiting inputs are that instance's now (it keeps the newest
        scan of every robot too)."""
        self._scan = None
        self._inbox = deque(item for item in self._inbox if item[0] == "relocalize")  # a query is answered here

    def pending(self) -> bool:
        return self._scan is not None or bool(self._inbox)

    def take(self) -> tuple[str, zenoh.ZBytes, float]:
        """The next input: queued initial poses and landmarks go before the scan in the slot."""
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

    def handle(self, kind: str, payload: zenoh.ZBytes | zenoh.Query, t_received: float) -> None:
        """Process one input in the robot's lane and publish its answer: a processed scan gets a status (and a
        pose, unless it is relocalising without a candidate), every failure one error status, so an accepted scan
        is always answered; a relocalise request (its Zenoh query) gets its reply and a status."""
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
                self._pose_pub.put(outcome.pose, attachment=self.server.instance)
            if outcome.debug_scan is not None:
                self._debug_pub.put(outcome.debug_scan)
            with self.server.lock:
                self.counts["scans_processed"] += 1
            self.latencies.append((time.monotonic(), latency_ms))
            self._publish_status(kind, outcome.stamp, None, outcome.score, outcome.inlier_fraction, latency_ms,
                                 outcome.step_ms, wait_ms)
        elif kind in ("initialpose", "resume", "relocalize"):
            self._publish_status(kind, outcome.stamp)

    def _publish_status(self, kind: str, stamp: float | None, error: dict | None = None, score=None,
                        inlier_fraction=None, latency_ms=None, step_ms=None, wait_ms=None) -> None:
        """The status JSON; all but the state and counters describe the input it answers (`input`, `stamp`)."""
        with self.server.lock:
            counts = dict(self.counts)
        status = {"robot": self.robot, "state": self.state, "reason": self.reason, "transitions": self.transitions,
                  "input": kind, "stamp": stamp,
                  "score": _number(score), "inlier_fraction": _number(inlier_fraction),
                  "latency_ms": _number(latency_ms), "step_ms": _number(step_ms), "wait_ms": _number(wait_ms),
                  **counts, "last_error": error}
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
    time, so a robot never waits behind another robot's backlog and a slow robot holds at most one worker.
    `warm_up_points` (the map's points) warms every lane up before the first input; with service.debug they are
    also the map/cloud reply."""

    TOPICS = ("scan", "initialpose", "landmarks")

    def __init__(self, session: zenoh.Session, field: LikelihoodField, config: Config, info: dict,
                 warm_up_points: np.ndarray | None = None, cluster: Cluster | None = None):
        self.session, self.config, self.info, self.cluster = session, config, info, cluster
        self.prefix = config.service.prefix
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
        self._threads = [threading.Thread(target=self._work, args=(lane,), name=f"fieldloc-worker-{k}", daemon=True)
                         for k, lane in enumerate(workers)]
        self._threads.append(threading.Thread(target=self._log_loop, name="fieldloc-log", daemon=True))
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
                robot.scheduled = robot.pending()
                if robot.scheduled:  # to the back of the queue: robots take turns
                    ready.append(robot)
                    cond.notify()

    # ---- Zenoh callbacks: hand over, never work ----

    def _robot(self, robot_id: str) -> Robot | None:
        """The robot, created on its first message; None (logged) for an id the contract refuses. Under the lock."""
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
            return None
        members = Counter(r.lane for r in self.robots.values())
        lane = min(range(len(self.lanes)), key=lambda k: members[k])
        robot = self.robots[robot_id] = Robot(robot_id, self, lane)
        log.info("robot %s: first message%s", robot_id, f"; tracker process {lane}" if len(self.lanes) > 1 else "")
        return robot

    def _callback(self, topic: str):
        def on_sample(sample: zenoh.Sample) -> None:
            t_received = time.monotonic()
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

    # ---- the log: one line per robot every service.log_interval seconds ----

    def _log_loop(self) -> None:
        interval = self.config.service.log_interval
        while not self._stopped.wait(interval):
            now = time.monotonic()
            with self.lock:
                robots = sorted((r, robot) for r, robot in self.robots.items() if self.cluster is None or r in self.owned)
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


def serve(map_file: Path, config: Config, zconfig: zenoh.Config, echo: Callable[[str], None],
          cluster_name: str | None = None) -> None:
    """`fieldloc serve`: load (or build and cache) the map's field, serve until SIGINT or SIGTERM, stop cleanly.
    With `cluster_name`, first reach the site's router and check the cluster's map, then serve the robots the
    cluster's rule gives this instance."""
    session = open_cluster_session(zconfig, cluster_name) if cluster_name else None
    try:
        cluster = None
        if session is not None:
            cluster = Cluster(session, zconfig, config.service.prefix, cluster_name, map_file,
                              config.service.cluster_connect_timeout)
            cluster.check()  # a map mismatch fails now, before the field is loaded
        field, info = load_field(map_file, config.field)
        points = load_map(map_file)
        echo(f"{map_file}: {len(points)} points; field {'loaded' if info['cached'] else 'built'} in "
             f"{info['seconds']:.1f} s ({info['cache']}), {field.nbytes / 1e6:.1f} MB")
        stop = threading.Event()
        previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
        session = session or open_session(zconfig)
        try:
            with Server(session, field, config, map_info(points, field), points, cluster):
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
