"""The application's typed configuration: the service's own sections (the server, the robot's frames) on top of
landmarks' and matching's; defaults equal configs/default.yaml, a YAML file overrides them."""

from pathlib import Path

import yaml
from pydantic import Field, field_validator

from fieldloc.landmarks.config import FusedConfig
from fieldloc.matching.config import Section, load_sections


class ServiceConfig(Section):
    prefix: str = "fieldloc"
    log_interval: float = 5.0
    max_robots: int = 64
    inbox: int = 32
    workers: int = Field(2, ge=1)  # threads taking ready robots in turn (with processes: one per process)
    processes: int = Field(2, ge=0)  # >0: the trackers live in this many child processes, robots spread over them
    rebalance_interval: float = Field(2.0, ge=0.0)  # s between checks of the processes' drop rates; 0: never move
    rebalance_gap: float = Field(0.1, ge=0.0)  # a robot moves when one process's drop rate exceeds another's by this
    debug: bool = False  # the view's keys: <prefix>/map/cloud, <prefix>/map/landmarks, <prefix>/<robot>/debug/scan
    debug_rate: float = Field(2.0, gt=0.0)  # Hz per robot at most of debug/scan
    debug_points: int = Field(5000, ge=1)  # points of a debug scan at most (a stride through the scan)
    debug_map_points: int = Field(200_000, ge=1)  # points of map/cloud at most
    max_scan_rate: float = Field(50.0, ge=0.0)  # Hz: a robot's scans beyond this many in 1 s are RATE_LIMITED; 0 off
    max_payload_bytes: int = Field(32 << 20, ge=1)  # a larger message is PAYLOAD_TOO_LARGE, never copied
    stale_after: float = Field(30.0, ge=0.0)  # s without input: the robot is stale, its state freed; 0 never
    state_dir: str | None = None  # folder of the trajectory logs and checkpoints (service/transport/journal.py); None off
    state_sync: float = Field(0.5, gt=0.0)  # s between fsyncs of the logs and rewrites of the checkpoints
    resume_max_age: float = Field(60.0, ge=0.0)  # s: a checkpoint at most this old resumes its robot's track
    cluster_connect_timeout: float = Field(5.0, gt=0.0)  # s for `serve --cluster` to reach a router
    cluster_robot_timeout: float = Field(10.0, gt=0.0)  # s without input after which a cluster forgets a robot


class RobotConfig(Section):
    T_base_lidar: list[float] = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]

    @field_validator("T_base_lidar")
    @classmethod
    def _six(cls, v: list[float]) -> list[float]:
        if len(v) != 6:
            raise ValueError("expected [x, y, z, roll, pitch, yaw] (m, deg)")
        return v



class Config(FusedConfig):
    """Every section: what a command or the service reads (`--config FILE` overrides the defaults)."""

    service: ServiceConfig = ServiceConfig()
    robot: RobotConfig = RobotConfig()


def load_config(path: str | Path | None = None) -> Config:
    """The defaults, overridden by the YAML file at `path`; an unknown or invalid key is a CONFIG_INVALID error."""
    return load_sections(Config, path)


def config_to_yaml(config: Config) -> str:
    """The configuration as YAML (for writing a fitted or effective config)."""
    return yaml.safe_dump(config.model_dump(), sort_keys=False)


def with_odometry_threads(config: Config, threads: int) -> Config:
    """`config` with KISS-ICP's threads set to `threads` (> 0) where it leaves them at 0 (all cores)."""
    if threads <= 0 or config.odometry.threads != 0:
        return config
    return config.model_copy(update={"odometry": config.odometry.model_copy(update={"threads": threads})})
