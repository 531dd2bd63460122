"""The service's crash-safe state in service.state_dir: per robot an append-only trajectory log `<robot>.tum` (one
line per published pose, `stamp x y z qx qy qz qw STATE`: TUM's eight columns and the track's state, T_map_base
in metres) and a checkpoint `<robot>.checkpoint.json` of its last TRACKING pose (the published CDR and the wall
time it was published). A line is flushed to the operating system before its pose is published; the logs are
fsynced, and the checkpoints rewritten atomically, at most every service.state_sync seconds."""

import base64
import json
import logging
import os
import threading
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from fieldloc.matching.atomic import atomic_write_text
from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.states import State
from fieldloc.service.transport.codecs import decode_pose

log = logging.getLogger("fieldloc")


def read_trajectory(path: str | Path) -> list[tuple[float, np.ndarray, str]]:
    """The (stamp s, T_map_base (4, 4), state) of a trajectory log's lines. A torn last line (no line end: the
    process died while writing it) is dropped; any other malformed line is STATE_LOG_CORRUPT."""
    path = Path(path)
    text = path.read_text()
    lines = text.split("\n")
    if lines[-1]:
        log.warning("%s: torn last line dropped (%d bytes)", path, len(lines[-1]))
    poses = []
    for number, line in enumerate(lines[:-1], start=1):
        fields = line.split()
        try:
            if len(fields) != 9:
                raise ValueError(f"{len(fields)} fields, expected 9")
            stamp, x, y, z, qx, qy, qz, qw = map(float, fields[:8])
            T = np.eye(4)
            T[:3, :3] = Rotation.from_quat([qx, qy, qz, qw]).as_matrix()
            T[:3, 3] = x, y, z
        except ValueError as e:
            raise FieldlocError(Code.STATE_LOG_CORRUPT, f"{path}:{number}: {e}") from None
        poses.append((stamp, T, fields[8]))
    return poses


def trajectory_line(pose: bytes, state: str) -> str:
    """One log line of a published PoseWithCovarianceStamped CDR and the state it was published with."""
    p = decode_pose(pose, "journal")
    qx, qy, qz, qw = Rotation.from_matrix(p.T[:3, :3]).as_quat()
    x, y, z = p.T[:3, 3]
    return f"{p.sec}.{p.nanosec:09d} {x:.6f} {y:.6f} {z:.6f} {qx:.9f} {qy:.9f} {qz:.9f} {qw:.9f} {state}\n"


class _RobotLog:
    """One robot's open log file, its last sync and the TRACKING pose not yet checkpointed."""

    def __init__(self, path: Path):
        self.path = path
        self.file = None
        self.synced = time.monotonic()
        self.unsynced = False
        self.good: tuple[float, bytes] | None = None  # (wall time, pose CDR) to checkpoint at the next sync


class Journal:
    """The trajectory logs and checkpoints of every robot in `directory`; `sync_s` seconds between fsyncs and
    checkpoint writes. `record` is called by the one worker that handles a robot; robots may record in parallel."""

    def __init__(self, directory: str | Path, sync_s: float):
        self.directory, self.sync_s = Path(directory), sync_s
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise FieldlocError(Code.STATE_DIR_UNWRITABLE, f"{self.directory}: cannot create the state folder "
                                                        f"(config service.state_dir; {e.strerror})") from None
        self._logs: dict[str, _RobotLog] = {}
        self._lock = threading.Lock()
        self._checkpoints: dict[str, tuple[float, bytes]] = {}
        for path in sorted(self.directory.glob("*.checkpoint.json")):
            try:
                data = json.loads(path.read_text())
                self._checkpoints[data["robot"]] = (float(data["wall_time"]), base64.b64decode(data["pose"]))
            except (OSError, ValueError, KeyError, TypeError) as e:
                log.warning("%s: unreadable checkpoint ignored (%s)", path, e)

    def checkpoints(self) -> dict[str, tuple[float, bytes]]:
        """{robot: (wall time s, pose CDR)} of every robot's last checkpointed TRACKING pose."""
        with self._lock:
            return dict(self._checkpoints)

    def checkpoint(self, robot: str, max_age: float) -> bytes | None:
        """The robot's checkpointed pose CDR when it is at most `max_age` seconds old (wall clock), else None."""
        with self._lock:
            kept = self._checkpoints.get(robot)
        return kept[1] if kept is not None and time.time() - kept[0] <= max_age else None

    def record(self, robot: str, pose: bytes, state: str) -> None:
        """Append the pose about to be published to the robot's log and flush it to the operating system; sync
        when due. An OSError is STATE_LOG_FAILED (the next call tries again)."""
        with self._lock:
            entry = self._logs.get(robot)
            if entry is None:
                entry = self._logs[robot] = _RobotLog(self.directory / f"{robot}.tum")
        try:
            if entry.file is None:
                entry.file = open(entry.path, "a")
            entry.file.write(trajectory_line(pose, state))
            entry.file.flush()
        except OSError as e:
            self._drop(entry)
            raise FieldlocError(Code.STATE_LOG_FAILED, f"{entry.path}: {e.strerror or e}") from None
        entry.unsynced = True
        if state == State.TRACKING:
            entry.good = (time.time(), pose)
        if time.monotonic() - entry.synced >= self.sync_s:
            self._sync(robot, entry)

    def close_robot(self, robot: str) -> None:
        """Sync the robot's log and checkpoint and close the log (a stale robot; the checkpoint stays)."""
        with self._lock:
            entry = self._logs.pop(robot, None)
        if entry is not None:
            try:
                self._sync(robot, entry)
            except FieldlocError as e:
                log.error("%s", e)
            self._drop(entry)

    def close(self) -> None:
        with self._lock:
            robots = list(self._logs)
        for robot in robots:
            self.close_robot(robot)

    def _sync(self, robot: str, entry: _RobotLog) -> None:
        entry.synced = time.monotonic()
        try:
            if entry.unsynced and entry.file is not None:
                os.fsync(entry.file.fileno())
                entry.unsynced = False
            if entry.good is not None:
                wall, pose = entry.good
                atomic_write_text(self.directory / f"{robot}.checkpoint.json", json.dumps(
                    {"robot": robot, "wall_time": wall, "pose": base64.b64encode(pose).decode()}))
                with self._lock:
                    self._checkpoints[robot] = entry.good
                entry.good = None
        except OSError as e:
            raise FieldlocError(Code.STATE_LOG_FAILED,
                                f"{self.directory}/{robot}: sync failed ({e.strerror or e})") from None

    @staticmethod
    def _drop(entry: _RobotLog) -> None:
        if entry.file is not None:
            try:
                entry.file.close()
            except OSError:
                pass  # a disk that failed the write fails the close too; the write's error was reported
            entry.file = None
