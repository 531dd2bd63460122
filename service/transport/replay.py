"""Robots replaying recorded scans to the service at a fixed rate, and the record of what came back, matched to
each sent scan by robot and stamp (the demo, `fieldloc replay` and `fieldloc bench-service` all drive this)."""

import threading
import time
from collections import Counter
from dataclasses import dataclass
from typing import Callable, Iterable

import numpy as np

from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.se3 import pose_error
from fieldloc.service.transport.client import Client, PoseUpdate
from fieldloc.service.transport.codecs import stamp_to_time, time_to_stamp
from fieldloc.service.transport.contract import ErrorRecord, Input

COUNTERS = ("scans_received", "scans_processed", "scans_dropped", "scans_rejected")


@dataclass
class Answer:
    """One sent scan and what the service answered: its pose and/or its status (None while missing)."""

    robot: str
    index: int
    stamp: float
    sent: float  # monotonic s, when handed to Zenoh
    T_gt: np.ndarray | None = None
    pose: PoseUpdate | None = None
    status: dict | None = None
    reported: bool = False

    @property
    def latency_ms(self) -> float | None:
        return None if self.pose is None else (self.pose.received - self.sent) * 1e3

    @property
    def error(self) -> dict | None:
        return None if self.status is None else self.status["last_error"]


class Recorder:
    """Collects the poses and status a client receives and matches them to the scans it sent."""

    def __init__(self, client: Client, on_answer: Callable[[Answer], None] | None = None):
        self.answers: dict[tuple[str, float], Answer] = {}
        self.statuses: dict[str, dict] = {}
        self._on_answer = on_answer
        self._cond = threading.Condition()
        client.on_pose(self._pose)
        client.on_status(self._status)

    def expect(self, robot: str, index: int, stamp: float, T_gt: np.ndarray | None = None) -> Answer:
        """Register a scan about to be sent (before it is, so no answer can come first); set its `sent` time."""
        stamp = time_to_stamp(*stamp_to_time(stamp))  # what the wire carries
        with self._cond:
            answer = self.answers[(robot, stamp)] = Answer(robot, index, stamp, float("nan"), T_gt)
        return answer

    def _pose(self, update: PoseUpdate) -> None:
        with self._cond:
            answer = self.answers.get((update.robot, update.stamp))
            if answer is not None:
                answer.pose = update
        self._completed(answer)

    def _status(self, status: dict) -> None:
        with self._cond:
            self.statuses[status["robot"]] = status
            answer = None
            if status.get("input") == Input.SCAN and status["stamp"] is not None:
                answer = self.answers.get((status["robot"], status["stamp"]))
                if answer is not None:
                    answer.status = status
            self._cond.notify_all()
        self._completed(answer)

    def _completed(self, answer: Answer | None) -> None:
        # pose and status come on different subscribers' threads, in either order: report once both are in
        if answer is None or self._on_answer is None or answer.status is None:
            return
        if answer.pose is None and answer.error is None:
            return
        with self._cond:
            if answer.reported:
                return
            answer.reported = True
        self._on_answer(answer)

    def start(self, client: Client, robot: str, T_map_base: np.ndarray, timeout: float = 10.0) -> dict:
        """Send the robot's initial pose and return the service's status of it (its counters are the baseline of
        summarize); SERVICE_TIMEOUT when none comes."""
        end = time.monotonic() + timeout
        with self._cond:
            self.statuses.pop(robot, None)
        client.set_initial_pose(T_map_base, robot=robot)
        with self._cond:
            while time.monotonic() < end:
                status = self.statuses.get(robot)
                if status is not None and status.get("input") == Input.INITIALPOSE:
                    error = ErrorRecord.from_json(status["last_error"])
                    if error is not None:
                        raise FieldlocError(error.code, error.message)
                    return status
                self._cond.wait(end - time.monotonic())
        raise FieldlocError(Code.SERVICE_TIMEOUT, f"robot {robot}: no status for its initial pose within {timeout:.0f} s")

    def settle(self, baselines: dict[str, dict], idle: float = 3.0) -> None:
        """Wait until the service has accounted for every scan sent to the robots of `baselines` (robot -> the
        status from start()), processed, rejected or dropped, or until no status came for `idle` s."""
        def done() -> bool:
            for robot, before in baselines.items():
                now = self.statuses.get(robot, before)
                sent = sum(a.robot == robot for a in self.answers.values())
                handled = sum(now[c] - before[c] for c in COUNTERS[1:])
                if now["scans_received"] - before["scans_received"] < sent or handled < sent:
                    return False
            return True

        with self._cond:
            while not done():
                if not self._cond.wait(idle):
                    return
        time.sleep(0.1)  # a pose goes out before its status; let the last ones land

def replay(client: Client, robot: str, scans: Iterable[tuple[int, np.ndarray, float, np.ndarray | None]],
           rate: float, recorder: Recorder) -> int:
    """Publish (index, points (N, 3), stamp s, T_gt or None) as `robot` every 1/rate s (a late scan goes at once,
    the schedule is kept); returns the number sent."""
    period, due, sent = 1.0 / rate, time.monotonic(), 0
    for index, points, stamp, T_gt in scans:
        delay = due - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        answer = recorder.expect(robot, index, stamp, T_gt)
        answer.sent = client.publish_scan(points, stamp, robot=robot)
        due += period
        sent += 1
    return sent


def replay_robots(clients: list[Client], names: list[str], streams: list[list], rate: float,
                  recorders: list[Recorder], T0: np.ndarray, stagger: bool = False) -> dict[str, tuple]:
    """Start each robot at T0, replay its stream at `rate` Hz in its own thread (phases staggered over one period
    when `stagger`) and wait until the service accounted for every scan; robot -> (answers, status before, after)."""
    baselines = {n: r.start(c, n, T0) for n, c, r in zip(names, clients, recorders)}

    def run(k: int) -> None:
        if stagger:
            time.sleep(k / (rate * len(names)))
        replay(clients[k], names[k], streams[k], rate, recorders[k])

    threads = [threading.Thread(target=run, args=(k,)) for k in range(len(names))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    out = {}
    for n, r in zip(names, recorders):
        r.settle({n: baselines[n]})
        out[n] = (list(r.answers.values()), baselines[n], r.statuses[n])
    return out


def summarize(answers: list[Answer], before: dict, after: dict, unscored: set[int] = frozenset()) -> dict:
    """Counts (the service's counters as the change from status `before` to `after`), latency, overhead
    (latency - step_ms) and, where ground truth came along, the pose errors of the scored scans."""
    delta = {c: after[c] - before[c] for c in COUNTERS}
    poses = [a for a in answers if a.pose is not None]
    answered = [a for a in answers if a.pose is not None or a.status is not None]
    errors = Counter(a.error["code"] for a in answers if a.error is not None)
    latency = [a.latency_ms for a in poses]
    timed = [a for a in poses if a.status is not None and a.status.get("step_ms") is not None]
    overhead = [a.latency_ms - a.status["step_ms"] for a in timed]
    # the same without the time the scan waited in the slot for the robot's previous scan: decode, publish, wire
    unqueued = [a.latency_ms - a.status["step_ms"] - a.status["wait_ms"] for a in timed]
    pct = lambda v, q: float(np.percentile(v, q)) if v else None  # noqa: E731
    out = {"scans_sent": len(answers), "received": delta["scans_received"], "answered": len(answered),
           "poses": len(poses), "rejected": sum(errors.values()), "errors": dict(errors),
           "dropped": delta["scans_dropped"],
           "unanswered": delta["scans_received"] - delta["scans_dropped"] - len(answered),
           "lost_in_transport": len(answers) - delta["scans_received"],
           "latency_p50_ms": pct(latency, 50), "latency_p99_ms": pct(latency, 99),
           "overhead_median_ms": pct(overhead, 50), "overhead_unqueued_median_ms": pct(unqueued, 50),
           "step_median_ms": pct([a.status["step_ms"] for a in poses if a.status and a.status.get("step_ms")], 50)}
    scored = [pose_error(a.T_gt, a.pose.T_map_base) for a in poses if a.T_gt is not None and a.index not in unscored]
    if scored:
        e = np.array(scored)
        out |= {"ate_rmse_m": float(np.sqrt(np.mean(e[:, 0] ** 2))), "max_err_m": float(e[:, 0].max()),
                "mean_rot_deg": float(e[:, 1].mean()), "scored": len(e)}
    return out


def format_summary(robot: str, result: dict) -> str:
    """One line of a replay's summary (summarize()): sent, answered, rejected, dropped, latency and, with ground
    truth, the accuracy."""
    fmt = lambda v, f: "-" if v is None else format(v, f)  # noqa: E731
    return (f"{robot}: {result['scans_sent']} sent, {result['poses']} poses, {result['rejected']} rejected "
            f"{result['errors'] or ''}, {result['dropped']} dropped, {result['unanswered']} unanswered; latency "
            f"p50 {fmt(result['latency_p50_ms'], '.1f')} ms, p99 {fmt(result['latency_p99_ms'], '.1f')} ms"
            + (f"; ATE RMSE {result['ate_rmse_m']:.3f} m, max {result['max_err_m']:.3f} m over "
               f"{result['scored']} scored scans" if "ate_rmse_m" in result else ""))
