"""`fieldloc relocalize`'s work: scans of a dataset found in the map with no prior (or near a given pose), each
with its table of candidates and, where the dataset has poses, their errors; then a summary over the scans."""

from typing import Callable

import numpy as np

from fieldloc.matching.field import LikelihoodField
from fieldloc.matching.ground import GroundMap
from fieldloc.matching.matcher import ScanMatcher
from fieldloc.matching.search import SearchResult, bound_grids, global_search
from fieldloc.matching.se3 import pose_error, xyzrpy
from fieldloc.service.config import Config
from fieldloc.service.offline.metrics import GLOBAL_SUCCESS_DEG, GLOBAL_SUCCESS_M, within


def candidate_table(k: int, result: SearchResult, truth: np.ndarray | None) -> list[str]:
    """The lines of scan k's candidates (pose in m and deg, scores; errors against `truth` when given) and the
    verdict."""
    lines = [f"scan {k}\nrank         x         y        z    roll   pitch     yaw   score  coarse"
             + ("   err_m  err_deg" if truth is not None else "")]
    for rank, c in enumerate(result.candidates, 1):
        x, y, z, roll, pitch, yaw = xyzrpy(c.T_map_lidar)
        line = (f"{rank:4d} {x:9.2f} {y:9.2f} {z:8.2f} {np.degrees(roll):7.2f} {np.degrees(pitch):7.2f} "
                f"{np.degrees(yaw):7.2f} {c.score:7.3f} {c.coarse_score:7.3f}")
        if truth is not None:
            meters, degrees = pose_error(truth, c.T_map_lidar)
            line += f" {meters:7.2f} {degrees:8.2f}"
        lines.append(line)
    lines.append(f"{'accepted' if result.accepted else 'not accepted'}: {result.reason} ({result.seconds:.2f} s, "
                 f"{result.nodes} nodes)")
    return lines


def relocalize_scans(ds, scans: list[int], field: LikelihoodField, points_map: np.ndarray, config: Config,
                     prior: tuple[np.ndarray, float] | None, echo: Callable[[str], None]) -> None:
    """Search the map's ground for each of `scans` (within `prior`'s radius of its pose when given), echo each
    table and, for several scans, the median and p95 seconds and the successes (within 0.5 m and 2 deg)."""
    ground = GroundMap.from_points(points_map, config.ground)
    bounds, matcher = bound_grids(field, ground, config), ScanMatcher(field, config.matcher, config.model)
    seconds, successes = [], []
    for k in scans:
        result = global_search(field, ground, ds.scan(k), matcher, config, prior, bounds, name=ds.name(k))
        truth = ds.poses[k] if ds.poses is not None else None
        for line in candidate_table(k, result, truth):
            echo(line)
        seconds.append(result.seconds)
        if truth is not None and result.candidates:
            successes.append(result.accepted and within(truth, result.candidates[0].T_map_lidar, GLOBAL_SUCCESS_M,
                                                        GLOBAL_SUCCESS_DEG))
    if len(scans) > 1:
        echo(f"{len(scans)} scans: median {np.median(seconds):.2f} s, p95 {np.percentile(seconds, 95):.2f} s"
             + (f"; accepted within 0.5 m and 2 deg: {sum(successes)} of {len(scans)}" if ds.poses is not None
                else ""))
