"""One robot's inbox: admission at the limits (payload size, scan rate), a latest-only slot for scans, a bounded
queue for its other inputs, a bounded queue of the rejections still to answer, and its counters. Plain Python:
payloads are only measured (len) and passed through; the caller holds the server's lock."""

import time
from collections import Counter, deque
from dataclasses import dataclass
from enum import StrEnum

from fieldloc.matching.codes import Code
from fieldloc.service.transport.contract import COUNTERS, ErrorRecord, Input


class Chore(StrEnum):
    """The inbox's own items beside a robot's inputs."""

    REJECTED = "rejected"  # a rejection at a limit: its error status is the answer
    FREE = "free"  # the robot is stale: free its state


SPOKEN = (Input.SCAN, Input.INITIALPOSE, Input.LANDMARKS, Input.RELOCALIZE)  # inputs that keep a robot from stale


@dataclass(frozen=True)
class Limits:
    """What the inbox admits: messages up to `max_payload_bytes`, at most `max_scan_rate` scans within 1 s (0: no
    limit), `size` queued messages and as many rejections to answer (config service.max_payload_bytes,
    max_scan_rate, inbox)."""

    max_payload_bytes: int
    max_scan_rate: float
    size: int

    @classmethod
    def of(cls, service) -> "Limits":
        """The limits of the config's service section."""
        return cls(service.max_payload_bytes, service.max_scan_rate, service.inbox)


class Inbox:
    """A robot's waiting inputs and counters. `take` gives rejections to answer first, then queued messages, then
    the scan in the slot; a newer scan replaces the one in the slot (counted as dropped)."""

    def __init__(self, robot: str, limits: Limits):
        self.robot, self.limits = robot, limits
        self.counts = Counter(dict.fromkeys(COUNTERS, 0))
        self.rejected: Counter = Counter()  # rejections at the limits, by code
        self.last_input = time.monotonic()  # when the robot's last message arrived (for service.stale_after)
        self._accepted: deque = deque()  # receipt times of the scans accepted within the last second
        self._scan = None  # (payload, receipt time): the newest scan not yet taken
        self._items: deque = deque()  # (kind, payload, receipt time)
        self._rejections: deque = deque(maxlen=limits.size)  # (kind, ErrorRecord) to answer

    def offer(self, kind: str, payload, t_received: float) -> bool:
        """Put a scan into the slot or a message into the queue; over max_payload_bytes, or a scan beyond
        max_scan_rate, it is rejected instead. False when it was not kept (rejected, or the queue full: dropped,
        counted). A relocalise request (a query, answered where it runs) is not measured."""
        limits = self.limits
        if kind in SPOKEN:
            self.last_input = t_received
        if kind == Input.SCAN:
            self.counts["scans_received"] += 1
        if kind != Input.RELOCALIZE and len(payload) > limits.max_payload_bytes:
            return self.reject(kind, Code.PAYLOAD_TOO_LARGE,
                               f"{self.robot}/{kind}: {len(payload)} bytes, limit {limits.max_payload_bytes} "
                               "(config service.max_payload_bytes)")
        if kind == Input.SCAN:
            while self._accepted and self._accepted[0] <= t_received - 1.0:
                self._accepted.popleft()
            if limits.max_scan_rate and len(self._accepted) >= limits.max_scan_rate:
                return self.reject(kind, Code.RATE_LIMITED, f"{self.robot}/scan: more than {limits.max_scan_rate:g} "
                                                         "scans within 1 s (config service.max_scan_rate)")
            self._accepted.append(t_received)
            if self._scan is not None:
                self.counts["scans_dropped"] += 1
            self._scan = (payload, t_received)
        elif len(self._items) >= limits.size:
            self.counts["messages_dropped"] += 1
            return False
        else:
            self._items.append((kind, payload, t_received))
        return True

    def reject(self, kind: str, code: str, message: str) -> bool:
        """Count a rejection at a limit and queue its error (the payload is not kept); with `size` rejections
        unanswered the oldest goes unanswered (it stays counted). Always False (not kept)."""
        self.count_failure(kind)
        self.rejected[code] += 1
        self._rejections.append((kind, ErrorRecord(code, message)))
        return False

    def count_failure(self, kind: str) -> None:
        """One more input of `kind` rejected: at a limit, or answered with an error."""
        self.counts["scans_rejected" if kind == Input.SCAN else "messages_rejected"] += 1

    def push(self, kind: str, payload, t: float, first: bool = False) -> None:
        """Queue an item past the limits: a chore, or a pose the service kept (`first`: before all else queued)."""
        if first:
            self._items.appendleft((kind, payload, t))
        else:
            self._items.append((kind, payload, t))

    def release(self) -> None:
        """The robot moved to another instance: its waiting inputs are that instance's now, but for relocalise
        requests (a query is answered where it was asked)."""
        self._scan = None
        self._items = deque(item for item in self._items if item[0] == Input.RELOCALIZE)

    def pending(self) -> bool:
        return self._scan is not None or bool(self._items) or bool(self._rejections)

    def take(self) -> tuple[str, object, float]:
        """The next (kind, payload, receipt time): a rejection to answer first (kind Chore.REJECTED, payload
        (its kind, ErrorRecord)), then the queue, then the scan in the slot."""
        if self._rejections:
            return Chore.REJECTED, self._rejections.popleft(), time.monotonic()
        if self._items:
            return self._items.popleft()
        (payload, t_received), self._scan = self._scan, None
        return Input.SCAN, payload, t_received

    def reset_counts(self) -> None:
        """Counters to zero (a stale robot's state was freed)."""
        self.counts = Counter({k: 0 for k in self.counts})
        self.rejected.clear()
