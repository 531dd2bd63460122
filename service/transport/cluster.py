"""Many service instances under one cluster name: the rule that gives every robot exactly one instance (`assign`,
a pure function of the live instances and the known robot ids, so every instance computes the same answer) and
the membership (`Cluster`: a liveliness token per instance, the others' tokens watched, one map per cluster)."""

import hashlib
import logging
import os
import re
import socket
import time
from collections import Counter
from pathlib import Path
from typing import Iterable, Protocol

import zenoh

from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.service.transport.codecs import decode_json, encode_json
from fieldloc.service.transport.session import endpoints

log = logging.getLogger("fieldloc")
NAME = re.compile(r"[A-Za-z0-9_-]+")


def weight(robot: str, instance: str) -> int:
    """The rendezvous (highest-random-weight) weight of a robot on an instance: 64 bits of a hash of both ids."""
    return int.from_bytes(hashlib.blake2b(f"{robot}\0{instance}".encode(), digest_size=8).digest(), "big")


def assign(robots: Iterable[str], instances: Iterable[str]) -> dict[str, str]:
    """Robot id -> instance id: every robot exactly one instance, at most ceil(R/K) and at least floor(R/K) robots
    each. The instances join in the order of their ids (ids start with their start time, so the oldest first):
    the first holds every robot, and each next one takes, by its rendezvous weight, the robots over the new cap
    and then the robots it ranks highest from instances above floor(R/K). So a youngest instance joining moves
    only robots to itself (at most ceil(R/K)), and leaving moves only its own robots."""
    robots, order = sorted(set(robots)), sorted(set(instances))
    if not order:
        return {}
    owner = {r: order[0] for r in robots}
    load = Counter({order[0]: len(robots)})
    for k, joiner in enumerate(order[1:], start=2):
        cap, quota = -(-len(robots) // k), len(robots) // k
        ranked = sorted(robots, key=lambda r: weight(r, joiner), reverse=True)
        for r in ranked:  # the robots over the new cap must go: the joiner takes the ones it ranks highest
            if load[owner[r]] > cap:
                load[owner[r]] -= 1
                owner[r], load[joiner] = joiner, load[joiner] + 1
        for r in ranked:  # then its share, from instances that stay at floor(R/K) or above
            if load[joiner] >= quota:
                break
            if owner[r] != joiner and load[owner[r]] > quota:
                load[owner[r]] -= 1
                owner[r], load[joiner] = joiner, load[joiner] + 1
    return owner


class ClusterEvents(Protocol):
    """What a Cluster asks of its server: the robots it knows and serves and the poses it kept (for the info
    reply), and `membership_changed()` on every change of the live instances."""

    def robots(self) -> list[str]: ...

    def owned_robots(self) -> list[str]: ...

    def poses(self) -> dict[str, tuple[float, bytes]]: ...

    def membership_changed(self) -> None: ...


def instance_id() -> str:
    """This instance's id: start time (ms since the epoch, 13 digits, so ids sort by age), host and pid."""
    host = re.sub(r"[^A-Za-z0-9]", "", socket.gethostname())[:32] or "host"
    return f"{int(time.time() * 1e3):013d}-{host}-{os.getpid()}"


def map_digest(map_file: Path) -> str:
    """The first 16 hex digits of the map file's sha256: instances of one cluster must serve the same map."""
    return hashlib.sha256(Path(map_file).read_bytes()).hexdigest()[:16]


class Cluster:
    """This instance's membership of cluster `name`: a liveliness token and an info queryable at
    `<prefix>/cluster/<name>/<instance id>/<map digest>`, and a liveliness subscriber on the others' tokens.
    `members` is the live instances with this map (this one included); from `join(events)` on, `events` hears of
    every change and gives the info reply the robots this instance knows (so a joining instance starts with the
    same set). An instance with another map is left out; the younger of two such instances fails with
    CLUSTER_MAP_MISMATCH (`failed`, for serve to stop on)."""

    def __init__(self, session: zenoh.Session, zconfig: zenoh.Config, prefix: str, name: str, map_file: Path,
                 connect_timeout: float):
        if not NAME.fullmatch(name):
            raise FieldlocError(Code.CLUSTER_NAME_INVALID, f"--cluster {name!r}: expected [A-Za-z0-9_-]+")
        self.session, self.name, self.map_file = session, name, str(map_file)
        self.id, self.digest = instance_id(), map_digest(map_file)
        self.base = f"{prefix}/cluster/{name}"
        self.key = f"{self.base}/{self.id}/{self.digest}"
        self.members = {self.id}
        self.failed: FieldlocError | None = None
        self.events: ClusterEvents | None = None  # given by join
        self._declared: list = []
        self._wait_for_router(zconfig, connect_timeout)

    def _wait_for_router(self, zconfig: zenoh.Config, timeout: float) -> None:
        connect = endpoints(zconfig, "connect")
        if not connect:
            raise FieldlocError(Code.CLUSTER_UNREACHABLE, f"cluster {self.name}: no router to connect to; give "
                                                       "--connect tcp/<router>:7447")
        end = time.monotonic() + timeout
        while not list(self.session.info.routers_zid()):
            if time.monotonic() > end:
                raise FieldlocError(Code.CLUSTER_UNREACHABLE, f"cluster {self.name}: no Zenoh router reached at "
                                                           f"{', '.join(connect)} within {timeout:g} s")
            time.sleep(0.05)

    def info(self) -> dict:
        """The info reply: this instance's id and map, the live instances it sees, the robots it knows, the ones it
        serves, and the last pose of each robot (stamp, CDR as hex)."""
        return {"instance": self.id, "map": self.map_file, "map_digest": self.digest, "members": sorted(self.members),
                "robots": self.events.robots(), "owned": self.events.owned_robots(),
                "poses": {r: [stamp, pose.hex()] for r, (stamp, pose) in self.events.poses().items()}}

    def peers(self, timeout: float = 2.0) -> list[dict]:
        """The info of the other instances under this cluster name (any map)."""
        replies = self.session.get(f"{self.base}/*/*", timeout=timeout)
        return [decode_json(r.ok.payload.to_bytes(), Code.REPLY_INVALID, self.base) for r in replies
                if r.ok is not None and not str(r.ok.key_expr).startswith(f"{self.base}/{self.id}/")]

    def check(self) -> tuple[list[str], dict[str, tuple[float, bytes]]]:
        """Before serving: CLUSTER_MAP_MISMATCH if an instance of this cluster serves another map; else the robot ids
        the instances know and the newest pose of each they kept."""
        peers = self.peers()
        for p in peers:
            if p["map_digest"] != self.digest:
                raise self._mismatch(p)
        poses: dict[str, tuple[float, bytes]] = {}
        for p in peers:
            for r, (stamp, pose) in p["poses"].items():
                if r not in poses or stamp > poses[r][0]:
                    poses[r] = (stamp, bytes.fromhex(pose))
        return sorted({r for p in peers for r in p["robots"]}), poses

    def _mismatch(self, other: dict) -> FieldlocError:
        return FieldlocError(Code.CLUSTER_MAP_MISMATCH, f"cluster {self.name}: instance {other['instance']} serves "
                                                     f"{other['map']} (sha256 {other['map_digest']}), this one "
                                                     f"{self.map_file} (sha256 {self.digest})")

    def join(self, events: ClusterEvents) -> None:
        """Declare the token and the info queryable, watch the other tokens, and take the live ones now (a query of
        the tokens, so the first assignment already counts them; the subscriber's history brings them too); tell
        `events` of every change from now on."""
        self.events = events
        self._declared = [self.session.declare_queryable(self.key, self._reply_info),
                          self.session.liveliness().declare_token(self.key)]
        self._declared.append(self.session.liveliness().declare_subscriber(f"{self.base}/*/*", self._on_token,
                                                                           history=True))
        for reply in self.session.liveliness().get(f"{self.base}/*/*", timeout=2.0):
            if reply.ok is not None and str(reply.ok.key_expr).endswith(f"/{self.digest}"):
                self.members.add(str(reply.ok.key_expr).split("/")[-2])

    def leave(self) -> None:
        for d in reversed(self._declared):
            d.undeclare()
        self._declared = []

    def _reply_info(self, query: zenoh.Query) -> None:
        query.reply(self.key, encode_json(self.info()))

    def _on_token(self, sample: zenoh.Sample) -> None:
        *_, instance, digest = str(sample.key_expr).split("/")
        if instance == self.id:
            return
        if digest != self.digest:
            if sample.kind == zenoh.SampleKind.PUT:
                self._other_map(instance, digest)
            return
        if sample.kind == zenoh.SampleKind.PUT:
            self.members.add(instance)
            log.info("cluster %s: instance %s joined (%d live)", self.name, instance, len(self.members))
        else:
            self.members.discard(instance)
            log.info("cluster %s: instance %s left (%d live)", self.name, instance, len(self.members))
        self.events.membership_changed()

    def _other_map(self, instance: str, digest: str) -> None:
        """An instance with another map (two started at once, past each other's check): left out; the younger of
        the two fails. No query here, in a Zenoh callback: the token names the other map by its digest."""
        if instance > self.id:
            log.warning("cluster %s: instance %s serves another map (sha256 %s); it is left out", self.name,
                        instance, digest)
            return
        self.failed = self._mismatch({"instance": instance, "map": "a map", "map_digest": digest})
        log.error("%s", self.failed)
        self.events.membership_changed()


def describe(owners: dict[str, str]) -> str:
    """'instance: r1, r2; ...' for the log."""
    by = {}
    for r, i in sorted(owners.items()):
        by.setdefault(i, []).append(r)
    return "; ".join(f"{i}: {', '.join(rs)}" for i, rs in sorted(by.items())) or "no robots"

