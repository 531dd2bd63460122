"""The wire contract, typed once for the server and its clients: the input kinds a status answers, the error
record and the status record with their JSON forms. The bytes on the wire are those of the plain dicts; imports
nothing heavy (no numpy, no zenoh)."""

from dataclasses import dataclass, field, fields
from enum import StrEnum

from fieldloc.matching.states import State


class Input(StrEnum):
    """What a status answers (`input`): a robot's message, or one of the service's own events."""

    SCAN = "scan"
    INITIALPOSE = "initialpose"
    LANDMARKS = "landmarks"
    RELOCALIZE = "relocalize"  # a query on <prefix>/<robot>/relocalize
    RESUME = "resume"  # a pose the service kept (checkpoint, another instance, a dead tracker's robots)
    STALE = "stale"  # the robot's state was freed after service.stale_after s without input


@dataclass
class ErrorRecord:
    """`last_error` of a status, and an error reply: a registered code (fieldloc.matching.errors) and a message
    that names the input."""

    code: str
    message: str

    def to_json(self) -> dict:
        return {"code": self.code, "message": self.message}

    @classmethod
    def of(cls, error) -> "ErrorRecord":
        """The record of a FieldlocError (its code and message)."""
        return cls(error.code, error.message)

    @classmethod
    def from_json(cls, d: dict | None) -> "ErrorRecord | None":
        return None if d is None else cls(str(d["code"]), str(d["message"]))


COUNTERS = ("scans_received", "scans_processed", "scans_dropped", "scans_rejected", "messages_rejected",
            "messages_dropped", "state_log_failures", "match_fallbacks")


@dataclass
class Status:
    """A robot's status on `<prefix>/<robot>/status` (docs/service.md): the state and counters, and what describes
    the input it answers (`input`, `stamp`, score, timings, `last_error`). Optional keys are left out of the JSON
    when empty, as the service has always sent them."""

    robot: str
    state: str  # a State
    reason: str = ""
    transitions: list = field(default_factory=list)
    input: str | None = None  # an Input
    stamp: float | None = None
    score: float | None = None
    inlier_fraction: float | None = None
    latency_ms: float | None = None
    step_ms: float | None = None
    wait_ms: float | None = None
    counts: dict = field(default_factory=dict)  # COUNTERS, flattened into the JSON
    last_error: ErrorRecord | None = None
    state_log: dict | None = None
    rejected: dict = field(default_factory=dict)  # rejections at the limits, by code; left out when empty
    instance: str | None = None  # the cluster instance that sent it; left out outside a cluster
    landmarks_rejected: dict = field(default_factory=dict)  # left out when empty

    _OPTIONAL = ("rejected", "instance", "landmarks_rejected")

    def to_json(self) -> dict:
        d = {"robot": self.robot, "state": str(self.state), "reason": self.reason, "transitions": self.transitions,
             "input": None if self.input is None else str(self.input), "stamp": self.stamp, "score": self.score,
             "inlier_fraction": self.inlier_fraction, "latency_ms": self.latency_ms, "step_ms": self.step_ms,
             "wait_ms": self.wait_ms, **self.counts,
             "last_error": None if self.last_error is None else self.last_error.to_json(),
             "state_log": self.state_log}
        for name in self._OPTIONAL:
            if getattr(self, name):
                d[name] = getattr(self, name)
        return d

    @classmethod
    def from_json(cls, d: dict) -> "Status":
        """The record of a status JSON object (keys it does not know are ignored)."""
        known = {f.name for f in fields(cls)} - {"counts", "last_error"}
        kw = {k: v for k, v in d.items() if k in known}
        return cls(**kw, counts={k: d[k] for k in COUNTERS if k in d}, last_error=ErrorRecord.from_json(
            d.get("last_error")))

    @property
    def tracking(self) -> bool:
        return self.state == State.TRACKING


@dataclass
class Refusal:
    """The status of a robot the service refuses (beyond service.max_robots): no track, so no counters."""

    robot: str
    reason: str
    messages_refused: int
    last_error: ErrorRecord
    state: str = State.REFUSED
    stamp: float | None = None

    def to_json(self) -> dict:
        return {"robot": self.robot, "state": self.state, "reason": self.reason, "stamp": self.stamp,
                "messages_refused": self.messages_refused, "last_error": self.last_error.to_json()}
