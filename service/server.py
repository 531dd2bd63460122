"""The localisation service: one Zenoh session, one shared likelihood field, per robot a tracker (made by
landmarks.make_localizer from the config), a latest-only scan slot and counters, and a few worker threads that take
the robots in turn. Zenoh callbacks only hand payloads over; decoding and tracking run in the workers."""

import json
import logging
import signal
import threading
import time
from collections import Counter, deque
from pathlib import Path
from typing import Callable

import gtsam
import numpy as np
import zenoh

from fieldloc.landmarks import make_localizer
from fieldloc.landmarks.observations import parse_landmark_message
from fieldloc.matching.config import Config
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.field import LikelihoodField
from fieldloc.matching.fieldcache import load_field
from fieldloc.matching.localizer import WAITING_FOR_POSE
from fieldloc.matching.maps import load_map
from fieldloc.matching.se3 import inverse, pose_from_xyzrpy

from .codecs import (check_robot_id, covariance_from_ros, covariance_to_ros, decode_json, decode_pose, decode_scan,
                     encode_json, encode_pose, encode_scan, key)
from .session import endpoints, open_session

log = logging.getLogger("fieldloc")

# answers are small and wanted now: express (no batching), above bulk data (scans go at DATA). Congestion control
# stays DROP: a worker must never block on one robot's congested link while other robots wait for it.
POSE_QOS = dict(priority=zenoh.Priority.INTERACTIVE_HIGH, express=True, congestion_control=zenoh.CongestionControl.DROP)
STATUS_QOS = dict(priority=zenoh.Priority.INTERACTIVE_LOW, express=True, congestion_control=zenoh.CongestionControl.DROP)


def map_info(points_map: np.ndarray, field: LikelihoodField) -> dict:
    """The `<prefix>/map/info` reply: point count, bounds (m, map frame), finest field resolution, frame id."""
    return {"frame_id": "map", "points": int(len(points_map)),
            "bounds": {"min": points_map.min(axis=0).tolist(), "max": points_map.max(axis=0).tolist()},
            "voxel_size": field.levels[-1].resolution, "field_resolutions": [g.resolution for g in field.levels],
            "field_bytes": int(field.nbytes)}


def lidar_to_base(T_map_lidar: np.ndarray, cov_lidar: np.ndarray,
                  T_base_lidar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T_map_base, its (6, 6) GTSAM-order covariance) from T_map_lidar's: Σ_base = Ad Σ Adᵀ, Ad the adjoint of
    T_base_lidar. With inverse(T_base_lidar) it goes back from base to lidar."""
    Ad = gtsam.Pose3(T_base_lidar).AdjointMap()
    return T_map_lidar @ inverse(T_base_lidar), Ad @ cov_lidar @ Ad.T


def warm_up(field: LikelihoodField, config: Config, points_map: np.ndarray) -> float:
    """Run a throwaway tracker over a piece of the map, so the first robot's first scans do not pay for loading
    compiled kernels; returns the seconds it took."""
    t0 = time.perf_counter()
    T = np.eye(4)
    T[:3, 3] = points_map[len(points_map) // 2] + [0.0, 0.0, 1.5]
    near = points_map[np.linalg.norm(points_map - T[:3, 3], axis=1) < config.preprocess.max_range / 2]
    scan = (near[:: max(1, len(near) // 20_000)] - T[:3, 3]).astype(np.float32)
    decode_scan(encode_scan(scan, 0.0))  # rosbags builds its (de)serialisers on first use
    decode_pose(encode_pose(T, np.eye(6), 0.0))
    tracker = make_localizer(field, config)
    tracker.reset(T)
    for k in range(2):  # the odometry registers from the second scan on
        try:
            tracker.step(scan, name="warm-up", stamp=0.1 * k)
        except FieldlocError as e:  # a map too small to make a scan of: nothing to warm up
            log.info("warm-up skipped: %s", e)
            break
    return time.perf_counter() - t0


def _number(value) -> float | None:
    return float(value) if value is not None and np.isfinite(value) else None


class Robot:
    """One robot: its tracker, a latest-only slot for scans, a bounded inbox for initial poses and landmarks, and
    its counters. The server's workers take its inputs one at a time (never two workers on one robot)."""

    def __init__(self, robot: str, server: "Server"):
        self.robot, self.server = robot, server
        self.counts = Counter(scans_received=0, scans_processed=0, scans_dropped=0, scans_rejected=0,
                              messages_rejected=0, messages_dropped=0)
        self.landmarks_rejected: Counter = Counter()
        self.last_status: dict | None = None
        self.latencies: deque = deque(maxlen=1000)  # (monotonic s, latency ms) of processed scans, for the log
        self.tracker = None  # made, with the publishers, by the first worker that takes this robot
        self.scheduled = False  # in the server's ready queue or being worked on
        self._scan = None  # (payload, receipt time): the newest scan not yet taken
        self._inbox: deque = deque()
        self._last_stamp: float | None = None

    # ---- under the server's lock ----

    def offer(self, kind: str, payload: zenoh.ZBytes, t_received: float) -> None:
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
        self.tracker = make_localizer(self.server.field, self.server.config)
        self._pose_pub = session.declare_publisher(key(prefix, self.robot, "pose"), **POSE_QOS)
        self._status_pub = session.declare_publisher(key(prefix, self.robot, "status"), **STATUS_QOS)

    def close(self) -> None:
        if self.tracker is not None:
            self._pose_pub.undeclare()
            self._status_pub.undeclare()

    def handle(self, kind: str, payload: zenoh.ZBytes, t_received: float) -> None:
        """Process one input; every failure becomes one error status, so an accepted scan is always answered."""
        name = f"{self.robot}/{kind}"
        try:
            if kind == "scan":
                self._process_scan(payload.to_bytes(), name, t_received)
            elif kind == "initialpose":
                self._process_initial_pose(payload.to_bytes(), name)
            else:
                self._process_landmarks(payload.to_bytes(), name)
        except FieldlocError as e:
            self._reject(kind, e, None)
        except Exception as e:  # a bug or a library failure must not kill the robot's worker: report it, go on
            log.exception("%s: internal error", name)
            self._reject(kind, FieldlocError("INTERNAL_ERROR", f"{name}: {type(e).__name__}: {e}"), None)

    def _process_scan(self, payload: bytes, name: str, t_received: float) -> None:
        wait_ms = (time.monotonic() - t_received) * 1e3  # in the slot, while this robot's previous input ran
        scan = decode_scan(payload, name, self.server.config.preprocess.max_points)
        stamp = scan.stamp
        try:
            if self._last_stamp is not None and stamp <= self._last_stamp:
                raise FieldlocError("STAMP_BACKWARDS", f"{name}: stamp {stamp:.9f} s is not after "
                                                       f"{self._last_stamp:.9f} s")
            self._last_stamp = stamp
            if self.tracker.state == WAITING_FOR_POSE:
                raise FieldlocError("NO_INITIAL_POSE", f"{name}: no initial pose yet; publish one to "
                                                       f"{key(self.server.prefix, self.robot, 'initialpose')}")
            est = self.tracker.step(scan.points, name=name, stamp=stamp, times=scan.times)
        except FieldlocError as e:  # answered with the scan's stamp, so the robot knows which scan failed
            self._reject("scan", e, stamp)
            return
        T_map_base, cov_base = lidar_to_base(est.T_map_lidar, est.covariance, self.server.T_base_lidar)
        pose = encode_pose(T_map_base, covariance_to_ros(T_map_base[:3, :3], cov_base), (scan.sec, scan.nanosec))
        latency_ms = (time.monotonic() - t_received) * 1e3
        self._pose_pub.put(pose)
        with self.server.lock:
            self.counts["scans_processed"] += 1
        self.latencies.append((time.monotonic(), latency_ms))
        self._publish_status("scan", stamp, None, est.match.score, est.match.inlier_fraction, latency_ms, est.step_ms,
                             wait_ms)

    def _process_initial_pose(self, payload: bytes, name: str) -> None:
        pose = decode_pose(payload, name)
        if pose.frame_id not in ("map", ""):
            raise FieldlocError("POSE_FRAME", f"{name}: frame_id {pose.frame_id!r}, expected 'map'")
        cov_base = covariance_from_ros(pose.T[:3, :3], pose.covariance)
        T_map_lidar, cov_lidar = lidar_to_base(pose.T, cov_base, inverse(self.server.T_base_lidar))
        self.tracker.reset(T_map_lidar, cov_lidar)
        self._last_stamp = None  # a new run may replay earlier stamps
        self._publish_status("initialpose", pose.stamp)

    def _process_landmarks(self, payload: bytes, name: str) -> None:
        message = parse_landmark_message(decode_json(payload, "LANDMARKS_INVALID", name), name)
        if not hasattr(self.tracker, "add_landmarks"):
            raise FieldlocError("LANDMARKS_UNUSED", f"{name}: landmarks need the fused tracker (config fusion)")
        self.landmarks_rejected.update(self.tracker.add_landmarks(message))

    def _reject(self, kind: str, error: FieldlocError, stamp: float | None) -> None:
        with self.server.lock:
            self.counts["scans_rejected" if kind == "scan" else "messages_rejected"] += 1
        self._publish_status(kind, stamp, {"code": error.code, "message": error.message})

    def _publish_status(self, kind: str, stamp: float | None, error: dict | None = None, score=None,
                        inlier_fraction=None, latency_ms=None, step_ms=None, wait_ms=None) -> None:
        """The status JSON; all but the state and counters describe the input it answers (`input`, `stamp`)."""
        with self.server.lock:
            counts = dict(self.counts)
        status = {"robot": self.robot, "state": self.tracker.state, "input": kind, "stamp": stamp,
                  "score": _number(score), "inlier_fraction": _number(inlier_fraction),
                  "latency_ms": _number(latency_ms), "step_ms": _number(step_ms), "wait_ms": _number(wait_ms),
                  **counts, "last_error": error}
        if self.landmarks_rejected:
            status["landmarks_rejected"] = dict(self.landmarks_rejected)
        self.last_status = status
        self._status_pub.put(encode_json(status))


class Server:
    """Serves any number of robots over one Zenoh session against one likelihood field; use as a context manager.

    `service.workers` threads take ready robots in turn (round robin), one input at a time, so a robot never
    waits behind another robot's backlog and a slow robot holds at most one worker."""

    TOPICS = ("scan", "initialpose", "landmarks")

    def __init__(self, session: zenoh.Session, field: LikelihoodField, config: Config, info: dict):
        self.session, self.field, self.config, self.info = session, field, config, info
        self.prefix = config.service.prefix
        x, y, z, roll, pitch, yaw = config.robot.T_base_lidar
        self.T_base_lidar = pose_from_xyzrpy(x, y, z, *np.radians([roll, pitch, yaw]))
        self.robots: dict[str, Robot] = {}
        self.invalid_ids: Counter = Counter()
        self.lock = threading.Lock()  # guards robots, their slots, inboxes and counters, and the ready queue
        self._ready_cond = threading.Condition(self.lock)
        self._ready: deque[Robot] = deque()
        self._stopped = threading.Event()
        self._threads = [threading.Thread(target=self._work, name=f"fieldloc-worker-{k}", daemon=True)
                         for k in range(config.service.workers)]
        self._threads.append(threading.Thread(target=self._log_loop, name="fieldloc-log", daemon=True))
        for t in self._threads:
            t.start()
        self._declared = [session.declare_subscriber(f"{self.prefix}/*/{topic}", self._callback(topic))
                          for topic in self.TOPICS]
        self._declared += [session.declare_queryable(f"{self.prefix}/map/info", self._reply_map_info),
                           session.declare_queryable(f"{self.prefix}/*/state", self._reply_state),
                           session.declare_queryable(f"{self.prefix}/robots", self._reply_robots)]

    def __enter__(self) -> "Server":
        return self

    def __exit__(self, *_) -> None:
        self.close()

    def close(self) -> None:
        """Stop taking input, let the workers finish the inputs they hold, stop the log."""
        for d in self._declared:
            d.undeclare()
        self._declared = []
        with self.lock:
            self._stopped.set()
            self._ready_cond.notify_all()
        for t in self._threads:
            t.join()
        for robot in self.robots.values():
            robot.close()

    # ---- the workers ----

    def _work(self) -> None:
        while True:
            with self.lock:
                while not self._ready and not self._stopped.is_set():
                    self._ready_cond.wait()
                if self._stopped.is_set():
                    return
                robot = self._ready.popleft()
                kind, payload, t_received = robot.take()
            if robot.tracker is None:
                robot.start()
            robot.handle(kind, payload, t_received)
            with self.lock:
                robot.scheduled = robot.pending()
                if robot.scheduled:  # to the back of the queue: robots take turns
                    self._ready.append(robot)
                    self._ready_cond.notify()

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
        robot = self.robots[robot_id] = Robot(robot_id, self)
        log.info("robot %s: first message", robot_id)
        return robot

    def _callback(self, topic: str):
        def on_sample(sample: zenoh.Sample) -> None:
            t_received = time.monotonic()
            with self.lock:
                robot = self._robot(str(sample.key_expr).split("/")[-2])
                if robot is None:
                    return
                robot.offer(topic, sample.payload, t_received)
                if not robot.scheduled:
                    robot.scheduled = True
                    self._ready.append(robot)
                    self._ready_cond.notify()
        return on_sample

    def _reply_map_info(self, query: zenoh.Query) -> None:
        query.reply(query.key_expr, encode_json(self.info))

    def _reply_state(self, query: zenoh.Query) -> None:
        replied = False
        with self.lock:
            robots = list(self.robots.items())
        for robot_id, robot in robots:
            state_key = key(self.prefix, robot_id, "state")
            if robot.last_status is not None and query.key_expr.intersects(state_key):
                query.reply(state_key, encode_json(robot.last_status))
                replied = True
        if not replied and "*" not in str(query.key_expr):
            query.reply_err(encode_json({"code": "ROBOT_UNKNOWN", "message": f"{query.key_expr}: no status yet"}))

    def _reply_robots(self, query: zenoh.Query) -> None:
        with self.lock:
            robots = sorted(self.robots)
        query.reply(query.key_expr, encode_json(robots))

    # ---- the log: one line per robot every service.log_interval seconds ----

    def _log_loop(self) -> None:
        interval = self.config.service.log_interval
        while not self._stopped.wait(interval):
            now = time.monotonic()
            with self.lock:
                robots = sorted(self.robots.items())
            for robot_id, robot in robots:
                recent = [ms for t, ms in list(robot.latencies) if t > now - interval]
                lat = (f"latency p50 {np.percentile(recent, 50):.0f} ms, p99 {np.percentile(recent, 99):.0f} ms"
                       if recent else "no poses")
                c = dict(robot.counts)
                log.info("robot %s: %.1f Hz, %s, %s; received %d, processed %d, dropped %d, rejected %d", robot_id,
                         len(recent) / interval, lat, robot.tracker.state if robot.tracker else "starting",
                         c["scans_received"], c["scans_processed"], c["scans_dropped"], c["scans_rejected"])

def serve(map_file: Path, config: Config, zconfig: zenoh.Config, echo: Callable[[str], None]) -> None:
    """`fieldloc serve`: load (or build and cache) the map's field, serve until SIGINT or SIGTERM, stop cleanly."""
    field, info = load_field(map_file, config.field)
    points = load_map(map_file)
    echo(f"{map_file}: {len(points)} points; field {'loaded' if info['cached'] else 'built'} in "
         f"{info['seconds']:.1f} s ({info['cache']}), {field.nbytes / 1e6:.1f} MB")
    log.info("warmed up in %.1f s", warm_up(field, config, points))
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with open_session(zconfig) as session, Server(session, field, config, map_info(points, field)):
            mode = json.loads(zconfig.get_json("mode"))
            echo(f"fieldloc service ({mode}) listening on {', '.join(endpoints(zconfig, 'listen')) or 'nothing'}"
                 f"{'; connecting to ' + ', '.join(endpoints(zconfig, 'connect')) if endpoints(zconfig, 'connect') else ''}"
                 f"; keys {config.service.prefix}/<robot>/{{scan,initialpose,landmarks,pose,status,state}}")
            while not stop.wait(0.5):
                pass
            echo("stopping: finishing the inputs in hand")
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    echo("stopped")
