"""Where the robots' trackers live. `LocalTracks`: in the service's own process, so its worker threads share one GIL.
`TrackerProcess`: a spawned child process that holds the tracks of the robots assigned to it and answers one input
at a time over a pipe; the service's Zenoh callbacks then never wait for a tracker's GIL, and the trackers of
different processes run on different cores. Both answer `handle(robot, kind, payload)` with a track.Outcome.
`SharedField`: the field in one file that every tracker process maps read-only, so N processes hold one copy."""

import logging
import multiprocessing
import os
import signal
import tempfile
from multiprocessing.shared_memory import SharedMemory
from pathlib import Path

import numpy as np

from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.field import LikelihoodField
from fieldloc.matching.fieldcache import cache_dir
from fieldloc.matching.ground import GroundMap
from fieldloc.matching.states import State
from fieldloc.service.config import Config
from fieldloc.service.transport.contract import ErrorRecord
from fieldloc.service.transport.track import Outcome, Track, warm_up

log = logging.getLogger("fieldloc")
FORGET = "forget"  # what a lane is told beside a robot's inputs: drop the robot's track


class LocalTracks:
    """The tracks of this process, one per robot, made on the robot's first input; FORGET frees one."""

    def __init__(self, field: LikelihoodField, config: Config, ground: GroundMap | None = None):
        self.field, self.config, self.ground = field, config, ground
        self._tracks: dict[str, Track] = {}

    def handle(self, robot: str, kind: str, payload: bytes) -> Outcome:
        """Answer one input of a robot; FORGET drops its track (the robot is stale, or moved to another lane)."""
        if kind == FORGET:
            self._tracks.pop(robot, None)
            return Outcome(State.WAITING_FOR_POSE, "freed")
        track = self._tracks.get(robot)
        if track is None:
            track = self._tracks[robot] = Track(robot, self.field, self.config, self.ground)
        return track.handle(kind, payload)

    def warm_up(self, T: np.ndarray, scan: np.ndarray) -> float:
        return warm_up(self.field, self.config, T, scan, self.ground)

    def close(self) -> None:
        self._tracks.clear()


class SharedField:
    """The field written once, uncompressed, to a file of this process in cache_dir(), which the tracker processes
    map read-only (`LikelihoodField.load(mmap=True)`): the pages are the page cache's, one copy for all of them.
    `field` is this process's own mapping of it; `close` removes the file. The file's name holds the service's pid,
    so the files of services that were killed (their pid gone) are removed when the next one starts.
    CACHE_UNWRITABLE if it cannot be made."""

    PREFIX = "fieldloc-shared-"

    def __init__(self, field: LikelihoodField):
        try:
            cache_dir().mkdir(parents=True, exist_ok=True)
            self.remove_orphans()
            fd, name = tempfile.mkstemp(prefix=f"{self.PREFIX}{os.getpid()}-", suffix=".field.npz", dir=cache_dir())
        except OSError as e:
            raise FieldlocError(Code.CACHE_UNWRITABLE, f"{cache_dir()}: no file for the tracker processes' shared "
                                                    f"field ({e.strerror}); set FIELDLOC_CACHE to a writable folder")
        os.close(fd)
        self.path = Path(name)
        try:
            field.save(self.path)
            self.field = LikelihoodField.load(self.path, mmap=True)
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        self.path.unlink(missing_ok=True)

    @classmethod
    def remove_orphans(cls) -> list[Path]:
        """Remove the shared field files in cache_dir() whose service (the pid in the name) is gone; returns them."""
        removed = []
        for path in cache_dir().glob(f"{cls.PREFIX}*-*.field.npz"):
            pid = path.name[len(cls.PREFIX):].split("-")[0]
            if pid.isdigit() and not Path(f"/proc/{pid}").exists():
                path.unlink(missing_ok=True)
                log.info("removed %s (left by a service that was killed)", path)
                removed.append(path)
        return removed


def _child(conn, config: dict) -> None:
    """A tracker process: receive the shared field's file, the ground map and the warm-up scan, map the field (a
    FIELD_CACHE_INVALID error goes back instead of the warm-up seconds), then answer (robot, kind, shared memory
    block, payload size) until None."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the service stops its children itself, after its last inputs
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(processName)s %(message)s")
    field_file, ground, T, scan = conn.recv()
    try:
        field = LikelihoodField.load(field_file, mmap=True)
    except FieldlocError as e:
        conn.send((e.code, e.message))
        return
    tracks = LocalTracks(field, Config.model_validate(config), ground)
    conn.send(tracks.warm_up(T, scan) if scan is not None else 0.0)
    shm = None
    while True:
        try:
            message = conn.recv()
        except EOFError:  # the service is gone (killed): nothing left to answer
            message = None
        if message is None:
            break
        robot, kind, name, size = message
        if shm is None or shm.name != name:  # the service made a larger block
            if shm is not None:
                shm.close()
            shm = SharedMemory(name)
        conn.send(tracks.handle(robot, kind, bytes(shm.buf[:size])))
    if shm is not None:
        shm.close()


class TrackerProcess:
    """One child process mapping the field file `field_file` (`SharedField`), its pipe and a shared memory block
    that carries the payloads (a pipe and pickle cost about 1.8 ms per 1.4 MB scan in a single timing; the block
    is one copy each way). If the child dies, the
    input in hand is answered TRACKER_DIED and a fresh child starts, waited for by this lane's next input: its robots'
    tracks are gone, and the server moves them to the other lanes, resuming the TRACKING ones from their last poses
    (server.scheduler.Scheduler.resume_lane)."""

    _context = multiprocessing.get_context("spawn")  # numba's, open3d's and zenoh's threads do not survive fork

    def __init__(self, index: int, field_file: Path, config: Config,
                 warm: tuple[np.ndarray, np.ndarray] | None, ground: GroundMap | None = None):
        self.index, self.field_file, self.config, self.warm, self.ground = index, field_file, config, warm, ground
        self._shm: SharedMemory | None = None
        self._start()

    def _start(self) -> None:
        self._restarting = True  # until ready() has been waited for
        self._conn, child = self._context.Pipe()
        self._proc = self._context.Process(target=_child, args=(child, self.config.model_dump()),
                                           name=f"fieldloc-tracker-{self.index}", daemon=True)
        self._proc.start()
        child.close()
        T, scan = self.warm if self.warm is not None else (None, None)
        self._conn.send((self.field_file, self.ground, T, scan))

    def ready(self, timeout: float = 600.0) -> float:
        """Wait until the child has mapped the field and has warmed up; returns its warm-up seconds. A field file
        the child cannot map is FIELD_CACHE_INVALID."""
        self._restarting = False
        try:
            if self._conn.poll(timeout):
                answer = self._conn.recv()
                if isinstance(answer, tuple):
                    self._proc.join(5.0)
                    raise FieldlocError(answer[0], f"tracker process {self.index}: {answer[1]}")
                return answer
        except (EOFError, OSError):
            pass
        raise FieldlocError(Code.TRACKER_DIED, f"tracker process {self.index} (pid {self._proc.pid}) did not start "
                                            f"(exit code {self._proc.exitcode})")

    @property
    def pid(self) -> int:
        return self._proc.pid

    def _block(self, size: int) -> SharedMemory:
        """The shared memory block, replaced by one twice as large when `size` does not fit."""
        if self._shm is None or self._shm.size < size:
            if self._shm is not None:
                self._shm.close()
                self._shm.unlink()
            self._shm = SharedMemory(create=True, size=max(2 * size, 1 << 20))
        return self._shm

    def handle(self, robot: str, kind: str, payload: bytes) -> Outcome:
        if self._restarting:  # the child started after the last one died: wait until it is up
            try:
                self.ready()
            except FieldlocError as e:  # the next input tries again
                log.error("%s", e)
                self._conn.close()
                self._start()
                return Outcome(State.WAITING_FOR_POSE,
                               error=ErrorRecord(e.code, f"{robot}/{kind}: {e.message}"))
        shm = self._block(len(payload))
        shm.buf[:len(payload)] = payload
        try:
            self._conn.send((robot, str(kind), shm.name, len(payload)))  # a plain str: the child imports no enum
            return self._conn.recv()
        except (EOFError, OSError):
            self._proc.join(5.0)
            message = (f"{robot}/{kind}: tracker process {self.index} (pid {self._proc.pid}) died "
                       f"(exit code {self._proc.exitcode}); restarted")
            log.error(message)
            self._conn.close()
            self._start()  # not waited for here: the server moves this lane's robots to the others meanwhile
            return Outcome(State.WAITING_FOR_POSE, error=ErrorRecord(Code.TRACKER_DIED, message))

    def close(self) -> None:
        try:
            self._conn.send(None)
        except OSError:
            pass
        self._proc.join(10.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join()
        self._conn.close()
        if self._shm is not None:
            self._shm.close()
            self._shm.unlink()
