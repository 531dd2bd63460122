"""The client library for robot processes: publish scans, initial poses and landmarks to the service, receive poses
and status, all in the wire contract of service/transport/codecs.py."""

import logging
import queue
import time
from dataclasses import dataclass
from typing import Callable, Iterator, Sequence

import numpy as np
import zenoh

from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.service.transport.codecs import (
    check_robot_id,
    decode_json,
    decode_pose,
    decode_scan,
    encode_landmarks,
    encode_pose,
    encode_scan,
    key,
)
from fieldloc.service.transport.contract import Input
from fieldloc.service.transport.session import DEFAULT_ENDPOINT, open_session, zenoh_config

log = logging.getLogger("fieldloc")


@dataclass
class PoseUpdate:
    """A pose from the service: T_map_base (4, 4), covariance (6, 6) in ROS order (x, y, z, rotation about the
    map's X, Y, Z), the scan's stamp exactly (sec, nanosec) and the monotonic time it arrived."""

    robot: str
    T_map_base: np.ndarray
    covariance: np.ndarray
    sec: int
    nanosec: int
    received: float

    @property
    def stamp(self) -> float:
        return self.sec + self.nanosec * 1e-9


class Client:
    """A Zenoh session speaking to the service (a Zenoh client by default, or as `zenoh_config_file` says).
    `robot` is the default robot id of the publish calls and, when given, the only robot whose poses and status
    are received (None: all robots)."""

    def __init__(self, connect: str | Sequence[str] = DEFAULT_ENDPOINT, robot: str | None = None,
                 prefix: str = "fieldloc", mode: str | None = None, zenoh_config_file: str | None = None):
        self.prefix, self.robot = prefix, None if robot is None else check_robot_id(robot)
        connect = [connect] if isinstance(connect, str) else list(connect)
        if mode is None and zenoh_config_file is None:
            mode = "client"
        self.session = open_session(zenoh_config(mode, connect=connect, config_file=zenoh_config_file))
        self._pose_callbacks: list[Callable[[PoseUpdate], None]] = []
        self._status_callbacks: list[Callable[[dict], None]] = []
        self._poses: queue.Queue = queue.Queue()
        self._publishers: dict[str, zenoh.Publisher] = {}
        who = robot or "*"
        self._subscribers = [self.session.declare_subscriber(key(prefix, who, "pose"), self._on_pose),
                             self.session.declare_subscriber(key(prefix, who, "status"), self._on_status)]

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *_) -> None:
        self.close()

    def close(self) -> None:
        for s in self._subscribers:
            s.undeclare()
        self.session.close()

    # ---- robot -> service ----

    def _robot(self, robot: str | None) -> str:
        robot = robot or self.robot
        if robot is None:
            raise FieldlocError(Code.ROBOT_ID_INVALID, "no robot id: pass robot=... here or to Client()")
        return check_robot_id(robot)

    def _put(self, robot: str, topic: str, payload: bytes) -> None:
        k = key(self.prefix, robot, topic)
        if k not in self._publishers:
            # BLOCK: when the link is congested the robot waits rather than Zenoh dropping the newest scan; the
            # service's latest-only slot is where stale scans are dropped, and counted
            self._publishers[k] = self.session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
        self._publishers[k].put(payload)

    def publish_scan(self, points: np.ndarray, stamp: float | tuple[int, int], robot: str | None = None,
                     times: np.ndarray | None = None) -> float:
        """Publish a scan (N, 3) in the lidar frame, stamp in s (or (sec, nanosec)), optional per-point times (N,)
        s; returns the monotonic time it was handed to Zenoh."""
        payload = encode_scan(points, stamp, times)
        t = time.monotonic()
        self._put(self._robot(robot), Input.SCAN, payload)
        return t

    def publish_raw(self, topic: str, payload: bytes, robot: str | None = None) -> None:
        """Publish a payload as is to `<prefix>/<robot>/<topic>` (tools and tests of the contract)."""
        self._put(self._robot(robot), topic, payload)

    def set_initial_pose(self, T_map_base: np.ndarray, covariance: np.ndarray | None = None, robot: str | None = None,
                         stamp: float = 0.0) -> None:
        """(Re)start tracking from T_map_base; covariance (6, 6) in ROS order (default: 0.5 m, 5 degrees)."""
        if covariance is None:
            covariance = np.diag([0.25, 0.25, 0.25, *[np.radians(5.0) ** 2] * 3])
        self._put(self._robot(robot), Input.INITIALPOSE, encode_pose(T_map_base, covariance, stamp))

    def publish_landmarks(self, stamp: float, observations: list[dict], robot: str | None = None) -> None:
        """Publish one instant's landmark observations (base frame; see codecs.encode_landmarks)."""
        self._put(self._robot(robot), Input.LANDMARKS, encode_landmarks(stamp, observations))

    # ---- service -> robot ----

    def on_pose(self, callback: Callable[[PoseUpdate], None]) -> None:
        """Call `callback(PoseUpdate)` for every pose (on a Zenoh thread: keep it short)."""
        self._pose_callbacks.append(callback)

    def on_status(self, callback: Callable[[dict], None]) -> None:
        """Call `callback(status dict)` for every status (on a Zenoh thread: keep it short)."""
        self._status_callbacks.append(callback)

    def poses(self, timeout: float | None = None) -> Iterator[PoseUpdate]:
        """Iterate over the poses as they arrive; stops after `timeout` s without one (None: never)."""
        while True:
            try:
                yield self._poses.get(timeout=timeout)
            except queue.Empty:
                return

    def _on_pose(self, sample: zenoh.Sample) -> None:
        received = time.monotonic()
        robot = str(sample.key_expr).split("/")[-2]
        try:
            pose = decode_pose(sample.payload.to_bytes(), str(sample.key_expr))
        except FieldlocError as e:
            log.warning("%s", e)
            return
        update = PoseUpdate(robot, pose.T, pose.covariance, pose.sec, pose.nanosec, received)
        self._poses.put(update)
        for callback in self._pose_callbacks:
            callback(update)

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            status = decode_json(sample.payload.to_bytes(), Code.STATUS_INVALID, str(sample.key_expr))
        except FieldlocError as e:
            log.warning("%s", e)
            return
        for callback in self._status_callbacks:
            callback(status)

    # ---- queryables ----

    def _get(self, selector: str, timeout: float) -> list:
        replies = []
        for reply in self.session.get(selector, timeout=timeout):
            if reply.ok is not None:
                replies.append(decode_json(reply.ok.payload.to_bytes(), Code.REPLY_INVALID, selector))
            else:
                replies.append(decode_json(reply.err.payload.to_bytes(), Code.REPLY_INVALID, selector))
        return replies

    def map_info(self, timeout: float = 2.0) -> dict | None:
        """The service's map (points, bounds, voxel size, frame id), or None when no service answers."""
        replies = self._get(f"{self.prefix}/map/info", timeout)
        return replies[0] if replies else None

    def map_cloud(self, timeout: float = 10.0) -> np.ndarray | None:
        """The service's map points (N, 3) float32 in the map frame, downsampled (the debug key map/cloud), or None
        when the service does not offer it (service.debug off)."""
        selector = f"{self.prefix}/map/cloud"
        for reply in self.session.get(selector, timeout=timeout):
            if reply.ok is not None:
                return decode_scan(reply.ok.payload.to_bytes(), selector, max_points=1 << 31).points
        return None

    def map_landmarks(self, timeout: float = 2.0) -> dict | None:
        """The landmark map {"ids", "positions" (K, 3) m, map frame} (the debug key map/landmarks), or None."""
        replies = self._get(f"{self.prefix}/map/landmarks", timeout)
        return replies[0] if replies else None

    def state(self, robot: str | None = None, timeout: float = 2.0) -> dict | None:
        """The last status the service published for the robot, or None when it has none."""
        replies = [r for r in self._get(key(self.prefix, self._robot(robot), "state"), timeout) if "robot" in r]
        return replies[0] if replies else None

    def relocalize(self, robot: str | None = None, timeout: float = 30.0) -> dict:
        """Ask the service to relocalise the robot on its last scan (map-wide): the reply {"robot", "state",
        "reason", "candidate": {"pose": [x, y, z, roll, pitch, yaw] (m, deg, T_map_base), "score",
        "inlier_fraction"} or None}, or an error {"code", "message"} (ROBOT_UNKNOWN, NO_SCAN, ...);
        SERVICE_UNREACHABLE when nothing answers within `timeout` s."""
        selector = key(self.prefix, self._robot(robot), Input.RELOCALIZE)
        replies = self._get(selector, timeout)
        if not replies:
            raise FieldlocError(Code.SERVICE_UNREACHABLE, f"no answer to {selector} within {timeout:.0f} s")
        return replies[0]

    def robots(self, timeout: float = 2.0) -> list[str]:
        """The robots the service knows."""
        replies = self._get(f"{self.prefix}/robots", timeout)
        return replies[0] if replies else []

    def wait_for_service(self, timeout: float = 10.0) -> dict:
        """Block until the service answers map/info; SERVICE_UNREACHABLE after `timeout` s."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            info = self.map_info(timeout=min(1.0, max(0.1, end - time.monotonic())))
            if info is not None:
                return info
            time.sleep(0.1)
        raise FieldlocError(Code.SERVICE_UNREACHABLE, f"no fieldloc service answered {self.prefix}/map/info "
                                                   f"within {timeout:.0f} s")

