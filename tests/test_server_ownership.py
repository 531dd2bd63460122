"""Cluster ownership without Zenoh: a fake membership and a fake server (the Handover calls recorded). The rule's
assignment as instances join and leave, robots gained resumed from their kept poses (and given their newer kept
scan), inputs of new robots, two owners (the younger instance yields to the older one until the membership
changes), robots expired, and who answers a relocalise request."""

import logging
import threading
import time
from types import SimpleNamespace

import numpy as np

from fieldloc.service.server.ownership import Ownership
from fieldloc.service.transport.cluster import assign
from fieldloc.service.transport.codecs import encode_pose, encode_scan
from fieldloc.service.transport.contract import Input

ME, OLDER, YOUNGER = "0000000000005-me-1", "0000000000001-old-1", "0000000000009-young-1"


class Payload(bytes):
    """A Zenoh payload as the subscribers give it (ZBytes): measured and read with to_bytes()."""

    def to_bytes(self) -> bytes:
        return bytes(self)


class Server:
    """The Handover: records releases, resumes and offered inputs."""

    def __init__(self):
        self.calls: list[tuple] = []

    def release(self, robot_id: str) -> None:
        self.calls.append(("release", robot_id))

    def resume(self, robot_id: str, pose: bytes) -> bool:
        self.calls.append(("resume", robot_id, pose))
        return True

    def offer(self, robot_id: str, kind: str, payload, t_received: float) -> None:
        self.calls.append(("offer", robot_id, kind, payload))


def ownership(robots=(), members=(ME,)) -> tuple[Ownership, SimpleNamespace, Server]:
    cluster = SimpleNamespace(id=ME, name="t", members=set(members))
    server = Server()
    own = Ownership(cluster, threading.Lock(), server)
    own.seed(list(robots), {}, 0.0)
    own.membership_changed()
    return own, cluster, server


def pose(stamp: float) -> bytes:
    return encode_pose(np.eye(4), np.eye(6), stamp)


def test_alone_it_owns_every_robot_and_shares_them_as_instances_join():
    robots = [f"r{k}" for k in range(6)]
    own, cluster, server = ownership(robots)
    assert own.owned == set(robots) and own.owned_robots() == robots and own.robots() == robots
    cluster.members.add(YOUNGER)
    own.membership_changed()
    mine = {r for r, i in assign(robots, cluster.members).items() if i == ME}
    assert own.owned == mine and len(mine) == 3
    assert sorted(c[1] for c in server.calls) == sorted(set(robots) - mine)
    assert all(c[0] == "release" for c in server.calls)


def test_robots_gained_resume_from_their_kept_poses_and_newer_scans():
    own, cluster, server = ownership(["a", "b"], members=(ME, OLDER))
    lost = {"a", "b"} - own.owned
    assert lost  # the older instance holds one of the two
    (r,) = lost
    own.keep_pose(r, pose(4.0), OLDER)  # the other instance serves it
    scan = Payload(encode_scan(np.zeros((3, 3), np.float32), 5.0))
    with own.lock:
        assert not own.note_input(r, Input.SCAN, scan, 1.0)  # not this instance's: ignored, but kept
    cluster.members.discard(OLDER)  # it dies
    own.membership_changed()
    assert own.owned == {"a", "b"}
    assert server.calls == [("resume", r, pose(4.0)), ("offer", r, Input.SCAN, scan)]


def test_a_gained_robot_without_a_kept_pose_waits_for_its_own_inputs():
    own, cluster, server = ownership(["a", "b"], members=(ME, OLDER))
    (r,) = {"a", "b"} - own.owned
    old_scan = Payload(encode_scan(np.zeros((3, 3), np.float32), 1.0))
    with own.lock:
        own.note_input(r, Input.SCAN, old_scan, 1.0)
    cluster.members.discard(OLDER)
    own.membership_changed()
    assert r in own.owned and server.calls == []
    own.keep_pose(r, pose(4.0), None)  # a pose with a stamp later than the scan's: the scan is not offered
    cluster.members.add(OLDER)
    own.membership_changed()
    cluster.members.discard(OLDER)
    server.calls.clear()
    own.membership_changed()
    assert server.calls == [("resume", r, pose(4.0))]


def test_a_new_robot_changes_the_assignment_and_an_initial_pose_is_kept():
    own, cluster, server = ownership()
    initial = Payload(pose(2.5))
    with own.lock:
        assert own.note_input("n", Input.INITIALPOSE, initial, 3.0)
        assert own.note_input("bad id!", Input.SCAN, Payload(b""), 3.0)  # refused by the server, as without one
    assert own.owned == {"n"} and own.known == {"n": 3.0}
    assert own.poses() == {"n": (2.5, bytes(initial))}


def test_two_owners_the_younger_yields_to_the_older(caplog):
    own, cluster, server = ownership(["r"])
    own.keep_pose("r", pose(1.0), OLDER)  # one in flight at a hand-over: normal
    assert own.owned == {"r"}
    own.keep_pose("r", pose(1.1), OLDER)
    assert own.owned == set() and server.calls == [("release", "r")]
    assert any(m.startswith(f"ROBOT_TWO_OWNERS: robot r: instance {OLDER} publishes its poses too (2)")
               for m in caplog.messages)
    own.membership_changed()  # the views agree again: claims start over
    assert own.owned == {"r"}


def test_two_owners_the_older_keeps_its_robot(caplog):
    own, cluster, server = ownership(["r"])
    for k in range(3):
        own.keep_pose("r", pose(1.0 + k), YOUNGER)
    own.keep_pose("r", pose(9.0), ME)  # its own: not counted
    assert own.owned == {"r"} and server.calls == []
    assert sum("ROBOT_TWO_OWNERS" in m for m in caplog.messages) == 2  # warned, but it stays


def test_robots_without_input_expire_and_the_others_rebalance(caplog):
    caplog.set_level(logging.INFO, logger="fieldloc")
    own, cluster, server = ownership(["a", "b"], members=(ME, YOUNGER))
    now = time.monotonic()
    with own.lock:
        own.known.update(a=now - 100.0, b=now)
    own.expire(10.0)
    assert own.known == {"b": now} and own.owned == {"b"}
    assert "cluster t: no input from a for 10 s" in caplog.messages


def test_who_answers_a_relocalise_request():
    own, cluster, server = ownership(["a", "b"], members=(ME, OLDER))
    (mine,), (theirs,) = own.owned, {"a", "b"} - own.owned
    assert own.answers_relocalize(mine) and not own.answers_relocalize(theirs)
    assert not own.answers_relocalize("unknown")  # the oldest instance answers ROBOT_UNKNOWN
    cluster.members.discard(OLDER)
    assert own.answers_relocalize("unknown")
