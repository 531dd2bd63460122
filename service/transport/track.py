"""One robot's tracking, wherever its tracker lives (a worker thread of the service, or a tracker process): decode
an input, check it, step or reset the tracker, encode the pose. Every answer is a plain, picklable `Outcome`."""

import logging
import threading
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np

from fieldloc.landmarks.fused import make_tracker
from fieldloc.landmarks.observations import parse_landmark_message
from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.field import LikelihoodField
from fieldloc.matching.ground import GroundMap
from fieldloc.matching.matcher import ScanMatcher
from fieldloc.matching.particles import ParticleFilter
from fieldloc.matching.se3 import inverse, parse_initial_pose, xyzrpy
from fieldloc.matching.search import global_search
from fieldloc.matching.states import State
from fieldloc.service.config import Config
from fieldloc.service.transport.codecs import (
    covariance_from_ros,
    covariance_to_ros,
    decode_json,
    decode_pose,
    decode_scan,
    encode_pose,
    encode_scan,
    key,
)
from fieldloc.service.transport.contract import ErrorRecord, Input

log = logging.getLogger("fieldloc")
COMPILE_NOTICE_S = 3.0  # a warm-up with cached kernels takes about 1 s on 2 cores


@dataclass
class Outcome:
    """What one input gave: the state after it and its reason, the stamp it answers (None when it has none), and
    either an error (ErrorRecord) or, for a processed scan, the encoded pose (None while relocalising has no
    candidate) and the match's figures; for a relocalise request, its `reply`."""
    state: str
    reason: str = ""
    stamp: float | None = None
    error: ErrorRecord | None = None
    pose: bytes | None = None
    score: float | None = None
    inlier_fraction: float | None = None
    step_ms: float | None = None
    fallback: bool = False  # the match kept a coarser level's result (MatchResult.fallback)
    landmarks_rejected: dict = field(default_factory=dict)
    reply: dict | None = None
    transitions: list = field(default_factory=list)  # [{"from", "to", "reason"}] this input caused
    debug_scan: bytes | None = None  # with service.debug, rate-limited: the scan downsampled, in the map frame (CDR)


def lidar_to_base(T_map_lidar: np.ndarray, cov_lidar: np.ndarray,
                  T_base_lidar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T_map_base, its (6, 6) GTSAM-order covariance) from T_map_lidar's: Σ_base = Ad Σ Adᵀ, Ad the adjoint of
    T_base_lidar. With inverse(T_base_lidar) it goes back from base to lidar."""
    Ad = gtsam.Pose3(T_base_lidar).AdjointMap()
    return T_map_lidar @ inverse(T_base_lidar), Ad @ cov_lidar @ Ad.T


def base_lidar(config: Config) -> np.ndarray:
    """config.robot.T_base_lidar (x y z m, roll pitch yaw deg) as a 4x4 matrix."""
    return parse_initial_pose(config.robot.T_base_lidar, "robot.T_base_lidar")


class Track:
    """A robot's tracker (landmarks.make_tracker: the config's tracker inside the recovery state machine, which
    relocalises it when the map has a ground map), the stamp and points of its last scan."""

    def __init__(self, robot: str, field: LikelihoodField, config: Config, ground: GroundMap | None = None):
        self.robot, self.config = robot, config
        self.tracker = make_tracker(field, config, ground)
        self.T_base_lidar = base_lidar(config)
        self._last_stamp: float | None = None
        self._last_scan = None  # the last decoded scan, for a relocalise request
        self._reported = 0  # the tracker's transitions already put in an Outcome
        self._debug_period = 1.0 / config.service.debug_rate if config.service.debug else None
        self._debug_due = 0.0  # monotonic s when the next debug scan may go

    def handle(self, kind: str, payload: bytes) -> Outcome:
        """Process one input ("scan", "initialpose", "resume", "landmarks" or "relocalize"); every failure is an
        Outcome with an error. "resume" is a pose the service itself kept for this robot (a PoseWithCovarianceStamped
        it published, from a checkpoint or another instance), taken as an initial pose with that reason."""
        name = f"{self.robot}/{kind}"
        try:
            if kind == Input.SCAN:
                outcome = self._scan(payload, name)
            elif kind in (Input.INITIALPOSE, Input.RESUME):
                outcome = self._initial_pose(payload, name, "initial pose" if kind == Input.INITIALPOSE else "resumed")
            elif kind == Input.RELOCALIZE:
                outcome = self._relocalize(name)
            else:
                outcome = self._landmarks(payload, name)
        except FieldlocError as e:
            outcome = self.failed(e)
        except Exception as e:  # a bug or a library failure must not kill the robot's worker: report it, go on
            log.exception("%s: internal error", name)
            outcome = self.failed(FieldlocError(Code.INTERNAL_ERROR, f"{name}: {type(e).__name__}: {e}"))
        new = self.tracker.transitions[self._reported:]
        self._reported = len(self.tracker.transitions)
        outcome.transitions = [{"from": t.before, "to": t.after, "reason": t.reason} for t in new]
        return outcome

    def failed(self, error: FieldlocError, stamp: float | None = None) -> Outcome:
        return Outcome(self.tracker.state, self.tracker.reason, stamp, ErrorRecord.of(error))

    def _scan(self, payload: bytes, name: str) -> Outcome:
        scan = decode_scan(payload, name, self.config.preprocess.max_points)
        stamp = scan.stamp
        try:
            if self._last_stamp is not None and stamp <= self._last_stamp:
                raise FieldlocError(Code.STAMP_BACKWARDS, f"{name}: stamp {stamp:.9f} s is not after "
                                                       f"{self._last_stamp:.9f} s")
            self._last_stamp = stamp
            self._last_scan = scan
            if self.tracker.state == State.WAITING_FOR_POSE and not self.tracker.relocalises:
                raise FieldlocError(Code.NO_INITIAL_POSE, f"{name}: no initial pose yet; publish one to "
                                                       f"{key(self.config.service.prefix, self.robot, Input.INITIALPOSE)}")
            est = self.tracker.step(scan.points, name=name, stamp=stamp, times=scan.times)
        except FieldlocError as e:  # answered with the scan's stamp, so the robot knows which scan failed
            return self.failed(e, stamp)
        if est is None:  # relocalising, no candidate yet: a status without a pose
            return Outcome(self.tracker.state, self.tracker.reason, stamp)
        T_map_base, cov_base = lidar_to_base(est.T_map_lidar, est.covariance, self.T_base_lidar)
        pose = encode_pose(T_map_base, covariance_to_ros(T_map_base[:3, :3], cov_base), (scan.sec, scan.nanosec))
        debug = self._debug_scan(scan, est.T_map_lidar) if self._debug_period is not None else None
        return Outcome(self.tracker.state, self.tracker.reason, stamp, pose=pose, score=est.match.score,
                       inlier_fraction=est.match.inlier_fraction, step_ms=est.step_ms, fallback=est.match.fallback,
                       debug_scan=debug)

    def _debug_scan(self, scan, T_map_lidar: np.ndarray) -> bytes | None:
        """The scan's points (a stride to service.debug_points at most) in the map frame as PointCloud2 CDR with the
        scan's stamp, at most service.debug_rate times a second; None in between."""
        now = time.monotonic()
        if now < self._debug_due:
            return None
        self._debug_due = now + self._debug_period
        points = scan.points[:: -(-len(scan.points) // self.config.service.debug_points)]
        points_map = points @ T_map_lidar[:3, :3].T.astype(np.float32) + T_map_lidar[:3, 3].astype(np.float32)
        return encode_scan(points_map, (scan.sec, scan.nanosec), frame_id="map")

    def _relocalize(self, name: str) -> Outcome:
        """Relocalise on the last scan (map-wide); the reply says the state after it and, when a candidate was
        found, its pose T_map_base (x y z m, roll pitch yaw deg) and match figures."""
        if self._last_scan is None:
            raise FieldlocError(Code.NO_SCAN, f"{name}: no scan from this robot yet to relocalise on")
        self.tracker.relocalize(None, "relocalise requested")
        scan = self._last_scan
        est = self.tracker.step(scan.points, name=name, stamp=scan.stamp, times=scan.times)
        reply = {"robot": self.robot, "state": self.tracker.state, "reason": self.tracker.reason, "candidate": None}
        if est is not None:
            T_map_base = est.T_map_lidar @ inverse(self.T_base_lidar)
            x, y, z, *rpy = xyzrpy(T_map_base)
            reply["candidate"] = {"pose": [x, y, z, *np.degrees(rpy).tolist()], "score": est.match.score,
                                  "inlier_fraction": est.match.inlier_fraction}
        return Outcome(self.tracker.state, self.tracker.reason, scan.stamp, reply=reply)

    def _initial_pose(self, payload: bytes, name: str, reason: str) -> Outcome:
        pose = decode_pose(payload, name)
        if pose.frame_id not in ("map", ""):
            raise FieldlocError(Code.POSE_FRAME, f"{name}: frame_id {pose.frame_id!r}, expected 'map'")
        cov_base = covariance_from_ros(pose.T[:3, :3], pose.covariance)
        T_map_lidar, cov_lidar = lidar_to_base(pose.T, cov_base, inverse(self.T_base_lidar))
        self.tracker.reset(T_map_lidar, cov_lidar, reason)
        self._last_stamp = None  # a new run may replay earlier stamps
        return Outcome(self.tracker.state, self.tracker.reason, pose.stamp)

    def _landmarks(self, payload: bytes, name: str) -> Outcome:
        message = parse_landmark_message(decode_json(payload, Code.LANDMARKS_INVALID, name), name)
        if not self.tracker.fuses_landmarks:
            raise FieldlocError(Code.LANDMARKS_UNUSED, f"{name}: landmarks need the fused tracker (config fusion)")
        return Outcome(self.tracker.state, self.tracker.reason,
                       landmarks_rejected=dict(self.tracker.add_landmarks(message)))


def warm_up_scan(points_map: np.ndarray, config: Config) -> tuple[np.ndarray, np.ndarray]:
    """(T_map_lidar, scan): a scan made of the map around its middle point, for `warm_up`."""
    T = np.eye(4)
    T[:3, 3] = points_map[len(points_map) // 2] + [0.0, 0.0, 1.5]
    near = points_map[np.linalg.norm(points_map - T[:3, 3], axis=1) < config.preprocess.max_range / 2]
    return T, (near[:: max(1, len(near) // 20_000)] - T[:3, 3]).astype(np.float32)


def warm_up(field: LikelihoodField, config: Config, T: np.ndarray, scan: np.ndarray,
            ground: GroundMap | None = None) -> float:
    """Run a throwaway tracker on `scan` at T (from warm_up_scan), with a ground map also a particle update and a
    global search near T, and one scan/pose encode and decode, so a robot's first scans (or first relocalisation)
    do not pay for loading compiled kernels and rosbags' serialisers; returns the seconds it took. If it takes
    longer than a cached load would, it says on the log that numba is compiling, and that this is once."""
    t0 = time.perf_counter()
    notice = threading.Timer(COMPILE_NOTICE_S, log.info, (
        "compiling fieldloc's numba kernels (the field lookup, the matcher's normal equations, the scan "
        "voxelisation, the global search) for this machine: about half a minute, once; they are cached for every later run",))
    notice.start()
    decode_scan(encode_scan(scan, 0.0))
    decode_pose(encode_pose(T, np.eye(6), 0.0))
    tracker = make_tracker(field, config)
    tracker.reset(T)
    for k in range(2):  # the odometry registers from the second scan on
        try:
            tracker.step(scan, name="warm-up", stamp=0.1 * k)
        except FieldlocError as e:  # a map too small to make a scan of: nothing to warm up
            log.info("warm-up skipped: %s", e)
            break
    if ground is not None:
        try:
            particles = ParticleFilter(field, ground, config)
            particles.start(T, 5.0)
            particles.weigh(scan[::100].astype(np.float64), np.eye(3), 1.5)
            global_search(field, ground, scan, ScanMatcher(field, config.matcher, config.model), config, (T, 5.0))
        except FieldlocError as e:  # no ground or nothing to search near T: the search compiles at its first use
            log.info("warm-up of the global search skipped: %s", e)
    notice.cancel()
    return time.perf_counter() - t0
