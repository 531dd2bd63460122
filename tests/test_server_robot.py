"""One robot's handling with a fake lane and fake publishers (no Zenoh): the status JSON's keys in the order the
service has always sent them, a rejection at a limit answered with its error, a bug in a lane answered
INTERNAL_ERROR, and a stale robot freed (its track dropped, a last STALE status, its publishers closed)."""

import threading
import time

from fieldloc.matching.states import State
from fieldloc.service.server.inbox import Chore, Limits
from fieldloc.service.server.robot import Context, Robot
from fieldloc.service.transport.contract import COUNTERS, Input
from fieldloc.service.transport.track import Outcome
from fieldloc.service.transport.trackers import FORGET

KEYS = ["robot", "state", "reason", "transitions", "input", "stamp", "score", "inlier_fraction", "latency_ms",
        "step_ms", "wait_ms", *COUNTERS, "last_error", "state_log"]


class Lane:
    def __init__(self, answer):
        self.answer, self.calls = answer, []

    def handle(self, robot, kind, payload):
        self.calls.append((robot, kind))
        return self.answer(kind)


class Publishers:
    relocalize_key = "fieldloc/r/relocalize"

    def __init__(self, sent):
        self.sent, self.closed = sent, False

    def pose(self, payload, instance):
        self.sent.append(("pose", payload, instance))

    def status(self, status):
        self.sent.append(("status", status))

    def debug(self, payload):
        self.sent.append(("debug", payload))

    def close(self):
        self.closed = True


def robot(answer, instance=None, max_payload_bytes=100):
    sent, freed, publishers = [], [], []

    def declare(robot_id):
        publishers.append(Publishers(sent))
        return publishers[-1]

    lane = Lane(answer)
    context = Context(threading.Lock(), Limits(max_payload_bytes, 0.0, 4), [lane], declare, None, instance,
                      lambda k: None, lambda r: True, freed.append)
    return Robot("r", context, 0), lane, sent, freed, publishers


def statuses(sent):
    return [s[1] for s in sent if s[0] == "status"]


def test_a_processed_scan_is_answered_with_pose_and_status_in_the_wire_order():
    r, lane, sent, _, _ = robot(lambda kind: Outcome(State.TRACKING, "ok", 1.5, pose=b"pose", score=0.5,
                                                     inlier_fraction=0.9, step_ms=3.0,
                                                     landmarks_rejected={"gate": 1}), instance="i1")
    r.offer(Input.SCAN, b"scan", time.monotonic())
    r.work(*r.take())
    assert sent[0] == ("pose", b"pose", "i1") and r.good_pose == b"pose"
    (status,) = statuses(sent)
    assert list(status) == KEYS + ["instance", "landmarks_rejected"]
    assert status["state"] == "TRACKING" and status["input"] == "scan" and status["stamp"] == 1.5
    assert status["scans_received"] == status["scans_processed"] == 1 and status["landmarks_rejected"] == {"gate": 1}
    assert status["latency_ms"] >= 0 and status["last_error"] is None and r.last_status is status


def test_a_rejection_is_answered_with_its_error_and_counted():
    r, lane, sent, _, _ = robot(lambda kind: Outcome(State.TRACKING), max_payload_bytes=2)
    r.offer(Input.INITIALPOSE, b"too large", time.monotonic())
    r.work(*r.take())
    (status,) = statuses(sent)
    assert list(status) == KEYS + ["rejected"] and lane.calls == []
    assert status["input"] == "initialpose" and status["state"] == "starting" and status["stamp"] is None
    assert status["last_error"]["code"] == "PAYLOAD_TOO_LARGE" and status["rejected"] == {"PAYLOAD_TOO_LARGE": 1}
    assert status["messages_rejected"] == 1


def test_a_bug_in_the_lane_is_internal_error_with_the_scans_stamp():
    def bug(kind):
        raise ValueError("boom")

    r, lane, sent, _, _ = robot(bug)
    r.offer(Input.SCAN, b"\x00\x01\x00\x00" + (7).to_bytes(4, "little") + bytes(4), time.monotonic())
    r.work(*r.take())
    (status,) = statuses(sent)
    assert status["last_error"] == {"code": "INTERNAL_ERROR", "message": "r/scan: ValueError: boom"}
    assert status["stamp"] == 7.0 and status["scans_rejected"] == 1 and status["state"] == "starting"


def test_a_stale_robot_is_freed():
    r, lane, sent, freed, publishers = robot(lambda kind: Outcome(State.WAITING_FOR_POSE, "freed"))
    r.inbox.push(Chore.FREE, b"", time.monotonic())
    r.work(*r.take())
    assert lane.calls == [("r", FORGET)] and freed == [r] and publishers[0].closed
    (status,) = statuses(sent)
    assert status["state"] == "STALE" and status["input"] == "stale" and status["reason"].startswith("no input for")
