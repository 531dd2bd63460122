"""One robot as the server serves it: its inbox (inbox.py), its state after its last input, and the handling of
one input in its lane with the answer published: status, pose (journaled first), debug scan, relocalise reply."""

import logging
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.states import State
from fieldloc.service.server.inbox import Chore, Inbox, Limits
from fieldloc.service.transport.codecs import encode_json, peek_stamp
from fieldloc.service.transport.contract import ErrorRecord, Input, Status
from fieldloc.service.transport.journal import Journal
from fieldloc.service.transport.track import Outcome
from fieldloc.service.transport.trackers import FORGET

log = logging.getLogger("fieldloc")
_LANE_FAILURES = (Code.TRACKER_DIED, Code.INTERNAL_ERROR)  # a scan that failed undecoded: its stamp is peeked


def _number(value) -> float | None:
    return float(value) if value is not None and np.isfinite(value) else None


@dataclass
class Context:
    """What a robot's handling uses of the server: its lock (counters), limits, lanes, publishers, journal and
    cluster instance id, and three calls back: a lane died, does this instance serve a robot, a robot was freed."""

    lock: threading.Lock
    limits: Limits
    lanes: Sequence  # of scheduler.Lane
    publishers: Callable  # robot id -> endpoints.Publishers
    journal: Journal | None
    instance: str | None
    lane_died: Callable[[int], None]
    serves: Callable[[str], bool]
    freed: Callable[["Robot"], None]


class Robot:
    """One robot: its inbox and counters, its publishers (declared by the first worker that takes it) and its
    track's state. Its track lives in lane `lane`; the scheduler's workers take its inputs one at a time."""

    def __init__(self, robot: str, context: Context, lane: int):
        self.robot, self.context, self.lane = robot, context, lane
        self.inbox = Inbox(robot, context.limits)
        self.landmarks_rejected: Counter = Counter()
        self.freeing = False  # a Chore.FREE (stale) is queued
        self.good_pose: bytes | None = None  # the last pose published as TRACKING (a dead tracker's resume)
        self.state_log: dict | None = None  # the trajectory log's error while it fails, else None
        self.last_status: dict | None = None
        self.latencies: deque = deque(maxlen=1000)  # (monotonic s, latency ms) of processed scans, for the log
        self.state: str = State.STARTING  # the track's state after the robot's last input
        self.reason = ""  # ... and why it is in that state
        self.transitions: list = []  # the changes of state the last input caused
        self.checked_counts = (0, 0)  # scans received and dropped at the scheduler's last balance check
        self.scheduled = False  # in its lane's ready queue or being worked on
        self._publishers = None  # declared by the first worker that takes this robot

    # ---- under the server's lock ----

    def offer(self, kind: str, payload, t_received: float) -> bool:
        return self.inbox.offer(kind, payload, t_received)

    def pending(self) -> bool:
        return self.inbox.pending()

    def take(self) -> tuple:
        return self.inbox.take()

    def streamed(self) -> tuple[int, int]:
        """(scans received, scans dropped) so far."""
        return self.inbox.counts["scans_received"], self.inbox.counts["scans_dropped"]

    def resume_from_good_pose(self, t: float) -> bool:
        """Queue a resume from its last published pose when it is TRACKING with one; False when not (or the inbox
        is full)."""
        if self.state != State.TRACKING or self.good_pose is None:
            return False
        return self.offer(Input.RESUME, self.good_pose, t)

    # ---- on a worker ----

    def work(self, kind: str, payload, t_received: float) -> None:
        """Handle one input taken from the inbox (declaring the publishers first, on the robot's first)."""
        if self._publishers is None:
            self._publishers = self.context.publishers(self.robot)
        self.handle(kind, payload, t_received)

    def close(self) -> None:
        if self._publishers is not None:
            self._publishers.close()
            self._publishers = None

    def handle(self, kind: str, payload, t_received: float) -> None:
        """Process one input in the robot's lane and publish its answer: a processed scan gets a status (and a
        pose, unless it is relocalising without a candidate), every failure one error status, so an accepted scan
        is always answered; a relocalise request (its Zenoh query) gets its reply and a status."""
        if kind == Chore.REJECTED:  # at a limit, in the callback: its answer only
            rejected_kind, error = payload
            return self._publish_status(rejected_kind, None, error)
        if kind == Chore.FREE:
            return self._free()
        wait_ms = (time.monotonic() - t_received) * 1e3  # in the slot, while this robot's previous input ran
        query = payload if kind == Input.RELOCALIZE else None
        data = b"" if query is not None else payload if isinstance(payload, bytes) else payload.to_bytes()
        outcome = self._run(kind, data)
        self.state = outcome.state
        self.landmarks_rejected.update(outcome.landmarks_rejected)
        self.reason, self.transitions = outcome.reason, outcome.transitions
        for t in outcome.transitions:
            log.info("robot %s: %s -> %s (%s)", self.robot, t["from"], t["to"], t["reason"])
        error = outcome.error
        if query is not None:
            self._reply(query, outcome, error)
        if error is not None:
            with self.context.lock:
                self.inbox.count_failure(kind)
            self._publish_status(kind, outcome.stamp, error)
        elif kind == Input.SCAN:
            self._answer_scan(outcome, t_received, wait_ms)
        elif kind in (Input.INITIALPOSE, Input.RESUME, Input.RELOCALIZE):
            self._publish_status(kind, outcome.stamp)

    def _run(self, kind: str, data: bytes) -> Outcome:
        """The lane's outcome of one input; a bug in it is INTERNAL_ERROR (the worker goes on). A dead tracker
        process moves its lane's robots before this robot's state changes (it was tracked there too)."""
        try:
            outcome = self.context.lanes[self.lane].handle(self.robot, kind, data)
        except Exception as e:  # a bug must not kill the robot's worker: report it, go on
            log.exception("%s/%s: internal error", self.robot, kind)
            outcome = Outcome(self.state, error=ErrorRecord(Code.INTERNAL_ERROR,
                                                            f"{self.robot}/{kind}: {type(e).__name__}: {e}"))
        code = None if outcome.error is None else outcome.error.code
        if kind == Input.SCAN and code in _LANE_FAILURES:
            outcome.stamp = outcome.stamp if outcome.stamp is not None else peek_stamp(data)  # failed undecoded
        if code == Code.TRACKER_DIED:
            self.context.lane_died(self.lane)
        return outcome

    def _reply(self, query, outcome: Outcome, error: ErrorRecord | None) -> None:
        if error is not None:
            query.reply_err(encode_json(error.to_json()))
        else:
            query.reply(self._publishers.relocalize_key, encode_json(outcome.reply))
        query.drop()  # the reply is final (the asker stops waiting)

    def _answer_scan(self, outcome: Outcome, t_received: float, wait_ms: float) -> None:
        latency_ms = (time.monotonic() - t_received) * 1e3
        if outcome.pose is not None:
            self._journal(outcome.pose, outcome.state)  # on disk (the OS's) before it is on the wire
            self._publishers.pose(outcome.pose, self.context.instance)
            if outcome.state == State.TRACKING:
                self.good_pose = outcome.pose
        if outcome.debug_scan is not None:
            self._publishers.debug(outcome.debug_scan)
        with self.context.lock:
            self.inbox.counts["scans_processed"] += 1
            self.inbox.counts["match_fallbacks"] += outcome.fallback
        self.latencies.append((time.monotonic(), latency_ms))
        self._publish_status(Input.SCAN, outcome.stamp, None, outcome.score, outcome.inlier_fraction, latency_ms,
                             outcome.step_ms, wait_ms)

    def _free(self) -> None:
        """A stale robot: its last status says STALE, then its track, log file, publishers and counters go (its
        checkpoint stays)."""
        silent = time.monotonic() - self.inbox.last_input
        log.info("robot %s: stale (no input for %.0f s, config service.stale_after): state freed", self.robot, silent)
        self.context.lanes[self.lane].handle(self.robot, FORGET, b"")
        if self.context.journal is not None:
            self.context.journal.close_robot(self.robot)
        self.state, self.reason, self.transitions = State.STALE, f"no input for {silent:.0f} s", []
        if self.context.serves(self.robot):  # not a robot another instance serves
            self._publish_status(Input.STALE, None)
        self.close()
        self.context.freed(self)

    def _journal(self, pose: bytes, state: str) -> None:
        """Log the pose; a failing disk is reported in the status (`state_log`) and on the log, never in the way."""
        journal = self.context.journal
        if journal is None:
            return
        try:
            journal.record(self.robot, pose, state)
        except FieldlocError as e:
            if self.state_log is None:
                log.error("robot %s: %s (localisation goes on)", self.robot, e)
            self.state_log = ErrorRecord.of(e).to_json()
            with self.context.lock:
                self.inbox.counts["state_log_failures"] += 1
            return
        if self.state_log is not None:
            log.info("robot %s: trajectory log writes again", self.robot)
        self.state_log = None

    def _publish_status(self, kind: str, stamp: float | None, error: ErrorRecord | None = None, score=None,
                        inlier_fraction=None, latency_ms=None, step_ms=None, wait_ms=None) -> None:
        """The status; all but the state and counters describe the input it answers (`input`, `stamp`)."""
        with self.context.lock:
            counts, rejected = dict(self.inbox.counts), dict(self.inbox.rejected)
        status = Status(self.robot, self.state, self.reason, self.transitions, input=kind, stamp=stamp,
                        score=_number(score), inlier_fraction=_number(inlier_fraction),
                        latency_ms=_number(latency_ms), step_ms=_number(step_ms), wait_ms=_number(wait_ms),
                        counts=counts, last_error=error, state_log=self.state_log, rejected=rejected,
                        instance=self.context.instance, landmarks_rejected=dict(self.landmarks_rejected)).to_json()
        self.last_status = status
        self._publishers.status(status)
