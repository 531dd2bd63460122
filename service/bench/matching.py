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
from fieldloc.matching.odometry import KissOdometry, uncorrected
from fieldloc.matching.preprocess import clean_and_crop, voxel_points
from fieldloc.matching.se3 import inverse, pose_error, pose_from_xyzrpy, se3_log, so3_log
from fieldloc.service.bench.peers import make_peers
from fieldloc.service.datasets.kitti import Dataset, dataset_map, open_dataset
from fieldloc.service.datasets.simulate import simulated_arguments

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


def signed_error(T_gt: np.ndarray, T_est: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The estimate's signed error in the lidar frame of the ground truth: (R_gt^T (t_est - t_gt) in m, the rotation
    vector of R_gt^T R_est in degrees, about the ground truth's lidar x, y, z)."""
    R_gt = T_gt[:3, :3]
    return R_gt.T @ (T_est[:3, 3] - T_gt[:3, 3]), np.degrees(so3_log(R_gt.T @ T_est[:3, :3]))


def mean_signed_error(signed: list[tuple[np.ndarray, np.ndarray]]) -> tuple[list | None, list | None]:
    """([x, y, z] m, [rx, ry, rz] deg): the mean of signed_error over some scans; (None, None) for none."""
    if not signed:
        return None, None
    xyz = np.mean([s[0] for s in signed], axis=0)
    rot = np.mean([s[1] for s in signed], axis=0)
    return [float(v) for v in xyz], [float(v) for v in rot]


def groundtruth_covariance(gt_sigma: tuple[float, float] | None) -> np.ndarray:
    """The ground truth's noise (sigma_trans_m, sigma_rot_deg per axis, groundtruth.yaml) as a (6, 6) diagonal
    covariance in the tangent order (rx, ry, rz, x, y, z); zeros when the poses are exact (None)."""
    if gt_sigma is None:
        return np.zeros((6, 6))
    trans, rot_deg = gt_sigma
    return np.diag([np.radians(rot_deg) ** 2] * 3 + [trans**2] * 3)


def nees(T_est: np.ndarray, T_gt: np.ndarray, covariance: np.ndarray,
         gt_sigma: tuple[float, float] | None = None) -> float:
    """The 6-DoF NEES e^T (P + Q)^-1 e of e = Log(T_est^-1 T_gt) (right perturbation, (rx, ry, rz, x, y, z)), P the
    estimate's covariance, Q the ground truth's noise (groundtruth_covariance; zero for exact poses)."""
    e = se3_log(inverse(T_est) @ T_gt)
    return float(e @ np.linalg.solve(covariance + groundtruth_covariance(gt_sigma), e))


def _p1_scores(errors: dict[int, tuple[float, float]], ms: list[float], prep_ms: list[float],
               signed: dict[int, tuple[np.ndarray, np.ndarray]]) -> dict:
    """P1's figures. `mean_error_xyz_m` (and the extra `mean_error_rpy_deg`, rotation vector components in degrees)
    is the mean signed_error over the successful scans only (within 0.25 m and 1 deg): failures are in `failed`;
    None when none succeeded."""
    ok = {i: e for i, e in errors.items() if e[0] <= SUCCESS_M and e[1] <= SUCCESS_DEG}
    trans = [e[0] for e in ok.values()]
    rot = [e[1] for e in ok.values()]
    mean_xyz, mean_rot = mean_signed_error([signed[i] for i in ok])
    return {"success_rate": len(ok) / max(len(errors), 1),
            "median_trans_m": float(np.median(trans)) if trans else None,
            "median_rot_deg": float(np.median(rot)) if rot else None,
            "mean_error_xyz_m": mean_xyz, "mean_error_rpy_deg": mean_rot,
            "median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)),
            "median_prep_ms": float(np.median(prep_ms)),
            "failed": sorted(i for i in errors if i not in ok)}


def _p2_scores(errors: dict[int, tuple[float, float]], ms: list[float], step_ms: list[float],
               signed: dict[int, tuple[np.ndarray, np.ndarray]], nees_values: list[float] | None = None) -> dict:
    """P2's figures. `mean_error_xyz_m` (and the extra `mean_error_rpy_deg`) is the mean signed_error over every
    scored scan; `nees_mean` and `nees_median` (of `nees`, ground-truth noise included) only for a method that gives
    a covariance."""
    trans = np.array([e[0] for e in errors.values()])
    rot = np.array([e[1] for e in errors.values()])
    mean_xyz, mean_rot = mean_signed_error(list(signed.values()))
    out = {"ate_rmse_m": float(np.sqrt(np.mean(trans**2))), "max_err_m": float(trans.max()),
           "mean_rot_deg": float(rot.mean()), "diverged": bool(trans.max() > DIVERGED_M),
           "scans_over_1m": int((trans > DIVERGED_M).sum()),
           "mean_error_xyz_m": mean_xyz, "mean_error_rpy_deg": mean_rot,
           "median_ms": float(np.median(ms)), "median_step_ms": float(np.median(step_ms))}
    if nees_values:
        out["nees_mean"] = float(np.mean(nees_values))
        out["nees_median"] = float(np.median(nees_values))
    return out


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
    return _Method(name, lambda p: voxel_points(p, mc.query_voxel, mc.query_point),
                   lambda q, T: matcher.match(q[0], T, q[1]).T_map_lidar)


def _run_p1(m: _Method, ds: Dataset, queries: list[int], cropped: dict, starts: dict, progress: bool) -> dict:
    """P1 (or --hard: the starts say which) of one method: its figures (`_p1_scores`)."""
    errors, signed = {}, {}
    for i in tqdm(queries, desc=f"P1 {m.name}", disable=not progress):
        T = m.run(cropped[i], ds.poses[i] @ starts[i])
        if i not in ds.unscored:
            errors[i] = pose_error(ds.poses[i], T)
            signed[i] = signed_error(ds.poses[i], T)
    return _p1_scores(errors, m.ms, m.prep_ms, signed)


def run_bench(dataset: str | Path, config: Config, hard: bool = False, limit: int | None = None, seed: int = 0,
              peer_names: list[str] | None = None, peer_p2: bool = True, progress: bool = True,
              threads: int = 2, variants: dict[str, Config] | None = None) -> dict:
    """Run P1 (or --hard) and P2 for fieldloc and the peers, every method's registration on `threads` threads
    (fieldloc's matcher.threads, the peers' own setting); returns the benchmark JSON (SPEC shape). Keys beyond
    SPEC's: `threads`; `field.shapes` (map points by local shape: plane, line, point); top-level
    `groundtruth_sigma` {"trans_m", "rot_deg"} (the dataset's groundtruth.yaml, added
    to fieldloc's covariance for P2's NEES) or None for exact poses; in `p1` and `p2`, `mean_error_rpy_deg`
    beside `mean_error_xyz_m` (the rotation vector of R_gt^T R_est in degrees); `p2.scans_over_1m`,
    `p2.nees_median`; `simulated`, the arguments of the `fieldloc simulate` that wrote the dataset (or None).
    `variants` {name: config} are fieldloc with other models (learned, angle-dependent): run like fieldloc, on a
    field of their own when their field config differs, into a top-level `variants` object of the methods' shape."""
    def with_threads(c: Config) -> Config:
        return c.model_copy(update={"matcher": c.matcher.model_copy(update={"threads": threads})})

    config = with_threads(config)
    ds = open_dataset(dataset)
    if ds.poses is None:
        raise FieldlocError("POSES_MISSING", f"{ds.root}: bench needs poses.txt (ground truth)")
    queries_all = list(range(1, len(ds), 2))
    starts = dict(zip(queries_all, perturbations(len(queries_all), seed, hard)))
    queries = queries_all[:limit] if limit else queries_all
    scored = [i for i in queries if i not in ds.unscored]
    if not scored:
        raise FieldlocError("BENCH_EMPTY", f"{ds.root}: no scored query scans (limit {limit})")

    gt_sigma = getattr(ds, "gt_sigma", None)  # a bag has no groundtruth.yaml: exact poses
    map_points, map_s, map_path = bench_map(ds, progress)
    t0 = time.perf_counter()
    field_ = LikelihoodField.build(map_points, config.field)
    field_s = time.perf_counter() - t0
    field_path = cache_path(map_path)
    field_.save(field_path)
    t0 = time.perf_counter()
    field_ = LikelihoodField.load(field_path)
    load_s = time.perf_counter() - t0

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
        _run_p2(ds, queries, cropped, field_, config, methods if peer_p2 else methods[:1], result, progress, gt_sigma)
    if variants:
        result["variants"] = {}
    for name, variant in (variants or {}).items():
        variant = with_threads(variant)
        vfield = field_ if variant.field == config.field else LikelihoodField.build(map_points, variant.field)
        entry = {"p1": _run_p1(_fieldloc_method(name, vfield, variant), ds, queries, cropped, starts, progress)}
        if not hard:
            entry["p2"] = _p2_fieldloc(ds, queries, cropped, vfield, variant, progress, gt_sigma, name)
        result["variants"][name] = entry
    return result


def _p2_fieldloc(ds, queries, cropped, field_, config, progress, gt_sigma, name="fieldloc") -> dict:
    """P2 of fieldloc's Localizer (its own KISS-ICP seed) with `config`: its figures (`_p2_scores`)."""
    errors, signed, ms, step_ms, nees_values = {}, {}, [], [], []
    localizer = Localizer(field_, config)
    localizer.reset(ds.poses[queries[0]])
    for i in tqdm(queries, desc=f"P2 {name}", disable=not progress):
        est = localizer.step(cropped[i], name=ds.name(i))
        ms.append(est.match_ms)
        step_ms.append(est.step_ms)
        if i not in ds.unscored:
            errors[i] = pose_error(ds.poses[i], est.T_map_lidar)
            signed[i] = signed_error(ds.poses[i], est.T_map_lidar)
            nees_values.append(nees(est.T_map_lidar, ds.poses[i], est.match.covariance, gt_sigma))
    return _p2_scores(errors, ms, step_ms, signed, nees_values)


def _run_p2(ds, queries, cropped, field_, config, methods, result, progress, gt_sigma=None) -> None:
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
            result["methods"][m.name]["p2"] = _p2_fieldloc(ds, queries, cropped, field_, config, progress, gt_sigma)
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
        result["methods"][m.name]["p2"] = _p2_scores(errors, ms, step_ms, signed)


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
