"""The starvation run of `fieldloc bench-reliability`: bench-service's single robot (the odd key frames at 10 Hz
against the map of the even ones) while a competing process keeps one core busy. The track must degrade, not
diverge: scans dropped and counted, and no pose far from the truth published as TRACKING."""

import subprocess
import sys
import threading
from pathlib import Path
from typing import Callable

from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.fieldcache import load_field
from fieldloc.matching.se3 import pose_error
from fieldloc.matching.states import State
from fieldloc.service.bench.service import ServiceProcess, _run_robots
from fieldloc.service.config import Config
from fieldloc.service.datasets.kitti import even_scans_map, open_dataset
from fieldloc.service.transport.client import Client
from fieldloc.service.transport.replay import summarize

FALSE_M, FALSE_DEG = 1.0, 5.0  # a pose further off than this published as TRACKING is a false one

BUSY = "import os\nos.sched_setaffinity(0, {%d})\nwhile True:\n    pass\n"


class Busy:
    """A process spinning on one core (pinned), for as long as the context lasts."""

    def __init__(self, core: int = 0):
        self.core = core

    def __enter__(self) -> "Busy":
        self.proc = subprocess.Popen([sys.executable, "-c", BUSY % self.core])
        return self

    def __exit__(self, *_) -> None:
        self.stop()

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def false_tracking(answers, unscored=frozenset()) -> list[tuple[int, float, float]]:
    """(scan index, m, deg) of every pose published with a TRACKING status more than 1 m or 5 deg off its truth."""
    out = []
    for a in answers:
        if a.pose is None or a.T_gt is None or a.status is None or a.status["state"] != State.TRACKING:
            continue
        meters, degrees = pose_error(a.T_gt, a.pose.T_map_base)
        if meters > FALSE_M or degrees > FALSE_DEG:
            out.append((a.index, meters, degrees))
    return out


def tracking_ate(answers, unscored=frozenset()) -> float | None:
    """RMSE (m) of the poses published as TRACKING against their truth, over the scored scans."""
    import numpy as np

    e = [pose_error(a.T_gt, a.pose.T_map_base)[0] for a in answers if a.pose is not None and a.T_gt is not None
         and a.status is not None and a.status["state"] == State.TRACKING and a.index not in unscored]
    return float(np.sqrt(np.mean(np.square(e)))) if e else None


def run_starvation(dataset: Path, config: Config, config_file: Path | None, rate: float = 10.0,
                   busy_fraction: float = 0.7, echo: Callable = print) -> dict:
    """The single robot's run with one core kept busy for its first `busy_fraction` (then the load goes, and the
    track must come back): `{"ate_rmse_m", "false_tracking", "final_state", ...}`."""
    ds = open_dataset(dataset)
    if ds.poses is None:
        raise FieldlocError(Code.POSES_MISSING, f"{ds.root}: the starvation run needs poses.txt (ground truth)")
    map_file = even_scans_map(ds, config)
    load_field(map_file, config.field)
    odd = [(i, ds.scan(i), ds.stamp(i), ds.poses[i]) for i in range(1, len(ds), 2)]
    service = ServiceProcess(map_file, config_file, config.service.prefix)
    try:
        factory = lambda name: Client(service.endpoint, robot=name, prefix=config.service.prefix)  # noqa: E731
        with Busy(0) as busy:
            echo(f"starvation: {len(odd)} odd scans at {rate:g} Hz, one core kept busy for the first "
                 f"{busy_fraction:.0%}")
            timer = threading.Timer(busy_fraction * len(odd) / rate, busy.stop)
            timer.start()
            answers, before, after = _run_robots(factory, ["starved"], [odd], rate, ds.poses[1], False)["starved"]
            timer.cancel()
    finally:
        service.stop()
    s = summarize(answers, before, after, ds.unscored)
    false = false_tracking(answers, ds.unscored)
    states = [a.status["state"] for a in sorted(answers, key=lambda a: a.index) if a.status is not None]
    return {"ate_rmse_m": tracking_ate(answers, ds.unscored), "false_tracking": len(false),
            "false_tracking_scans": [f[0] for f in false], "scans_sent": s["scans_sent"], "dropped": s["dropped"],
            "poses": s["poses"], "tracking": states.count(State.TRACKING), "lost": states.count(State.LOST),
            "relocalising": states.count(State.RELOCALISING), "ate_all_poses_m": s.get("ate_rmse_m"),
            "max_err_m": s.get("max_err_m"), "latency_p99_ms": s["latency_p99_ms"],
            "final_state": states[-1] if states else None}
