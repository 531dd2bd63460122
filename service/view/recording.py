"""A Rerun recording of fieldloc: the map coloured by height, per robot its pose (coloured by tracking state), trail,
position covariance ellipsoid, aligned scan, landmark sightings and status counters as time series; written to a
file or served to Rerun's web viewer. Needs the `view` extra (rerun-sdk); every entry point says so when missing."""

import socket
from pathlib import Path

import numpy as np

from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.extras import require
from fieldloc.matching.states import State
from fieldloc.service.transport.contract import Status

STATE_COLORS = {State.TRACKING: (40, 200, 80), State.LOST: (230, 40, 40), State.RELOCALISING: (250, 160, 20),
                State.WAITING_FOR_POSE: (150, 150, 150)}
OTHER_COLOR = (90, 90, 255)  # a state the view does not know
COUNTER_SERIES = ("scans_received", "scans_processed", "scans_dropped", "scans_rejected")  # of a status's counts
FIGURE_SERIES = ("latency_ms", "step_ms", "score", "inlier_fraction")  # a status's own figures
TRAIL_POSES = 1000  # a robot's trail: its last poses at most
MAP_POINTS = 200_000  # the map is drawn with at most this many points
SCAN_POINTS = 5000  # an offline run's scans likewise
SIGMAS = 3.0  # the ellipsoid's half axes in standard deviations
TIMELINE = "stamp"  # s, the scans' stamps


def rerun_sdk():
    """The rerun module, or VIEW_NOT_INSTALLED with the pip command that installs it."""
    return require("rerun")


def height_colors(z: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 colours of heights z (N,) m: blue (low) to yellow (high), between the 2nd and 98th percentile."""
    lo, hi = np.percentile(z, [2, 98]) if len(z) else (0.0, 1.0)
    t = np.clip((z - lo) / max(hi - lo, 1e-6), 0.0, 1.0)[:, None]
    return (np.array([30, 60, 200]) * (1 - t) + np.array([250, 220, 40]) * t).astype(np.uint8)


def ellipsoid(cov_xyz: np.ndarray, sigmas: float = SIGMAS) -> tuple[np.ndarray, np.ndarray]:
    """(half sizes (3,) m, quaternion xyzw) of the `sigmas` ellipsoid of a (3, 3) position covariance."""
    from scipy.spatial.transform import Rotation

    values, vectors = np.linalg.eigh(0.5 * (cov_xyz + cov_xyz.T))
    if np.linalg.det(vectors) < 0:
        vectors[:, 0] = -vectors[:, 0]
    return sigmas * np.sqrt(np.clip(values, 0.0, None)), Rotation.from_matrix(vectors).as_quat()


def stride(points: np.ndarray, at_most: int) -> np.ndarray:
    return points[:: -(-len(points) // at_most)] if len(points) else points


def check_port(port: int, option: str) -> None:
    """PORT_IN_USE, naming the option that changes it, when 127.0.0.1:port cannot be bound."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            raise FieldlocError(Code.PORT_IN_USE, f"port {port} on 127.0.0.1 is in use (another viewer?); choose "
                                                  f"another with {option} PORT") from None


class Recording:
    """One Rerun recording stream and the robots' trails; `log_*` take map-frame quantities (m, s)."""

    def __init__(self, name: str = "fieldloc"):
        self.rr = rerun_sdk()
        self.stream = self.rr.RecordingStream(f"fieldloc {name}")
        self._trails: dict[str, list] = {}
        self._states: dict[str, str] = {}
        self.url: str | None = None

    # ---- where it goes ----

    def save(self, path: str | Path) -> None:
        """Write everything logged from now on to an .rrd file."""
        self.stream.save(str(path), default_blueprint=self._blueprint())

    def serve(self, web_port: int = 9090, grpc_port: int = 9876) -> str:
        """Serve the recording over gRPC and Rerun's web viewer (from the installed package) on 127.0.0.1; returns
        the viewer's URL. PORT_IN_USE names --web-port or --grpc-port."""
        from urllib.parse import quote

        check_port(web_port, "--web-port")
        check_port(grpc_port, "--grpc-port")
        uri = self.rr.serve_grpc(grpc_port=grpc_port, recording=self.stream, default_blueprint=self._blueprint())
        self.rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=uri)
        self.url = f"http://127.0.0.1:{web_port}/?url={quote(uri, safe='')}"
        return self.url

    def close(self) -> None:
        self.stream.flush()
        self.stream.disconnect()

    def _blueprint(self):
        import rerun.blueprint as rrb

        return rrb.Blueprint(rrb.Horizontal(
            rrb.Spatial3DView(name="map", origin="/", contents=["/map/**", "/landmarks/**", "/robots/**"]),
            rrb.TimeSeriesView(name="status", origin="/status"), column_shares=[3, 1]), collapse_panels=True)

    # ---- what it shows ----

    def _time(self, stamp: float) -> None:
        self.stream.set_time(TIMELINE, duration=float(stamp))

    def log_map(self, points_map: np.ndarray) -> None:
        """The map's points (N, 3), at most MAP_POINTS of them, coloured by height; static."""
        points = stride(np.asarray(points_map, dtype=np.float32), MAP_POINTS)
        self.stream.log("map", self.rr.Points3D(points, colors=height_colors(points[:, 2]), radii=0.05), static=True)

    def log_bounds(self, lo: np.ndarray, hi: np.ndarray) -> None:
        """The map's bounding box (min, max corners, m) where its points are not at hand; static."""
        self.stream.log("map", self.rr.Boxes3D(mins=[lo], sizes=[np.asarray(hi) - np.asarray(lo)],
                                               colors=(120, 120, 120)), static=True)

    def log_landmark_map(self, ids: list[str], positions: np.ndarray) -> None:
        """The landmarks (K, 3) with their ids as labels; static."""
        self.stream.log("landmarks", self.rr.Points3D(np.asarray(positions, dtype=np.float32), labels=list(ids),
                                                      radii=0.3, colors=(200, 60, 200)), static=True)

    def log_pose(self, robot: str, stamp: float, T_map_base: np.ndarray, cov_ros: np.ndarray | None,
                 state: str) -> None:
        """A robot's pose (a point and its x axis, coloured by `state`), its trail and the ellipsoid of the 3x3
        position block of its ROS-order covariance (map frame)."""
        self._time(stamp)
        color = STATE_COLORS.get(state, OTHER_COLOR)
        p = T_map_base[:3, 3].astype(np.float32)
        base = f"robots/{robot}"
        self.stream.log(f"{base}/pose", self.rr.Points3D([p], colors=[color], radii=0.6, labels=[f"{robot} {state}"]))
        self.stream.log(f"{base}/heading", self.rr.Arrows3D(origins=[p], vectors=[3.0 * T_map_base[:3, 0]],
                                                            colors=[color]))
        trail = self._trails.setdefault(robot, [])
        trail.append(p)
        del trail[:-TRAIL_POSES]
        self.stream.log(f"{base}/trail", self.rr.LineStrips3D([np.array(trail)], colors=[color], radii=0.1))
        if cov_ros is not None:
            half, quat = ellipsoid(np.asarray(cov_ros)[:3, :3])
            self.stream.log(f"{base}/covariance", self.rr.Ellipsoids3D(
                centers=[p], half_sizes=[np.maximum(half, 0.01)], quaternions=[self.rr.Quaternion(xyzw=quat)],
                colors=[color], fill_mode="solid"))

    def log_scan(self, robot: str, stamp: float, points_map: np.ndarray) -> None:
        """A robot's aligned scan (N, 3) in the map frame."""
        self._time(stamp)
        points = stride(np.asarray(points_map, dtype=np.float32), SCAN_POINTS)
        self.stream.log(f"robots/{robot}/scan", self.rr.Points3D(points, colors=(255, 80, 40), radii=0.08))

    def log_status(self, robot: str, stamp: float, status: Status) -> None:
        """The status counters and times (ms) as time series, and each change of state (with its reason) as text."""
        self._time(stamp)
        series = {**{name: status.counts.get(name) for name in COUNTER_SERIES},
                  **{name: getattr(status, name) for name in FIGURE_SERIES}}
        for name, value in series.items():
            if value is not None:
                self.stream.log(f"status/{robot}/{name}", self.rr.Scalars(float(value)))
        state = status.state
        if state != self._states.get(robot):
            self._states[robot] = state
            self.stream.log(f"robots/{robot}/state", self.rr.TextLog(
                f"{state}: {status.reason or ''}", level="WARN" if state != State.TRACKING else "INFO"))

    def log_sightings(self, robot: str, stamp: float, T_map_base: np.ndarray, observations: list[dict]) -> None:
        """Landmark sightings {"id", "range", "bearing", "elevation"?} (base frame) as rays from T_map_base."""
        self._time(stamp)
        rays = []
        for o in observations:
            e = o.get("elevation") or 0.0
            d = o["range"] * np.array([np.cos(e) * np.cos(o["bearing"]), np.cos(e) * np.sin(o["bearing"]), np.sin(e)])
            rays.append([T_map_base[:3, 3], T_map_base[:3, :3] @ d + T_map_base[:3, 3]])
        self.stream.log(f"robots/{robot}/sightings", self.rr.LineStrips3D(
            np.array(rays, dtype=np.float32).reshape(-1, 2, 3), labels=[str(o.get("id")) for o in observations],
            colors=(200, 60, 200), radii=0.03))


def open_recording(name: str, save: Path | None, web_port: int, grpc_port: int, echo) -> Recording:
    """A Recording written to `save`, else served to the web viewer (its URL echoed)."""
    recording = Recording(name)
    if save is not None:
        recording.save(save)
        echo(f"view: recording to {save}")
    else:
        echo(f"view: open {recording.serve(web_port, grpc_port)}")
    return recording


def log_estimate(recording: Recording, robot: str, stamp: float, est, points_lidar: np.ndarray) -> None:
    """An offline run's step (a matching.Estimate of scan `points_lidar` (N, 3)): pose, covariance, state, the
    aligned scan and the step's figures."""
    from fieldloc.service.transport.codecs import covariance_to_ros

    T = est.T_map_lidar
    recording.log_pose(robot, stamp, T, covariance_to_ros(T[:3, :3], est.covariance), est.state)
    points = stride(np.asarray(points_lidar, dtype=np.float32), SCAN_POINTS)
    recording.log_scan(robot, stamp, points @ T[:3, :3].T.astype(np.float32) + T[:3, 3].astype(np.float32))
    recording.log_status(robot, stamp, Status(robot, est.state, step_ms=est.step_ms, score=est.match.score,
                                              inlier_fraction=est.match.inlier_fraction))
