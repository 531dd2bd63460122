"""Relocalisation: candidates for a robot's pose with no prior, from Monte Carlo localisation over the scans that
arrive and from the branch-and-bound search of each scan (`search.global_search`), each refined by the gradient
matcher and checked."""

from dataclasses import dataclass

import numpy as np

from .codes import Code
from .config import MatchingConfig
from .errors import FieldlocError
from .field import LikelihoodField
from .ground import GroundMap, level_scan, pose_on_ground
from .matcher import MatchResult, ScanMatcher, match_failure
from .odometry import KissOdometry, uncorrected
from .particles import ParticleFilter, ParticleSummary
from .preprocess import clean_and_crop, query_points
from .se3 import inverse
from .search import SearchResult, bound_grids, global_search


@dataclass
class Found:
    """A refined pose for the scan it was found on, the match that refined it and where it came from."""

    T_map_lidar: np.ndarray
    match: MatchResult
    source: str  # "mcl" or "bnb"


class Relocalizer:
    """Feeds every scan of a relocalisation to MCL (with KISS-ICP's increments between them) and, with
    recovery.search, to the branch-and-bound search; returns the first candidate that passes the match checks."""

    def __init__(self, field: LikelihoodField, ground: GroundMap, config: MatchingConfig, seed: int = 0):
        self.field, self.ground, self.config = field, ground, config
        self.matcher = ScanMatcher(field, config.matcher, config.model)
        self.filter = ParticleFilter(field, ground, config, seed)
        self._bounds = None  # the search's bound grids, built at its first use (seconds on a large map)
        self.summary: ParticleSummary | None = None
        self.last_search: SearchResult | None = None
        self.start()

    def start(self, near: np.ndarray | None = None) -> None:
        """A new relocalisation: particles near the pose `near` (4x4) when given, else over the whole map."""
        self.near = None if near is None else np.asarray(near, dtype=np.float64)
        self.filter.start(self.near, self.config.recovery.near_radius_m)
        self._odometry = KissOdometry(uncorrected(self.config.odometry))  # its increments move the particles
        self._T_odom: np.ndarray | None = None
        self.scans = 0
        self.summary = None

    def step(self, points_lidar: np.ndarray, name: str = "scan", times: np.ndarray | None = None) -> Found | None:
        """One scan of the relocalisation; a Candidate for this scan's pose when one passes the checks."""
        c = self.config
        cleaned = clean_and_crop(points_lidar, c.preprocess.min_range, c.preprocess.max_range, name)
        query, counts = query_points(cleaned.points, c.matcher)
        R_level, height = level_scan(cleaned.points, c.ground)
        T_odom = self._odometry.register(cleaned.points, None if times is None else np.asarray(times)[cleaned.keep])
        increment = None if self._T_odom is None else inverse(self._T_odom) @ T_odom
        self._T_odom = T_odom
        if (self.scans >= c.recovery.mcl_max_scans  # MCL has not converged: over the whole map again
                or (self.near is not None and self.scans >= c.recovery.near_scans)):
            self.near = None
            self.filter.start()
            self.scans, increment = 0, None
        self.scans += 1
        stride = max(1, len(query) // c.mcl.points)
        self.summary = self.filter.update(query[::stride], R_level, height, increment)
        s = self.summary
        if s.mass >= c.mcl.converged_mass:
            T = pose_on_ground(self.ground, s.mean[0], s.mean[1], s.mean[2], R_level, height)
            candidate = None if np.isnan(T).any() else self._refine(query, counts, T, "mcl")
            if candidate is not None:
                return candidate
            self.filter.reject_mode()  # the matcher, from the mode, finds no fit: another place takes over
        if c.recovery.search:  # near the last good pose first (on the first scan), then map-wide
            if self._bounds is None:
                self._bounds = bound_grids(self.field, self.ground, c)
            areas = [(self.near, c.recovery.near_radius_m)] if self.near is not None and self.scans == 1 else []
            for near in areas + [None]:
                try:
                    self.last_search = global_search(self.field, self.ground, cleaned.points, self.matcher, c, near,
                                                     self._bounds, name)
                except FieldlocError as e:
                    if e.code not in (Code.SEARCH_EMPTY, Code.SCAN_FLAT):  # no ground near, nothing standing: go on
                        raise
                    continue
                if self.last_search.accepted:
                    best = self.last_search.candidates[0]
                    return Found(best.T_map_lidar, best.match, "bnb")
        return None

    def _refine(self, query: np.ndarray, counts: np.ndarray, T: np.ndarray, source: str) -> Found | None:
        match = self.matcher.match(query, T, counts)
        if match_failure(match, self.config.recovery) is not None:
            return None
        return Found(match.T_map_lidar, match, source)

