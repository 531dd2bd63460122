"""`fieldloc bench`: the standard protocol of ../shared/data/kitti00-keyframes/README.md (P1, P1 --hard, P2),
fieldloc beside the peers, same map, same starts, same timing."""

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from tqdm import tqdm

from fieldloc.matching.cloud import write_pcd
from fieldloc.matching.config import Config
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.field import LikelihoodField
from fieldloc.matching.fieldcache import cache_path, generated_map_file
from fieldloc.matching.localizer import Localizer
from fieldloc.matching.matcher import ScanMatcher
from fieldloc.matching.odometry import KissOdometry
from fieldloc.matching.preprocess import clean_and_crop, voxel_points
from fieldloc.matching.se3 import inverse, pose_error, pose_from_xyzrpy, se3_log

from .dataset import Dataset, dataset_map, open_dataset
from .peers import make_peers

# the protocol's numbers (data README), not model parameters
CROP = (1.5, 80.0)  # m
MAP_VOXEL = 0.2  # m
SUCCESS_M, SUCCESS_DEG = 0.25, 1.0
DIVERGED_M = 1.0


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
    """A registration method as the bench drives it: preprocess a cropped scan, register from a start."""

    name: str
    preprocess: Callable
    register: Callable
    ms: list = field(default_factory=list)
    prep_ms: list = field(default_factory=list)

    def run(self, cropped: np.ndarray, T_init: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        query = self.preprocess(cropped)
        t1 = time.perf_counter()
        T = self.register(query, T_init)
        t2 = time.perf_counter()
        self.prep_ms.append((t1 - t0) * 1e3)
        self.ms.append((t2 - t1) * 1e3)
        return T


def _p1_scores(errors: dict[int, tuple[float, float]], ms: list[float], prep_ms: list[float]) -> dict:
    ok = {i: e for i, e in errors.items() if e[0] <= SUCCESS_M and e[1] <= SUCCESS_DEG}
    trans = [e[0] for e in ok.values()]
    rot = [e[1] for e in ok.values()]
    return {"success_rate": len(ok) / max(len(errors), 1),
            "median_trans_m": float(np.median(trans)) if trans else None,
            "median_rot_deg": float(np.median(rot)) if rot else None,
            "median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)),
            "median_prep_ms": float(np.median(prep_ms)),
            "failed": sorted(i for i in errors if i not in ok)}


def _p2_scores(errors: dict[int, tuple[float, float]], ms: list[float], step_ms: list[float]) -> dict:
    trans = np.array([e[0] for e in errors.values()])
    rot = np.array([e[1] for e in errors.values()])
    return {"ate_rmse_m": float(np.sqrt(np.mean(trans**2))), "max_err_m": float(trans.max()),
            "mean_rot_deg": float(rot.mean()), "diverged": bool(trans.max() > DIVERGED_M),
            "scans_over_1m": int((trans > DIVERGED_M).sum()),
            "median_ms": float(np.median(ms)), "median_step_ms": float(np.median(step_ms))}


def bench_map(ds: Dataset, progress: bool) -> tuple[np.ndarray, float, Path]:
    """The protocol's map (even scans, 1.5-80 m, 0.2 m voxels), built fresh and saved in the cache folder."""
    t0 = time.perf_counter()
    points = dataset_map(ds, range(0, len(ds), 2), MAP_VOXEL, *CROP, progress=progress)
    build_s = time.perf_counter() - t0
    path = generated_map_file("bench", ds.cache_key, len(ds), MAP_VOXEL, CROP)
    write_pcd(path, points)
    return points, build_s, path


def run_bench(dataset: str | Path, config: Config, hard: bool = False, limit: int | None = None, seed: int = 0,
              peer_names: list[str] | None = None, peer_p2: bool = True, progress: bool = True,
              threads: int = 2) -> dict:
    """Run P1 (or --hard) and P2 for fieldloc and the peers, every method's registration on `threads` threads
    (fieldloc's matcher.threads, the peers' own setting); returns the benchmark JSON (SPEC shape)."""
    config = config.model_copy(update={"matcher": config.matcher.model_copy(update={"threads": threads})})
    ds = open_dataset(dataset)
    if ds.poses is None:
        raise FieldlocError("POSES_MISSING", f"{ds.root}: bench needs poses.txt (ground truth)")
    queries_all = list(range(1, len(ds), 2))
    starts = dict(zip(queries_all, perturbations(len(queries_all), seed, hard)))
    queries = queries_all[:limit] if limit else queries_all
    scored = [i for i in queries if i not in ds.unscored]
    if not scored:
        raise FieldlocError("BENCH_EMPTY", f"{ds.root}: no scored query scans (limit {limit})")

    map_points, map_s, map_path = bench_map(ds, progress)
    t0 = time.perf_counter()
    field_ = LikelihoodField.build(map_points, config.field)
    field_s = time.perf_counter() - t0
    field_path = cache_path(map_path)
    field_.save(field_path)
    t0 = time.perf_counter()
    field_ = LikelihoodField.load(field_path)
    load_s = time.perf_counter() - t0

    matcher = ScanMatcher(field_, config.matcher, config.model)
    mc = config.matcher
    methods = [_Method("fieldloc", lambda p: voxel_points(p, mc.query_voxel, mc.query_point),
                       lambda q, T: matcher.match(q[0], T, q[1]).T_map_lidar)]
    peers, skipped = make_peers(peer_names, threads)
    for peer in peers:
        peer.prepare_map(map_points)
        methods.append(_Method(peer.name, peer.preprocess, peer.register))

    cropped = {i: clean_and_crop(ds.scan(i), *CROP, name=ds.name(i)).points for i in
               tqdm(queries, desc="reading scans", disable=not progress)}
    result = {"dataset": str(ds.root), "hard": hard, "threads": threads, "queries_scored": len(scored),
              "unscored": sorted(ds.unscored),
              "map": {"points": len(map_points), "build_s": map_s},
              "field": {"build_s": field_s, "bytes": field_.nbytes, "load_s": load_s},
              "methods": {}, "skipped": skipped}
    for m in methods:
        errors = {}
        for i in tqdm(queries, desc=f"P1 {m.name}", disable=not progress):
            T = m.run(cropped[i], ds.poses[i] @ starts[i])
            if i not in ds.unscored:
                errors[i] = pose_error(ds.poses[i], T)
        result["methods"][m.name] = {"p1": _p1_scores(errors, m.ms, m.prep_ms)}
    if not hard:
        _run_p2(ds, queries, cropped, field_, config, methods if peer_p2 else methods[:1], result, progress)
    return result


def _run_p2(ds, queries, cropped, field_, config, methods, result, progress) -> None:
    """P2: track the odd scans from the ground truth of the first, seeded by KISS-ICP odometry."""
    odometry = KissOdometry(config.odometry)
    odom, odom_ms = [], []
    for i in tqdm(queries, desc="P2 KISS-ICP", disable=not progress):
        t0 = time.perf_counter()
        odom.append(odometry.register(cropped[i]))
        odom_ms.append((time.perf_counter() - t0) * 1e3)
    for m in methods:
        errors, ms, step_ms, nees = {}, [], [], []
        if m.name == "fieldloc":
            localizer = Localizer(field_, config)
            localizer.reset(ds.poses[queries[0]])
            for i in tqdm(queries, desc="P2 fieldloc", disable=not progress):
                est = localizer.step(cropped[i], name=ds.name(i))
                ms.append(est.match_ms)
                step_ms.append(est.step_ms)
                if i not in ds.unscored:
                    errors[i] = pose_error(ds.poses[i], est.T_map_lidar)
                    e = se3_log(inverse(est.T_map_lidar) @ ds.poses[i])
                    nees.append(float(e @ np.linalg.solve(est.match.covariance, e)))
        else:
            T = ds.poses[queries[0]]
            for k, i in enumerate(tqdm(queries, desc=f"P2 {m.name}", disable=not progress)):
                T_pred = T if k == 0 else T @ inverse(odom[k - 1]) @ odom[k]
                T = m.run(cropped[i], T_pred)
                ms.append(m.ms[-1])
                step_ms.append(m.ms[-1] + m.prep_ms[-1] + odom_ms[k])
                if i not in ds.unscored:
                    errors[i] = pose_error(ds.poses[i], T)
        p2 = _p2_scores(errors, ms, step_ms)
        if nees:
            p2["nees_mean"] = float(np.mean(nees))
            p2["nees_median"] = float(np.median(nees))
        result["methods"][m.name]["p2"] = p2


def format_table(result: dict) -> str:
    """The benchmark as a plain-text table, one row per method."""
    head = (f"{'method':<12} {'P1 succ':>8} {'med m':>7} {'med deg':>8} {'med ms':>8} {'p95 ms':>8} {'prep ms':>8}"
            f" {'P2 ATE m':>9} {'P2 max m':>9} {'step ms':>8}")
    lines = [f"{result['dataset']}  hard={result['hard']}  scored={result['queries_scored']}  "
             f"map {result['map']['points']} pts ({result['map']['build_s']:.1f} s)  field "
             f"{result['field']['bytes'] / 1e6:.1f} MB, build {result['field']['build_s']:.1f} s, "
             f"load {result['field']['load_s']:.2f} s", head]
    fmt = lambda v, f: "-" if v is None else format(v, f)  # noqa: E731
    for name, m in result["methods"].items():
        p1, p2 = m["p1"], m.get("p2", {})
        lines.append(f"{name:<12} {p1['success_rate']:>8.1%} {fmt(p1['median_trans_m'], '7.3f')} "
                     f"{fmt(p1['median_rot_deg'], '8.2f')} {p1['median_ms']:>8.1f} {p1['p95_ms']:>8.1f} "
                     f"{p1['median_prep_ms']:>8.1f} {fmt(p2.get('ate_rmse_m'), '9.3f')} "
                     f"{fmt(p2.get('max_err_m'), '9.3f')} {fmt(p2.get('median_step_ms'), '8.1f')}")
    for name, reason in result.get("skipped", {}).items():
        lines.append(f"{name:<12} skipped: {reason}")
    return "\n".join(lines)
