"""`fieldloc bench`: the standard protocol of ../shared/data/kitti00-keyframes/README.md (P1, P1 --hard, P2),
fieldloc beside the peers, same map, same starts, same timing."""

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from tqdm import tqdm

from fieldloc.matching.cloud import write_pcd
from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.field import LikelihoodField
from fieldloc.matching.fieldcache import cache_path, generated_map_file
from fieldloc.matching.matcher import ScanMatcher
from fieldloc.matching.odometry import KissOdometry, uncorrected
from fieldloc.matching.preprocess import clean_and_crop, query_points
from fieldloc.matching.se3 import inverse, pose_error, pose_from_xyzrpy
from fieldloc.service.bench.peers import make_peers
from fieldloc.service.config import Config
from fieldloc.service.datasets.kitti import Dataset, dataset_map, open_dataset
from fieldloc.service.datasets.simulate import simulated_arguments
from fieldloc.service.offline.metrics import (  # noqa: F401 (report.py's)
    DIVERGED_M,
    SUCCESS_DEG,
    SUCCESS_M,
    nees,
    p1_scores,
    p2_scores,
    signed_error,
)
from fieldloc.service.offline.pipeline import Progress, Scan, offline_tracker, run, trajectory

# the protocol's numbers (data README), not model parameters
CROP = (1.5, 80.0)  # m
MAP_VOXEL = 0.2  # m


def perturbations(n_queries: int, seed: int = 0, hard: bool = False) -> list[np.ndarray]:
    """The protocol's start offsets D (start = T_gt @ D), one per odd scan in order; --hard is 4x x, y and yaw."""
    rng = np.random.default_rng(seed)
    k = 4.0 if hard else 1.0
    out = []
    for _ in range(n_queries):
        roll, pitch = rng.uniform(np.radians(-1), np.radians(1), 2)
        yaw = rng.uniform(np.radians(-5 * k), np.radians(5 * k))
        x, y = rng.uniform(-k, k, 2)
        z = rng.uniform(-0.2, 0.2)
        out.append(pose_from_xyzrpy(x, y, z, roll, pitch, yaw))
    return out


@dataclass
class _Method:
    """A registration method as the bench drives it: preprocess a cropped scan, register from a start. `register`
    returns T_map_lidar, or (T_map_lidar, fell back) for fieldloc (its matcher kept a coarser level's result)."""

    name: str
    preprocess: Callable
    register: Callable
    ms: list = field(default_factory=list)
    prep_ms: list = field(default_factory=list)
    fallbacks: int | None = None  # fieldloc's: matches that kept a coarser level's result

    def run(self, cropped: np.ndarray, T_init: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        query = self.preprocess(cropped)
        t1 = time.perf_counter()
        T = self.register(query, T_init)
        t2 = time.perf_counter()
        if isinstance(T, tuple):
            T, fell_back = T
            self.fallbacks = (self.fallbacks or 0) + fell_back
        self.prep_ms.append((t1 - t0) * 1e3)
        self.ms.append((t2 - t1) * 1e3)
        return T


def bench_map(ds: Dataset, progress: bool) -> tuple[np.ndarray, float, Path]:
    """The protocol's map (even scans, 1.5-80 m, 0.2 m voxels), built fresh and saved in the cache folder."""
    t0 = time.perf_counter()
    points = dataset_map(ds, range(0, len(ds), 2), MAP_VOXEL, *CROP, progress=progress)
    build_s = time.perf_counter() - t0
    path = generated_map_file("bench", ds.cache_key, len(ds), MAP_VOXEL, CROP)
    write_pcd(path, points)
    return points, build_s, path


def _fieldloc_method(name: str, field_: LikelihoodField, config: Config) -> _Method:
    """fieldloc's matcher as the bench drives it: the scan voxelised as the config says, then matched."""
    matcher, mc = ScanMatcher(field_, config.matcher, config.model), config.matcher
    def register(q, T):
        m = matcher.match(q[0], T, q[1])
        return m.T_map_lidar, m.fallback

    return _Method(name, lambda p: query_points(p, mc), register)


def _run_p1(m: _Method, ds: Dataset, queries: list[int], cropped: dict, starts: dict, progress: bool) -> dict:
    """P1 (or --hard: the starts say which) of one method: its figures (`p1_scores`)."""
    errors, signed = {}, {}
    for i in tqdm(queries, desc=f"P1 {m.name}", disable=not progress):
        T = m.run(cropped[i], ds.poses[i] @ starts[i])
        if i not in ds.unscored:
            errors[i] = pose_error(ds.poses[i], T)
            signed[i] = signed_error(ds.poses[i], T)
    scores = p1_scores(errors, m.ms, m.prep_ms, signed)
    return scores if m.fallbacks is None else scores | {"fallbacks": m.fallbacks}


def _bench_field(map_points: np.ndarray, map_path: Path, config: Config) -> tuple[LikelihoodField, float, float]:
    """(the field, its build s, its load s): built fresh, saved beside the map's cache file, loaded back."""
    t0 = time.perf_counter()
    field_ = LikelihoodField.build(map_points, config.field)
    field_s = time.perf_counter() - t0
    field_path = cache_path(map_path)
    field_.save(field_path)
    t0 = time.perf_counter()
    field_ = LikelihoodField.load(field_path)
    return field_, field_s, time.perf_counter() - t0


def run_bench(dataset: str | Path, config: Config, hard: bool = False, limit: int | None = None, seed: int = 0,
              peer_names: list[str] | None = None, peer_p2: bool = True, progress: bool = True,
              threads: int = 2, variants: dict[str, Config] | None = None) -> dict:
    """Run P1 (or --hard) and P2 for fieldloc and the peers, every method's registration on `threads` threads
    (fieldloc's matcher.threads, the peers' own setting); returns the benchmark JSON (SPEC shape). Keys beyond
    SPEC's: `threads`; `field.shapes` (map points by local shape: plane, line, point); top-level
    `groundtruth_sigma` {"trans_m", "rot_deg"} (the dataset's groundtruth.yaml, added
    to fieldloc's covariance for P2's NEES) or None for exact poses; in `p1` and `p2`, `mean_error_rpy_deg`
    beside `mean_error_xyz_m` (the rotation vector of R_gt^T R_est in degrees); `p2.scans_over_1m`,
    `p2.nees_median`, fieldloc's `p2.scans_without_pose` and `p1.fallbacks`; `simulated`, the arguments of the
    `fieldloc simulate` that wrote the dataset (or None). `variants` {name: config} are fieldloc with other models
    (learned, angle-dependent): run like fieldloc, on a field of their own when their field config differs, into a
    top-level `variants` object of the methods' shape."""
    config = _with_threads(config, threads)
    ds = open_dataset(dataset)
    if ds.poses is None:
        raise FieldlocError(Code.POSES_MISSING, f"{ds.root}: bench needs poses.txt (ground truth)")
    queries_all = list(range(1, len(ds), 2))
    starts = dict(zip(queries_all, perturbations(len(queries_all), seed, hard)))
    queries = queries_all[:limit] if limit else queries_all
    scored = [i for i in queries if i not in ds.unscored]
    if not scored:
        raise FieldlocError(Code.BENCH_EMPTY, f"{ds.root}: no scored query scans (limit {limit})")

    gt_sigma = getattr(ds, "gt_sigma", None)  # a bag has no groundtruth.yaml: exact poses
    map_points, map_s, map_path = bench_map(ds, progress)
    field_, field_s, load_s = _bench_field(map_points, map_path, config)
    methods = [_fieldloc_method("fieldloc", field_, config)]
    peers, skipped = make_peers(peer_names, threads)
    for peer in peers:
        peer.prepare_map(map_points)
        methods.append(_Method(peer.name, peer.preprocess, peer.register))

    cropped = {i: clean_and_crop(ds.scan(i), *CROP, name=ds.name(i)).points for i in
               tqdm(queries, desc="reading scans", disable=not progress)}
    result = {"dataset": str(ds.root), "hard": hard, "threads": threads, "queries_scored": len(scored),
              "unscored": sorted(ds.unscored),
              "map": {"points": len(map_points), "build_s": map_s},
              "field": {"build_s": field_s, "bytes": field_.nbytes, "load_s": load_s, "shapes": field_.shapes},
              "groundtruth_sigma": None if gt_sigma is None else {"trans_m": gt_sigma[0], "rot_deg": gt_sigma[1]},
              "simulated": simulated_arguments(ds.root), "methods": {}, "skipped": skipped}
    for m in methods:
        result["methods"][m.name] = {"p1": _run_p1(m, ds, queries, cropped, starts, progress)}
    if not hard:
        _run_p2(ds, queries, cropped, (field_, map_points), config, methods if peer_p2 else methods[:1], result,
                progress, gt_sigma)
    if variants:
        result["variants"] = _run_variants(variants, threads, ds, queries, cropped, starts, (field_, map_points),
                                           config, hard, progress, gt_sigma)
    return result


def _with_threads(config: Config, threads: int) -> Config:
    """`config` with the matcher on `threads` threads."""
    return config.model_copy(update={"matcher": config.matcher.model_copy(update={"threads": threads})})


def _run_variants(variants: dict[str, Config], threads: int, ds, queries, cropped, starts, field_map, config,
                  hard, progress, gt_sigma) -> dict:
    """Each variant's P1 (and P2 unless `hard`), on the bench's field when its field config is the bench's."""
    field_, map_points = field_map
    out = {}
    for name, variant in variants.items():
        variant = _with_threads(variant, threads)
        vfield = field_ if variant.field == config.field else LikelihoodField.build(map_points, variant.field)
        entry = {"p1": _run_p1(_fieldloc_method(name, vfield, variant), ds, queries, cropped, starts, progress)}
        if not hard:
            entry["p2"] = _p2_fieldloc(ds, queries, cropped, (vfield, map_points), variant, progress, gt_sigma, name)
        out[name] = entry
    return out


def _p2_fieldloc(ds, queries, cropped, field_map, config, progress, gt_sigma, name="fieldloc") -> dict:
    """P2 of fieldloc's tracker as the service runs it (its own KISS-ICP seed, the recovery state machine
    relocalising on the map's ground) with `config`: its figures (`p2_scores`), and `scans_without_pose` (scans
    relocalising without a candidate, scored at the pose held before them)."""
    field_, map_points = field_map
    T0 = ds.poses[queries[0]]
    tracker = offline_tracker(field_, map_points, config)
    tracker.reset(T0)
    steps = run(tracker, (Scan(i, cropped[i], ds.name(i)) for i in queries),
                [Progress(len(queries), f"P2 {name}", disable=not progress)])
    errors, signed, ms, step_ms, nees_values = {}, {}, [], [], []
    for step, T in zip(steps, trajectory(steps, T0)):
        i, est = step.scan.index, step.estimate
        if est is not None:
            ms.append(est.match_ms)
            step_ms.append(est.step_ms)
        if i not in ds.unscored:
            errors[i] = pose_error(ds.poses[i], T)
            signed[i] = signed_error(ds.poses[i], T)
            if est is not None:
                nees_values.append(nees(T, ds.poses[i], est.match.covariance, gt_sigma))
    return p2_scores(errors, ms, step_ms, signed, nees_values) | {
        "scans_without_pose": sum(s.estimate is None for s in steps)}


def _run_p2(ds, queries, cropped, field_map, config, methods, result, progress, gt_sigma=None) -> None:
    """P2: track the odd scans from the ground truth of the first, seeded by KISS-ICP odometry; fieldloc's NEES with
    the ground truth's noise `gt_sigma` (sigma_trans_m, sigma_rot_deg) added to its covariance."""
    odometry = KissOdometry(uncorrected(config.odometry))  # the peers' seed: KISS-ICP converged, as it runs alone
    odom, odom_ms = [], []
    for i in tqdm(queries, desc="P2 KISS-ICP", disable=not progress):
        t0 = time.perf_counter()
        odom.append(odometry.register(cropped[i]))
        odom_ms.append((time.perf_counter() - t0) * 1e3)
    for m in methods:
        if m.name == "fieldloc":
            result["methods"][m.name]["p2"] = _p2_fieldloc(ds, queries, cropped, field_map, config, progress, gt_sigma)
            continue
        errors, signed, ms, step_ms = {}, {}, [], []
        T = ds.poses[queries[0]]
        for k, i in enumerate(tqdm(queries, desc=f"P2 {m.name}", disable=not progress)):
            T_pred = T if k == 0 else T @ inverse(odom[k - 1]) @ odom[k]
            T = m.run(cropped[i], T_pred)
            ms.append(m.ms[-1])
            step_ms.append(m.ms[-1] + m.prep_ms[-1] + odom_ms[k])
            if i not in ds.unscored:
                errors[i] = pose_error(ds.poses[i], T)
                signed[i] = signed_error(ds.poses[i], T)
        result["methods"][m.name]["p2"] = p2_scores(errors, ms, step_ms, signed)


def format_table(result: dict) -> str:
    """The benchmark as a plain-text table, one row per method (P2 NEES mean where the method gives a covariance),
    then each method's mean signed lidar-frame error (P1 over its successes, P2 over every scored scan)."""
    head = (f"{'method':<12} {'P1 succ':>8} {'med m':>7} {'med deg':>8} {'med ms':>8} {'p95 ms':>8} {'prep ms':>8}"
            f" {'P2 ATE m':>9} {'P2 max m':>9} {'step ms':>8} {'P2 NEES':>8}")
    lines = [f"{result['dataset']}  hard={result['hard']}  scored={result['queries_scored']}  "
             f"map {result['map']['points']} pts ({result['map']['build_s']:.1f} s)  field "
             f"{result['field']['bytes'] / 1e6:.1f} MB, build {result['field']['build_s']:.1f} s, "
             f"load {result['field']['load_s']:.2f} s", head]
    fmt = lambda v, f: "-" if v is None else format(v, f)  # noqa: E731
    rows = list(result["methods"].items()) + list(result.get("variants", {}).items())
    for name, m in rows:
        p1, p2 = m["p1"], m.get("p2", {})
        lines.append(f"{name:<12} {p1['success_rate']:>8.1%} {fmt(p1['median_trans_m'], '7.3f')} "
                     f"{fmt(p1['median_rot_deg'], '8.2f')} {p1['median_ms']:>8.1f} {p1['p95_ms']:>8.1f} "
                     f"{p1['median_prep_ms']:>8.1f} {fmt(p2.get('ate_rmse_m'), '9.3f')} "
                     f"{fmt(p2.get('max_err_m'), '9.3f')} {fmt(p2.get('median_step_ms'), '8.1f')} "
                     f"{fmt(p2.get('nees_mean'), '8.2f')}")
    xyz = lambda v: "-" if v is None else "[" + ", ".join(f"{round(c, 3) + 0.0:+.3f}" for c in v) + "]"  # noqa: E731
    for name, m in rows:
        p1, p2 = m["p1"], m.get("p2", {})
        line = f"{name:<12} mean lidar-frame error m: P1 {xyz(p1.get('mean_error_xyz_m'))}"
        if p2:
            line += f"  P2 {xyz(p2.get('mean_error_xyz_m'))}"
        lines.append(line)
    gt = result.get("groundtruth_sigma")
    if gt is not None:
        lines.append(f"NEES with the ground truth's noise added: {gt['trans_m']} m, {gt['rot_deg']} deg per axis")
    for name, reason in result.get("skipped", {}).items():
        lines.append(f"{name:<12} skipped: {reason}")
    return "\n".join(lines)
