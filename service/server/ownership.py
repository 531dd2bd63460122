"""Which robots are this cluster instance's: every robot any instance hears of (known), the ones the cluster's
rule (cluster.assign) gives this instance (owned), the newest pose and scan kept of each for taking it over, and
the hand-over when the assignment changes, including two instances that both claim a robot. Cluster membership
events reach it through `ClusterEvents` (cluster.py); the caller holds the server's lock where a method says so."""

import logging
import threading
import time
from collections import Counter
from typing import Protocol

from fieldloc.matching.errors import FieldlocError
from fieldloc.service.transport.cluster import assign, describe
from fieldloc.service.transport.codecs import check_robot_id, peek_stamp
from fieldloc.service.transport.contract import Input

log = logging.getLogger("fieldloc")


class Handover(Protocol):
    """What ownership asks of the server when robots come and go (under the server's lock)."""

    def release(self, robot_id: str) -> None:
        """The robot went to another instance: drop its waiting inputs."""

    def resume(self, robot_id: str, pose: bytes) -> bool:
        """Start the robot's track from a kept pose; False when the robot is refused."""

    def offer(self, robot_id: str, kind: str, payload, t_received: float) -> None:
        """Give a resumed robot an input (its kept scan)."""


class Ownership:
    """The known and owned robots of instance `cluster.id` among `cluster.members` (read live), with the kept poses
    (robot id -> (stamp, CDR): the last pose any instance published, or its initial pose when that came later) and
    scans (robot id -> (payload, receipt time)). Implements cluster.ClusterEvents."""

    def __init__(self, cluster, lock: threading.Lock, handover: Handover):
        self.cluster, self.lock, self.handover = cluster, lock, handover
        self.instance = cluster.id
        self.known: dict[str, float] = {}  # robot id -> monotonic s of its last input (any instance's robot)
        self.owned: set[str] = set()
        self.kept_poses: dict[str, tuple[float, bytes]] = {}
        self.kept_scans: dict[str, tuple[object, float]] = {}
        self._foreign: Counter = Counter()  # robot id -> poses another instance published while this one owned it
        self._yielded: set[str] = set()  # robots left to an older instance that also claimed them (see keep_pose)

    def seed(self, robots: list[str], poses: dict[str, tuple[float, bytes]], now: float) -> None:
        """Start with what the other instances know (Cluster.check): their robots and kept poses."""
        with self.lock:
            self.known.update({r: now for r in robots})
            self.kept_poses.update(poses)

    # ---- cluster.ClusterEvents: called by the Cluster ----

    def robots(self) -> list[str]:
        return sorted(self.known)

    def poses(self) -> dict[str, tuple[float, bytes]]:
        return dict(self.kept_poses)

    def owned_robots(self) -> list[str]:
        return sorted(self.owned)

    def membership_changed(self) -> None:
        """An instance joined or left: claims start over, and the rule is applied again."""
        with self.lock:
            self._yielded.clear()
            self.reassign()

    # ---- under the lock ----

    def serves(self, robot_id: str) -> bool:
        return robot_id in self.owned

    def answers_relocalize(self, robot_id: str) -> bool:
        """Whether this instance answers a relocalise request: for its own robots, and for an unknown one (with
        ROBOT_UNKNOWN) only as the oldest instance."""
        return robot_id in self.owned or (robot_id not in self.known and self.instance == min(self.cluster.members))

    def note_input(self, robot_id: str, topic: str, payload, t_received: float) -> bool:
        """Note an input of any robot (a new id changes the assignment) and keep its newest scan or initial pose;
        True when the robot is this instance's (or its id is invalid: refused by the server, as without a cluster).
        On a Zenoh thread: a dict lookup unless the robot is new."""
        if robot_id not in self.known:
            try:
                check_robot_id(robot_id)
            except FieldlocError:
                return True
            self.known[robot_id] = t_received
            self.reassign()
        self.known[robot_id] = t_received
        if topic == Input.SCAN:
            self.kept_scans[robot_id] = (payload, t_received)
        elif topic == Input.INITIALPOSE:  # a (re)start: where the robot's owner, whichever it becomes, begins
            data = payload.to_bytes()
            self.kept_poses[robot_id] = (peek_stamp(data) or 0.0, data)
        return robot_id in self.owned

    def reassign(self) -> None:
        """Apply the rule to the live instances and known robots: release the robots that went to another instance,
        resume the ones that came here from their last pose (and give them their newest scan if it is newer)."""
        owners = assign(self.known, self.cluster.members)
        owned = {r for r, i in owners.items() if i == self.instance} - self._yielded
        if owned == self.owned:
            return
        gained, lost = owned - self.owned, self.owned - owned
        self.owned = owned
        log.info("cluster %s: %d instances, %d robots; %s", self.cluster.name, len(self.cluster.members),
                 len(owners), describe(owners))
        for r in sorted(lost):
            self.handover.release(r)
            self._foreign[r] = 0
        for r in sorted(gained):
            kept = self.kept_poses.get(r)
            if kept is None:  # a new robot, or one no instance published a pose of: its own inputs start it
                continue
            stamp, pose = kept
            if not self.handover.resume(r, pose):
                continue
            scan = self.kept_scans.get(r)
            if scan is not None and (peek_stamp(scan[0].to_bytes()) or 0.0) > stamp:
                self.handover.offer(r, Input.SCAN, *scan)  # accepted by the instance before, not answered yet
            log.info("robot %s: now on this instance, resumed from its pose at %.3f s", r, stamp)

    # ---- takes the lock ----

    def keep_pose(self, robot_id: str, payload: bytes, sender: str | None) -> None:
        """Keep the newest pose of every robot (any instance's), for taking the robot over. A pose of a robot this
        instance owns, from another instance, more than once (one in flight at a hand-over is normal) is two
        owners: views of the membership differ; the younger instance leaves the robot to the older one until the
        membership changes again."""
        stamp = peek_stamp(payload)
        with self.lock:
            if stamp is not None:  # the newest to arrive: an initial pose after it starts the robot again
                self.kept_poses[robot_id] = (stamp, payload)
            if robot_id not in self.owned or sender in (None, self.instance):
                return
            self._foreign[robot_id] += 1
            if self._foreign[robot_id] < 2:
                return
            log.warning("ROBOT_TWO_OWNERS: robot %s: instance %s publishes its poses too (%d)", robot_id, sender,
                        self._foreign[robot_id])
            if sender < self.instance:
                self._yielded.add(robot_id)
                self.reassign()

    def expire(self, timeout: float) -> None:
        """Forget the robots with no input for `timeout` s (every instance sees the same inputs, so they forget
        them together), which rebalances the others."""
        with self.lock:
            old = [r for r, t in self.known.items() if t < time.monotonic() - timeout]
            for r in old:
                del self.known[r]
                self.kept_scans.pop(r, None)
            if old:
                log.info("cluster %s: no input from %s for %g s", self.cluster.name, ", ".join(old), timeout)
                self.reassign()
