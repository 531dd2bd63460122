"""The offline pipeline that `localize`, `eval`, bench P2 and bench-global run: the scans selected, the initial
pose, the tracker the service runs (landmarks.make_tracker: the config's tracker inside the recovery state machine,
relocalising on the map's ground), one step per scan, and observers for the view, landmarks and progress."""

import time
from dataclasses import asdict, dataclass
from typing import Callable, Iterable, Iterator, Sequence

import numpy as np

from fieldloc.landmarks.fused import make_tracker
from fieldloc.matching.field import LikelihoodField
from fieldloc.matching.ground import relocalisation_ground
from fieldloc.matching.localizer import Estimate
from fieldloc.matching.states import State
from fieldloc.matching.tracker import Tracker
from fieldloc.service.config import Config


@dataclass
class Scan:
    """One scan of the stream: its dataset index and name, points (N, 3, lidar frame), stamp (s) and per-point
    times (N,) s, either None when unknown."""

    index: int
    points: np.ndarray
    name: str
    stamp: float | None = None
    times: np.ndarray | None = None


@dataclass
class Step:
    """What one scan gave: its position `k` in the stream, the scan, the estimate (None while relocalising has no
    candidate), the tracker's state after it and the seconds its step took."""

    k: int
    scan: Scan
    estimate: Estimate | None
    state: State
    seconds: float


class Observer:
    """Hooks into a run; each does nothing here. `before` may feed the tracker (landmarks), `after` sees the step."""

    def before(self, tracker: Tracker, scan: Scan) -> None:
        """Called before the tracker steps on `scan`."""

    def after(self, step: Step) -> None:
        """Called after each step."""

    def finish(self) -> None:
        """Called once the stream ends (or stops)."""


def dataset_scans(ds, selected: Iterable[int]) -> Iterator[Scan]:
    """The selected scans of a dataset as they are read, with their stamps and per-point times."""
    for i in selected:
        yield Scan(i, ds.scan(i), ds.name(i), ds.stamp(i), ds.scan_times(i))


def offline_tracker(field: LikelihoodField, points_map: np.ndarray, config: Config) -> Tracker:
    """The service's tracker for an offline run on this map (make_tracker, relocalising on the map's ground)."""
    return make_tracker(field, config, relocalisation_ground(points_map, config.ground))


def run(tracker: Tracker, scans: Iterable[Scan], observers: Sequence[Observer] = (),
        until: Callable[[Step], bool] | None = None) -> list[Step]:
    """Step `tracker` (already reset, or relocalising) through `scans`, the observers around each step; stops after
    the first step for which `until` is true. Returns the steps."""
    steps = []
    try:
        for k, scan in enumerate(scans):
            for o in observers:
                o.before(tracker, scan)
            t0 = time.perf_counter()
            est = tracker.step(scan.points, name=scan.name, stamp=scan.stamp, times=scan.times)
            step = Step(k, scan, est, tracker.state, time.perf_counter() - t0)
            steps.append(step)
            for o in observers:
                o.after(step)
            if until is not None and until(step):
                break
    finally:
        for o in observers:
            o.finish()
    return steps


def trajectory(steps: list[Step], T_start: np.ndarray) -> list[np.ndarray]:
    """One T_map_lidar per step: its estimate's, or where a step has none (relocalising without a candidate) the
    pose held before it (the last estimate, else T_start), as a robot holds its last pose."""
    poses, held = [], T_start
    for s in steps:
        held = s.estimate.T_map_lidar if s.estimate is not None else held
        poses.append(held)
    return poses


class Landmarks(Observer):
    """Feeds the tracker the landmark messages stamped up to each scan's stamp, in order; `seen` holds those fed
    before the latest scan (for the view)."""

    def __init__(self, messages: list):
        self.messages, self.seen = list(messages), []

    def before(self, tracker: Tracker, scan: Scan) -> None:
        self.seen = []
        while self.messages and self.messages[0].stamp <= scan.stamp:
            self.seen.append(self.messages[0])
            tracker.add_landmarks(self.messages.pop(0))


class View(Observer):
    """Logs each step to a Rerun recording (service.view.recording) as robot `robot`: pose, covariance, state, the
    aligned scan and, with a Landmarks feed, its sightings; a scan without a stamp is logged at its position k."""

    def __init__(self, recording, robot: str, landmarks: Landmarks | None = None):
        self.recording, self.robot, self.landmarks = recording, robot, landmarks

    def after(self, step: Step) -> None:
        from fieldloc.service.view.recording import log_estimate

        est = step.estimate
        if est is None:
            return
        stamp = step.scan.stamp if step.scan.stamp is not None else float(step.k)
        log_estimate(self.recording, self.robot, stamp, est, step.scan.points)
        for m in self.landmarks.seen if self.landmarks is not None else []:
            self.recording.log_sightings(self.robot, m.stamp, est.T_map_lidar, [asdict(o) for o in m.observations])


class Progress(Observer):
    """Progress of a run of `total` scans: `callback(done, total)` after each step, else a tqdm bar."""

    def __init__(self, total: int, desc: str, callback: Callable[[int, int], None] | None = None,
                 position: int = 0, leave: bool = True, disable: bool = False):
        from tqdm import tqdm

        self.total, self.callback, self.done = total, callback, 0
        self.bar = None if callback is not None or disable else tqdm(total=total, desc=desc, position=position,
                                                                     leave=leave)

    def after(self, step: Step) -> None:
        self.done += 1
        if self.callback is not None:
            self.callback(self.done, self.total)
        elif self.bar is not None:
            self.bar.update(1)

    def finish(self) -> None:
        if self.bar is not None:
            self.bar.close()
