"""Lost detection and recovery around a tracker (Localizer or FusedLocalizer): the tracking state machine.

    WAITING_FOR_POSE --initial pose--> TRACKING        WAITING_FOR_POSE --scan, recovery.auto--> RELOCALISING
    TRACKING --a match fails the checks--> LOST --recovery.lost_scans in a row--> RELOCALISING
    LOST --a match passes--> TRACKING
    RELOCALISING --a candidate, then recovery.confirm_scans tracked from it passing the checks--> TRACKING
    RELOCALISING (after a lost track) --the tracker's own match, which goes on, passes again--> TRACKING

A relocalisation searches near the last good pose first (MCL's particles within recovery.near_radius_m and the
first branch-and-bound search limited to it), then map-wide. A pose tracked from a candidate is RELOCALISING until
it is confirmed, so no TRACKING pose comes from an unconfirmed candidate. Every transition keeps its reason.
"""

from dataclasses import dataclass

import numpy as np

from .codes import Code
from .config import MatchingConfig
from .errors import FieldlocError
from .localizer import Estimate
from .matcher import match_failure
from .relocalizer import Relocalizer
from .states import State
from .tracker import Tracker


@dataclass
class Transition:
    """A change of state, the reason for it and the stamp of the input that caused it."""

    before: State
    after: State
    reason: str
    stamp: float | None = None


class Recovery(Tracker):
    """Tracks with `tracker` while its matches pass the checks and relocalises with `relocalizer` when they do not;
    `state` is one of WAITING_FOR_POSE, TRACKING, LOST, RELOCALISING."""

    def __init__(self, tracker: Tracker, relocalizer: Relocalizer | None, config: MatchingConfig):
        self.tracker, self.relocalizer, self.config = tracker, relocalizer, config
        self.state, self.reason = State.WAITING_FOR_POSE, "no initial pose yet"
        self.transitions: list[Transition] = []
        self._lost = 0  # LOST scans in a row
        self._confirm = 0  # scans still to confirm a candidate with; 0: none pending
        self._last_good: np.ndarray | None = None
        self._own_track = False  # while relocalising, the tracker also goes on from its own estimate

    @property
    def relocalises(self) -> bool:
        """Whether a scan with no initial pose starts a relocalisation (recovery.auto and a relocaliser)."""
        return self.config.recovery.auto and self.relocalizer is not None

    @property
    def fuses_landmarks(self) -> bool:
        return self.tracker.fuses_landmarks

    def add_landmarks(self, message) -> dict[str, int]:
        """The tracker's add_landmarks (a sighting-only initial pose is the tracker's own, outside this machine)."""
        return self.tracker.add_landmarks(message)

    def _go(self, state: State, reason: str, stamp: float | None = None) -> None:
        """Enter `state` for `reason` (the latest reason is kept; a change of state is a transition)."""
        if state != self.state:
            self.transitions.append(Transition(self.state, state, reason, stamp))
        self.state, self.reason = state, reason

    def reset(self, T_map_lidar: np.ndarray, covariance: np.ndarray | None = None,
              reason: str = "initial pose") -> None:
        """An initial pose (or a resumed one, `reason` says which): TRACKING from it (a relocalisation under way is
        abandoned)."""
        self.tracker.reset(T_map_lidar, covariance)
        self._lost = self._confirm = 0
        self._last_good = np.asarray(T_map_lidar, dtype=np.float64).copy()
        self._go(State.TRACKING, reason)

    def relocalize(self, near: np.ndarray | None = None, reason: str = "asked") -> None:
        """Start a relocalisation (near the pose `near` first when given, else map-wide); RELOCALISE_UNAVAILABLE when
        there is no relocaliser (a map without ground)."""
        if self.relocalizer is None:
            raise FieldlocError(Code.RELOCALISE_UNAVAILABLE, "relocalisation needs a ground map, and this map has none")
        self.relocalizer.start(near)
        self._confirm = 0
        self._own_track = False  # asked for: the search alone
        self._go(State.RELOCALISING, reason)

    def step(self, points_lidar: np.ndarray, name: str = "scan", stamp: float | None = None,
             times: np.ndarray | None = None) -> Estimate | None:
        """One scan; its estimate, with `state` set, or None while relocalising has no candidate."""
        if self.state == State.WAITING_FOR_POSE:
            if not self.relocalises:
                raise FieldlocError(Code.NO_INITIAL_POSE, f"{name}: no initial pose yet")
            self.relocalize(None, "scan without an initial pose")
        if self.state == State.RELOCALISING:
            return self._relocalising(points_lidar, name, stamp, times)
        est = self.tracker.step(points_lidar, name=name, stamp=stamp, times=times)
        failure = match_failure(est.match, self.config.recovery)
        if failure is None:
            self._lost = 0
            self._last_good = est.T_map_lidar
            self._go(State.TRACKING, "match passes the checks", stamp)
        else:
            self._lost += 1
            self._go(State.LOST, failure, stamp)
            if self._lost >= self.config.recovery.lost_scans and self.relocalizer is not None:
                # this scan is the relocalisation's first: near the last good pose
                self.relocalize(self._last_good, f"{self._lost} scans lost in a row")
                self._own_track = True  # the tracker goes on too: a track lost to a gap often comes back
                return self._relocalising(points_lidar, name, stamp, times, tracked=True)
        est.state = self.state
        return est

    def _relocalising(self, points_lidar, name, stamp, times, tracked: bool = False) -> Estimate | None:
        """A relocalising scan: the candidate's confirmation, or the tracker's own match (after a lost track, and
        unless this scan already had it), then the relocaliser."""
        if self._own_track and not tracked and not self._confirm:
            est = self.tracker.step(points_lidar, name=name, stamp=stamp, times=times)
            if match_failure(est.match, self.config.recovery) is None:
                self._lost = 0
                self._last_good = est.T_map_lidar
                self._go(State.TRACKING, "the track's own match passes the checks again", stamp)
                est.state = self.state
                return est
        if self._confirm:  # tracking from a candidate that is not yet confirmed
            est = self.tracker.step(points_lidar, name=name, stamp=stamp, times=times)
            failure = match_failure(est.match, self.config.recovery)
            if failure is None:
                self._confirm -= 1
                if not self._confirm:
                    self._lost = 0
                    self._last_good = est.T_map_lidar
                    self._go(State.TRACKING, "candidate confirmed", stamp)
                est.state = self.state
                return est
            self.relocalizer.start(None)
            self._confirm = 0
            self._own_track = False  # the tracker now follows the rejected candidate
            self._go(State.RELOCALISING, f"candidate rejected: {failure}", stamp)
        candidate = self.relocalizer.step(points_lidar, name, times)
        if candidate is None:
            return None
        # the tracker restarts at the candidate on this very scan, so its odometry has the scan for the next one
        self.tracker.reset(candidate.T_map_lidar, candidate.match.covariance)
        est = self.tracker.step(points_lidar, name=name, stamp=stamp, times=times)
        self._confirm = self.config.recovery.confirm_scans
        self._go(State.RELOCALISING, f"candidate from {candidate.source}, to be confirmed", stamp)
        est.state = self.state
        return est
