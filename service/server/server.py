"""The localisation service: one Zenoh session (endpoints.py), one shared likelihood field, per robot an inbox
(inbox.py) and a track in one of the scheduler's lanes (scheduler.py: this process or tracker processes), in a
cluster the robots the rule gives this instance (ownership.py). Zenoh callbacks only hand payloads over (or reject
them at the limits: size, rate, robot count); decoding and tracking run in the lanes. With service.state_dir each
published pose is logged and the last TRACKING pose checkpointed first (journal.py)."""

import logging
import threading
import time

import numpy as np
import zenoh

from fieldloc.matching.codes import Code
from fieldloc.matching.field import LikelihoodField
from fieldloc.matching.ground import relocalisation_ground
from fieldloc.service.config import Config
from fieldloc.service.server.endpoints import Endpoints, robot_of
from fieldloc.service.server.housekeeping import housekeeping
from fieldloc.service.server.inbox import Limits
from fieldloc.service.server.mapdata import debug_replies
from fieldloc.service.server.ownership import Ownership
from fieldloc.service.server.robot import Context, Robot
from fieldloc.service.server.roster import Roster
from fieldloc.service.server.scheduler import Scheduler, open_lanes
from fieldloc.service.transport.cluster import Cluster
from fieldloc.service.transport.codecs import encode_json, key
from fieldloc.service.transport.contract import ErrorRecord, Input
from fieldloc.service.transport.journal import Journal
from fieldloc.service.transport.track import warm_up_scan

log = logging.getLogger("fieldloc")


class Server:
    """Serves any number of robots over one Zenoh session against one likelihood field; use as a context manager.
    A new robot joins the lane with the fewest robots; the scheduler's workers take the lanes' ready robots in turn
    and move robots between tracker processes by their drop rates. `warm_up_points` (the map's points) warms every
    lane up before the first input; with service.debug they are also the map/cloud reply. With `cluster`, only the
    robots the cluster's rule gives this instance are served."""

    def __init__(self, session: zenoh.Session, field: LikelihoodField, config: Config, info: dict,
                 warm_up_points: np.ndarray | None = None, cluster: Cluster | None = None):
        service = config.service
        self.config, self.info, self.cluster, self.prefix = config, info, cluster, service.prefix
        self.journal = Journal(service.state_dir, service.state_sync) if service.state_dir else None
        if self.journal is not None:
            log.info("trajectory logs and checkpoints in %s (config service.state_dir)", service.state_dir)
        self.instance = cluster.id if cluster is not None else None
        warm = warm_up_scan(warm_up_points, config) if warm_up_points is not None else None
        ground = relocalisation_ground(warm_up_points, config.ground) if warm_up_points is not None else None
        lanes, workers, self.shared = open_lanes(field, config, warm, ground)
        self.lock = threading.Lock()  # guards the robots, their inboxes and counters, the ready queues, ownership
        self.robots: dict[str, Robot] = {}
        self.scheduler = Scheduler(lanes, workers, self.lock, self.robots, service.rebalance_interval,
                                   service.rebalance_gap)
        self.endpoints = Endpoints(session, self.prefix, service.debug)
        context = Context(self.lock, Limits.of(service), self.scheduler.lanes, self.endpoints.publishers,
                          self.journal, self.instance, self.scheduler.resume_lane, self._serves,
                          lambda robot: self.roster.forget(robot))
        self.roster = Roster(context, self.scheduler, self.robots, self.endpoints.put_status, service.max_robots,
                             service.resume_max_age)
        self.ownership = Ownership(cluster, self.lock, self.roster) if cluster is not None else None
        self._threads = [threading.Thread(target=housekeeping, name="fieldloc-log", daemon=True, args=(
            self.scheduler.stopped, self.lock, self.robots, self._serves, self.scheduler.schedule,
            service.log_interval, service.stale_after))]
        if cluster is not None:
            self._threads.append(threading.Thread(target=self._expire_loop, name="fieldloc-cluster", daemon=True))
        self.scheduler.start()
        for t in self._threads:
            t.start()
        self.endpoints.subscribe_inputs(self._on_input)
        if cluster is not None:
            self._join(cluster)
        self.endpoints.queryables({"map/info": self._reply_map_info, "*/state": self._reply_state,
                                   "robots": self._reply_robots, f"*/{Input.RELOCALIZE}": self._relocalize})
        if service.debug:  # the view's keys (docs/service.md); off by default
            self.endpoints.fixed_replies(debug_replies(warm_up_points, config))
            log.info("debug keys on (service.debug): %s/map/{cloud,landmarks}, %s/<robot>/debug/scan at %g Hz",
                     self.prefix, self.prefix, service.debug_rate)
        self._resume_checkpoints()

    @property
    def lanes(self) -> list:
        return self.scheduler.lanes

    @property
    def owned(self) -> set[str]:
        """The robots this cluster instance serves (empty outside a cluster)."""
        return self.ownership.owned if self.ownership is not None else set()

    def __enter__(self) -> "Server":
        return self

    def __exit__(self, *_) -> None:
        self.close()

    def close(self) -> None:
        """Stop taking input (and leave the cluster), let the workers finish the inputs they hold, stop the log and
        the lanes."""
        if self.cluster is not None:
            self.cluster.leave()
        self.endpoints.close()
        self.scheduler.stop()
        for t in self._threads:
            t.join()
        for robot in self.robots.values():
            robot.close()
        self.scheduler.close()
        if self.shared is not None:
            self.shared.close()
        if self.journal is not None:
            self.journal.close()

    def _serves(self, robot_id: str) -> bool:
        """Whether this instance publishes the robot's answers (every robot outside a cluster)."""
        return self.ownership is None or self.ownership.serves(robot_id)

    def _resume_checkpoints(self) -> None:
        """Eagerly, with service.state_dir: each recent checkpoint's track is ready before its robot's first scan."""
        if self.journal is None:
            return
        for robot_id in sorted(self.journal.checkpoints()):
            if self.roster.checkpoint(robot_id) is None:
                continue  # too old to resume: the robot starts as any new one when it speaks
            with self.lock:
                robot = self.roster.robot(robot_id)
                if robot is not None:
                    self.scheduler.schedule(robot)

    def _on_input(self, topic: str, robot_id: str, payload: zenoh.ZBytes, t_received: float) -> None:
        with self.lock:
            if self.ownership is not None and not self.ownership.note_input(robot_id, topic, payload, t_received):
                return
            robot = self.roster.robot(robot_id)
            if robot is None:
                return
            robot.offer(topic, payload, t_received)
            self.scheduler.schedule(robot)

    def resume(self, robot_id: str, pose: bytes) -> bool:
        """Start (or restart) a robot's track from a pose the service kept for it (the PoseWithCovarianceStamped it
        last published, from a checkpoint or another instance): answered with a status whose `input` is "resume"
        and reason "resumed". False when the robot id is refused."""
        with self.lock:
            return self.roster.resume(robot_id, pose)

    # ---- the cluster (cluster.py, ownership.py) ----

    def _join(self, cluster: Cluster) -> None:
        """Start with what the other instances know (robots, last poses), then join: keep every robot's last pose,
        take the robots the rule gives this instance."""
        now = time.monotonic()
        self.ownership.seed(*cluster.check(), now)
        self.endpoints.subscribe_poses(self.ownership.keep_pose)
        cluster.join(self.ownership)
        self.ownership.membership_changed()

    def _expire_loop(self) -> None:
        while not self.scheduler.stopped.wait(1.0):
            self.ownership.expire(self.config.service.cluster_robot_timeout)

    # ---- queryables ----

    def _reply_map_info(self, query: zenoh.Query) -> None:
        query.reply(query.key_expr, encode_json(self.info))

    def _reply_state(self, query: zenoh.Query) -> None:
        replied = False
        with self.lock:
            robots = [(r, robot) for r, robot in self.robots.items() if self._serves(r)]
            known = self.ownership.known if self.ownership is not None else {}
            known = bool(known) and any(query.key_expr.intersects(key(self.prefix, r, "state")) for r in known)
        for robot_id, robot in robots:
            state_key = key(self.prefix, robot_id, "state")
            if robot.last_status is not None and query.key_expr.intersects(state_key):
                query.reply(state_key, encode_json(robot.last_status))
                replied = True
        if not replied and not known and "*" not in str(query.key_expr):
            query.reply_err(encode_json(ErrorRecord(Code.ROBOT_UNKNOWN, f"{query.key_expr}: no status yet").to_json()))

    def _relocalize(self, query: zenoh.Query) -> None:
        """Hand a relocalise request to the robot's lane (replied there, after the robot's earlier inputs)."""
        robot_id = robot_of(query.key_expr)
        with self.lock:
            if self.ownership is not None and not self.ownership.answers_relocalize(robot_id):
                return  # another instance's robot; an unknown one is answered by the oldest instance alone
            robot = self.robots.get(robot_id)
            if robot is not None:
                robot.offer(Input.RELOCALIZE, query, time.monotonic())
                self.scheduler.schedule(robot)
        if robot is None:
            query.reply_err(encode_json(ErrorRecord(Code.ROBOT_UNKNOWN, f"{query.key_expr}: no such robot").to_json()))

    def _reply_robots(self, query: zenoh.Query) -> None:
        with self.lock:  # a cluster's instances all answer with every robot they know
            robots = sorted(self.robots) if self.ownership is None else self.ownership.robots()
        query.reply(query.key_expr, encode_json(robots))
