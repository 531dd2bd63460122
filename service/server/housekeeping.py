"""The server's housekeeping thread: robots with no input for service.stale_after s are queued to be freed, and
every service.log_interval s the log gets one line per robot (rate, latency, state, counters)."""

import logging
import threading
import time
from typing import Callable, Mapping

import numpy as np

from fieldloc.service.server.inbox import Chore
from fieldloc.service.server.robot import Robot

log = logging.getLogger("fieldloc")


def housekeeping(stopped: threading.Event, lock: threading.Lock, robots: Mapping[str, Robot],
                 serves: Callable[[str], bool], schedule: Callable[[Robot], None], interval: float,
                 stale_after: float) -> None:
    """Run until `stopped`: stale robots (0: never) get a Chore.FREE queued and scheduled, under `lock`; the robots
    this instance serves get their log line."""
    tick = min(interval, stale_after / 4) if stale_after else interval
    logged = time.monotonic()
    while not stopped.wait(tick):
        now = time.monotonic()
        with lock:
            if stale_after:
                for robot in robots.values():
                    if not robot.freeing and not robot.scheduled and now - robot.inbox.last_input > stale_after:
                        robot.freeing = True
                        robot.inbox.push(Chore.FREE, b"", now)
                        schedule(robot)
            served = sorted((r, robot) for r, robot in robots.items() if serves(r))
        if now - logged < interval:
            continue
        logged = now
        for robot_id, robot in served:
            log_line(robot_id, robot, now, interval)


def log_line(robot_id: str, robot: Robot, now: float, interval: float) -> None:
    """The robot's line: poses per second, latency percentiles and state over the last `interval` s, counters."""
    recent = [ms for t, ms in list(robot.latencies) if t > now - interval]
    lat = (f"latency p50 {np.percentile(recent, 50):.0f} ms, p99 {np.percentile(recent, 99):.0f} ms"
           if recent else "no poses")
    c = dict(robot.inbox.counts)
    log.info("robot %s: %.1f Hz, %s, %s; received %d, processed %d, dropped %d, rejected %d", robot_id,
             len(recent) / interval, lat, robot.state,
             c["scans_received"], c["scans_processed"], c["scans_dropped"], c["scans_rejected"])
