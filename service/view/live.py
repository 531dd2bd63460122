"""`fieldloc view`: a Zenoh subscriber of a running service that draws what it publishes into a Recording: the map
(the debug key map/cloud, else the box of map/info's bounds), every robot's poses with their state, status
counters, landmark sightings and, with the service's debug keys on, its downsampled aligned scans."""

import logging
import queue
import threading
import time

import numpy as np
import zenoh

from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.service.transport.client import Client, PoseUpdate
from fieldloc.service.transport.codecs import decode_json, decode_scan
from fieldloc.service.transport.contract import Input, Status
from fieldloc.service.view.recording import Recording

log = logging.getLogger("fieldloc")


class ServiceView:
    """Subscribes to every robot of the service at `connect` and logs into `recording` on its own thread (the Zenoh
    callbacks only queue); SERVICE_UNREACHABLE, naming the endpoint, when no service answers within `wait` s."""

    def __init__(self, connect: str | list[str], recording: Recording, prefix: str = "fieldloc", wait: float = 5.0,
                 zenoh_config_file: str | None = None):
        self.recording, self.prefix = recording, prefix
        where = ", ".join(np.atleast_1d(connect))
        end = time.monotonic() + wait
        while True:  # a client session fails to open while nothing listens there: try again until `wait` is up
            try:
                self.client = Client(connect, prefix=prefix, zenoh_config_file=zenoh_config_file)
                break
            except FieldlocError as e:
                if time.monotonic() >= end:
                    raise FieldlocError(Code.SERVICE_UNREACHABLE, f"{where}: nothing to connect to within {wait:g} s "
                                                                  f"({e.message})") from None
                time.sleep(0.5)
        try:
            info = self.client.wait_for_service(max(0.5, end - time.monotonic()))
        except FieldlocError as e:
            self.client.close()
            raise FieldlocError(Code.SERVICE_UNREACHABLE, f"{where}: {e.message}") from None
        self.info = info
        self.counts = {"poses": 0, "scans": 0, "statuses": 0, "sightings": 0}
        self._queue: queue.Queue = queue.Queue()
        self._poses: dict[str, PoseUpdate] = {}  # per robot: its latest pose (for sightings)
        # per robot, by stamp: the poses whose status has not come yet, and the states whose pose has not
        self._pending: dict[str, dict[int, PoseUpdate]] = {}
        self._states: dict[str, dict[int, str]] = {}
        self.client.on_pose(lambda p: self._queue.put(("pose", p)))
        self.client.on_status(lambda s: self._queue.put(("status", s)))
        session = self.client.session
        self._subscribers = [  # the debug scans (a robot's scan as matched) and the robots' landmark sightings
            session.declare_subscriber(f"{prefix}/*/debug/scan", lambda s: self._queue.put((Input.SCAN, _sample(s)))),
            session.declare_subscriber(f"{prefix}/*/landmarks",
                                       lambda s: self._queue.put((Input.LANDMARKS, _sample(s))))]
        self._draw_map()

    def _draw_map(self) -> None:
        cloud = self.client.map_cloud()
        if cloud is not None:
            self.recording.log_map(cloud)
        else:  # service.debug off: only the map's box
            self.recording.log_bounds(self.info["bounds"]["min"], self.info["bounds"]["max"])
            log.info("the service offers no map/cloud (service.debug off): the map is drawn as its bounding box")
        landmarks = self.client.map_landmarks()
        if landmarks is not None:
            self.recording.log_landmark_map(landmarks["ids"], np.array(landmarks["positions"]))

    def run(self, stop: threading.Event, seconds: float | None = None) -> None:
        """Draw what arrives until `stop` is set or `seconds` have passed, then what is still queued."""
        end = None if seconds is None else time.monotonic() + seconds
        while True:
            over = stop.is_set() or (end is not None and time.monotonic() >= end)
            try:
                kind, item = self._queue.get(timeout=0.1) if not over else self._queue.get_nowait()
            except queue.Empty:
                if over:
                    return
                continue
            try:
                self._draw(kind, item)
            except (FieldlocError, KeyError, TypeError, ValueError) as e:  # a malformed message: said, skipped
                log.warning("view: %s skipped (%s)", kind, e)

    def _draw(self, kind: str, item) -> None:
        if kind == "pose":  # pose and status come on different subscribers, in either order: drawn once both are in
            self._poses[item.robot] = item
            state = self._states.setdefault(item.robot, {}).pop(_key(item.stamp), None)
            if state is not None:
                self._draw_pose(item, state)
            else:
                _keep(self._pending.setdefault(item.robot, {}), _key(item.stamp), item)
        elif kind == "status":
            self.counts["statuses"] += 1
            status = Status.from_json(item)
            robot, stamp = status.robot, status.stamp
            if status.input == Input.SCAN and stamp is not None:
                pose = self._pending.setdefault(robot, {}).pop(_key(stamp), None)
                if pose is not None:
                    self._draw_pose(pose, status.state)
                else:
                    _keep(self._states.setdefault(robot, {}), _key(stamp), status.state)
            self.recording.log_status(robot, stamp if stamp is not None else 0.0, status)
        elif kind == Input.SCAN:
            key, payload = item
            scan = decode_scan(payload, key, max_points=1 << 31)
            self.recording.log_scan(key.split("/")[-3], scan.stamp, scan.points)
            self.counts["scans"] += 1
        elif kind == Input.LANDMARKS:
            key, payload = item
            robot = key.split("/")[-2]
            message = decode_json(payload, Code.LANDMARKS_INVALID, key)
            pose = self._poses.get(robot)
            if pose is not None:
                self.recording.log_sightings(robot, message["stamp"], pose.T_map_base, message["observations"])
                self.counts["sightings"] += 1

    def _draw_pose(self, pose: PoseUpdate, state: str) -> None:
        self.recording.log_pose(pose.robot, pose.stamp, pose.T_map_base, pose.covariance, state)
        self.counts["poses"] += 1

    def close(self) -> None:
        for s in self._subscribers:
            s.undeclare()
        self.client.close()


def _key(stamp: float) -> int:
    return round(stamp * 1e6)  # µs: a pose's (sec, nanosec) and its status's float stamp agree to far better


def _keep(waiting: dict, key: int, value, at_most: int = 32) -> None:
    """Keep `value` under `key` in `waiting`, the oldest dropped beyond `at_most` (its partner was lost)."""
    waiting[key] = value
    while len(waiting) > at_most:
        del waiting[next(iter(waiting))]


def _sample(sample: zenoh.Sample) -> tuple[str, bytes]:
    return str(sample.key_expr), sample.payload.to_bytes()
