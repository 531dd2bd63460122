"""fieldloc commands as child processes (the benchmarks' services, routers and viewers, and the tests'): started as
`python -m fieldloc.service.cli ARGS` with unbuffered output into a log file, waited for until ready, stopped with
SIGTERM and killed if that does not end them."""

import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError

STOP_TIMEOUT_S = 30.0  # after SIGTERM, then SIGKILL


def command(*args) -> list[str]:
    """The argv of `fieldloc ARGS...` run by this interpreter (this environment's fieldloc, no console script)."""
    return [sys.executable, "-m", "fieldloc.service.cli", *map(str, args)]


def child_env() -> dict[str, str]:
    """A child's environment: this one's, its output unbuffered so that a log shows each line as it is written."""
    return {**os.environ, "PYTHONUNBUFFERED": "1"}


def stop_process(proc: subprocess.Popen, timeout: float = STOP_TIMEOUT_S) -> int:
    """SIGTERM a child (if it still runs), its exit status; killed if it has not exited `timeout` s later."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


class Child:
    """`fieldloc ARGS...` as a child process run in `cwd`, its stdout and stderr in a log file (`log.name`);
    start() again after a kill() runs the same command anew."""

    def __init__(self, args: list, cwd: Path | None = None, name: str = "fieldloc"):
        self.args, self.cwd, self.name = [str(a) for a in args], cwd, name
        self.start()

    def start(self) -> None:
        self.log = tempfile.NamedTemporaryFile("w+", prefix=f"{self.name}-", suffix=".log", delete=False)
        self.proc = subprocess.Popen(command(*self.args), stdout=self.log, stderr=subprocess.STDOUT, cwd=self.cwd,
                                     env=child_env())

    def output(self) -> str:
        """What it has written so far."""
        return Path(self.log.name).read_text()

    def wait_until(self, ready: Callable[[], bool], timeout: float, interval: float = 0.2) -> bool:
        """Poll ready() until it is true (True), the child exits or `timeout` s pass (False)."""
        end = time.monotonic() + timeout
        while not ready():
            if self.proc.poll() is not None or time.monotonic() > end:
                return False
            time.sleep(interval)
        return True

    def wait_for(self, text: str, timeout: float = 180.0) -> str:
        """The first line of its output that has `text`; SERVICE_UNREACHABLE if none comes within `timeout` s."""
        def line() -> str | None:
            return next((line for line in self.output().splitlines() if text in line), None)

        if not self.wait_until(lambda: line() is not None, timeout):
            raise FieldlocError(Code.SERVICE_UNREACHABLE, f"no {text!r} from {' '.join(self.args)}; its log: "
                                                       f"{self.log.name}")
        return line()

    def kill(self) -> None:
        """SIGKILL: no chance to finish or flush anything."""
        self.proc.kill()
        self.proc.wait()

    def stop(self) -> int:
        """SIGTERM, then SIGKILL if it has not exited in STOP_TIMEOUT_S; its exit status."""
        return stop_process(self.proc)
