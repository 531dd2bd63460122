"""The server's Zenoh declarations on one session under the service's prefix: the input subscribers, the pose
subscriber of a cluster, the queryables, each robot's publishers, and their QoS. Callbacks only hand data over:
the robot id from the key, the receipt time, the payload as Zenoh gave it."""

import time
from typing import Callable

import zenoh

from fieldloc.service.transport.codecs import encode_json, key
from fieldloc.service.transport.contract import Input

# answers are small and wanted now: express (no batching), above bulk data (scans go at DATA). Congestion control
# stays DROP: a worker must never block on one robot's congested link while other robots wait for it.
_DROP = zenoh.CongestionControl.DROP
POSE_QOS = dict(priority=zenoh.Priority.INTERACTIVE_HIGH, express=True, congestion_control=_DROP)
STATUS_QOS = dict(priority=zenoh.Priority.INTERACTIVE_LOW, express=True, congestion_control=_DROP)
DEBUG_QOS = dict(priority=zenoh.Priority.BACKGROUND, congestion_control=_DROP)  # for the view

TOPICS = (Input.SCAN, Input.INITIALPOSE, Input.LANDMARKS)  # what robots publish: <prefix>/<robot>/<topic>


def robot_of(key_expr) -> str:
    """The robot id of a key `<prefix>/<robot>/<topic>`."""
    return str(key_expr).split("/")[-2]


class Publishers:
    """One robot's publishers: its pose, its status and, with service.debug, its debug scan."""

    def __init__(self, session: zenoh.Session, prefix: str, robot: str, debug: bool):
        self.relocalize_key = key(prefix, robot, Input.RELOCALIZE)
        self._pose = session.declare_publisher(key(prefix, robot, "pose"), **POSE_QOS)
        self._status = session.declare_publisher(key(prefix, robot, "status"), **STATUS_QOS)
        self._debug = session.declare_publisher(key(prefix, robot, "debug/scan"), **DEBUG_QOS) if debug else None

    def pose(self, payload: bytes, instance: str | None) -> None:
        """A pose, with the instance that sends it as its attachment (None outside a cluster)."""
        self._pose.put(payload, attachment=instance)

    def status(self, status: dict) -> None:
        self._status.put(encode_json(status))

    def debug(self, payload: bytes) -> None:
        self._debug.put(payload)

    def close(self) -> None:
        self._pose.undeclare()
        self._status.undeclare()
        if self._debug is not None:
            self._debug.undeclare()


class Endpoints:
    """The declarations of one server, undeclared together by `close`."""

    def __init__(self, session: zenoh.Session, prefix: str, debug: bool):
        self.session, self.prefix, self.debug = session, prefix, debug
        self._declared: list = []

    def subscribe_inputs(self, on_input: Callable[[str, str, zenoh.ZBytes, float], None]) -> None:
        """`on_input(topic, robot id, payload, receipt time)` for every robot's scans, initial poses, landmarks."""
        for topic in TOPICS:
            handler = self._input(topic, on_input)
            self._declared.append(self.session.declare_subscriber(f"{self.prefix}/*/{topic}", handler))

    @staticmethod
    def _input(topic: str, on_input: Callable) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            t_received = time.monotonic()  # the size check (in the inbox) reads len(), never the bytes
            on_input(topic, robot_of(sample.key_expr), sample.payload, t_received)
        return on_sample

    def subscribe_poses(self, on_pose: Callable[[str, bytes, str | None], None]) -> None:
        """`on_pose(robot id, pose CDR, sending instance or None)` for every pose any instance publishes."""
        def on_sample(sample: zenoh.Sample) -> None:
            sender = sample.attachment.to_bytes().decode() if sample.attachment is not None else None
            on_pose(robot_of(sample.key_expr), sample.payload.to_bytes(), sender)
        self._declared.append(self.session.declare_subscriber(f"{self.prefix}/*/pose", on_sample))

    def queryables(self, handlers: dict[str, Callable[[zenoh.Query], None]]) -> None:
        """One queryable per `<prefix>/<key>` in `handlers` (e.g. "map/info", "*/state")."""
        for name, handler in handlers.items():
            self._declared.append(self.session.declare_queryable(f"{self.prefix}/{name}", handler))

    def fixed_replies(self, replies: dict[str, bytes]) -> None:
        """Queryables at `<prefix>/map/<name>` that always answer with the same bytes (the view's map replies)."""
        self.queryables({f"map/{name}": (lambda q, r=reply: q.reply(q.key_expr, r)) for name, reply in replies.items()})

    def publishers(self, robot: str) -> Publishers:
        return Publishers(self.session, self.prefix, robot, self.debug)

    def put_status(self, robot: str, status: dict) -> None:
        """A status of a robot that has no publishers (one the service refuses)."""
        self.session.put(key(self.prefix, robot, "status"), encode_json(status), **STATUS_QOS)

    def close(self) -> None:
        for d in self._declared:
            d.undeclare()
        self._declared = []
