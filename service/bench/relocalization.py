"""`fieldloc bench-global`: global localisation and kidnap recovery on a dataset with ground truth, the map from its
even scans (the bench protocol's map). (a) every 5th odd scan with no prior: the branch-and-bound search on that
scan alone, and MCL started over the whole map there and fed the odd scans that follow (wrapping at the end);
(b) P2 tracking of the odd scans with three kidnaps: at a quarter, a half and three quarters of the stream it
continues from the odd scan nearest to KIDNAP_M from the current one's ground truth."""

import time

import numpy as np
from tqdm import tqdm

from fieldloc.landmarks.fused import make_tracker
from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.field import LikelihoodField
from fieldloc.matching.ground import GroundMap
from fieldloc.matching.matcher import ScanMatcher
from fieldloc.matching.preprocess import clean_and_crop
from fieldloc.matching.search import bound_grids, global_search
from fieldloc.matching.states import State
from fieldloc.service.bench.matching import CROP, bench_map
from fieldloc.service.config import Config
from fieldloc.service.datasets.kitti import open_dataset
from fieldloc.service.datasets.simulate import simulated_arguments
from fieldloc.service.offline.metrics import GLOBAL_SUCCESS_DEG, GLOBAL_SUCCESS_M, within, wrong
from fieldloc.service.offline.pipeline import Progress, Scan, run

KIDNAP_M = 100.0  # m, the kidnap's jump (the issue: 50-200 m)
MCL_MAX_SCANS = 40  # an MCL start not confirmed within this many scans has failed


def kidnap_stream(positions: np.ndarray) -> tuple[list[int], list[int]]:
    """(stream, kidnaps): indices into the odd scans' positions (n, 3) in the order fed, and the stream positions
    where a kidnap lands. Four quarters: each kidnap continues from the scan nearest to KIDNAP_M away, onwards, or
    backwards where the drive ends before the quarter does."""
    n = len(positions)
    stream, kidnaps, k = [], [], 0
    for quarter in range(4):
        length = n // 4 if quarter < 3 else n - 3 * (n // 4)
        step = 1 if k + length <= n else -1  # near the end of the drive, it drives back
        stream += [k + step * j for j in range(length)]
        if quarter < 3:
            here = positions[stream[-1]]
            d = np.linalg.norm(positions - here, axis=1)
            k = int(np.argmin(np.abs(d - KIDNAP_M)))
            if not 50.0 <= d[k] <= 200.0:
                raise FieldlocError(Code.BENCH_GLOBAL_SMALL, f"no scan 50-200 m from scan position {stream[-1]} "
                                                          f"(the nearest to {KIDNAP_M:.0f} m is {d[k]:.0f} m away)")
            kidnaps.append(len(stream))
    return stream, kidnaps


def _success(T_gt: np.ndarray, T: np.ndarray | None) -> bool:
    return within(T_gt, T, GLOBAL_SUCCESS_M, GLOBAL_SUCCESS_DEG)


def run_mcl(ds, odd: list[int], scans: dict, field_: LikelihoodField, ground: GroundMap, config: Config,
            starts: list[int], progress: bool) -> dict:
    """MCL alone (no branch and bound) from particles over the whole map at each start, fed the odd scans from
    there on (wrapping) through the recovery state machine: scans until TRACKING (its candidate confirmed), and
    whether that pose is right."""
    config = config.model_copy(update={"recovery": config.recovery.model_copy(update={"search": False})})
    outcomes, counts, per_start = [], [], []
    for s in tqdm(starts, desc="MCL", disable=not progress):
        first = odd.index(s)
        stream = (Scan(i, scans[i], ds.name(i)) for i in (odd[(first + k) % len(odd)] for k in range(MCL_MAX_SCANS)))
        steps = run(make_tracker(field_, config, ground), stream, until=lambda step: step.state == State.TRACKING)
        last = steps[-1]
        done = None
        if last.state == State.TRACKING:
            done = (len(steps), _success(ds.poses[last.scan.index], last.estimate.T_map_lidar))
        outcomes.append(done is not None and done[1])
        if done is not None:
            counts.append(done[0])
        per_start.append({"scan": s, "scans": None if done is None else done[0], "success": outcomes[-1]})
    return {"success_rate": float(np.mean(outcomes)), "median_scans": float(np.median(counts)) if counts else None,
            "confirmed": len(counts), "starts": len(starts), "per_start": per_start}


def run_kidnap(ds, odd: list[int], scans: dict, field_: LikelihoodField, ground: GroundMap, config: Config,
               stream: list[int], kidnaps: list[int], progress: bool) -> dict:
    """Track the kidnap stream from the ground truth of its first scan: per kidnap the scans and seconds until the
    state is TRACKING again within GLOBAL_SUCCESS_M / GLOBAL_SUCCESS_DEG, and every TRACKING pose farther off than
    WRONG_M / WRONG_DEG over the whole stream (false tracking); `stream` and `kidnaps` from `kidnap_stream`."""
    tracker = make_tracker(field_, config, ground)
    tracker.reset(ds.poses[odd[stream[0]]])
    gap = float(np.median(np.diff(ds.times[odd]))) if ds.times is not None else 0.1
    steps = run(tracker, (Scan(odd[p], scans[odd[p]], ds.name(odd[p]), k * gap) for k, p in enumerate(stream)),
                [Progress(len(stream), "kidnap", disable=not progress)])
    states = [s.state for s in steps]
    seconds = [s.seconds for s in steps]
    right = [s.estimate is not None and _success(ds.poses[s.scan.index], s.estimate.T_map_lidar) for s in steps]
    false_tracking = sum(s.state == State.TRACKING and s.estimate is not None
                         and wrong(ds.poses[s.scan.index], s.estimate.T_map_lidar) for s in steps)
    recover_scans, recover_s = [], []
    for j, start in enumerate(kidnaps):
        end = kidnaps[j + 1] if j + 1 < len(kidnaps) else len(stream)
        back = [k for k in range(start, end) if states[k] == State.TRACKING and right[k]]
        if back:
            recover_scans.append(back[0] - start + 1)
            recover_s.append(float(sum(seconds[start:back[0] + 1])))
    return {"recovered": len(recover_scans), "kidnaps": len(kidnaps),
            "median_scans_to_recover": float(np.median(recover_scans)) if recover_scans else None,
            "median_s_to_recover": float(np.median(recover_s)) if recover_s else None,
            "scans_to_recover": recover_scans, "false_tracking": false_tracking,
            "transitions": [[t.before, t.after, t.reason] for t in tracker.transitions]}


def run_bnb(ds, scans: dict, field_: LikelihoodField, ground: GroundMap, config: Config, starts: list[int],
            progress: bool) -> dict:
    """The branch-and-bound search on each start's scan alone: accepted within GLOBAL_SUCCESS_M / GLOBAL_SUCCESS_DEG, seconds a
    search (the bound grids, built once for the map, apart: `bounds_s`)."""
    matcher = ScanMatcher(field_, config.matcher, config.model)
    t0 = time.perf_counter()
    bounds = bound_grids(field_, ground, config)
    bounds_s = time.perf_counter() - t0
    ok, secs, per_start = [], [], []
    for s in tqdm(starts, desc="branch and bound", disable=not progress):
        result = global_search(field_, ground, scans[s], matcher, config, None, bounds, ds.name(s))
        secs.append(result.seconds)
        ok.append(result.accepted and _success(ds.poses[s], result.candidates[0].T_map_lidar))
        per_start.append({"scan": s, "seconds": result.seconds, "accepted": result.accepted, "success": ok[-1],
                          "reason": result.reason})
    return {"success_rate": float(np.mean(ok)), "median_s": float(np.median(secs)),
            "p95_s": float(np.percentile(secs, 95)), "bounds_s": bounds_s, "per_start": per_start}


def run_bench_global(dataset, config: Config, progress: bool = True, limit: int | None = None) -> dict:
    """The bench-global JSON (SPEC shape, plus `dataset`, `starts`, `simulated`, per-start and per-kidnap
    figures)."""
    ds = open_dataset(dataset)
    if ds.poses is None:
        raise FieldlocError(Code.POSES_MISSING, f"{ds.root}: bench-global needs poses.txt (ground truth)")
    odd = list(range(1, len(ds), 2))
    stream, kidnaps = kidnap_stream(np.array([ds.poses[i][:3, 3] for i in odd]))  # too small: fails before the work
    starts = odd[::5][:limit] if limit else odd[::5]
    map_points, _, _ = bench_map(ds, progress)
    field_ = LikelihoodField.build(map_points, config.field)
    ground = GroundMap.from_points(map_points, config.ground)
    scans = {i: clean_and_crop(ds.scan(i), *CROP, name=ds.name(i)).points
             for i in tqdm(odd, desc="reading scans", disable=not progress)}
    result = {"dataset": str(ds.root), "simulated": simulated_arguments(ds.root), "starts": starts,
              "global": {"bnb": run_bnb(ds, scans, field_, ground, config, starts, progress),
                         "mcl": run_mcl(ds, odd, scans, field_, ground, config, starts, progress)},
              "kidnap": run_kidnap(ds, odd, scans, field_, ground, config, stream, kidnaps, progress)}
    return result


def format_table(result: dict) -> str:
    g, k = result["global"], result["kidnap"]
    lines = ["| part | figure |", "| --- | --- |"]
    if "bnb" in g:
        b = g["bnb"]
        lines.append(f"| branch and bound, no prior | {b['success_rate']:.0%} of {len(result['starts'])} scans, "
                     f"median {b['median_s']:.2f} s, p95 {b['p95_s']:.2f} s |")
    m = g["mcl"]
    med = "-" if m["median_scans"] is None else f"{m['median_scans']:.0f}"
    lines.append(f"| MCL over the whole map | {m['success_rate']:.0%} of {m['starts']} starts, median {med} scans |")
    med = "-" if k["median_scans_to_recover"] is None else f"{k['median_scans_to_recover']:.0f}"
    lines.append(f"| kidnap | {k['recovered']} of {k['kidnaps']} recovered, median {med} scans, "
                 f"{k['false_tracking']} wrong poses as TRACKING |")
    return "\n".join(lines)
