"""`fieldloc demo`: map, field and localisation end to end, on a simulated street or a real KITTI-like folder."""

import time
from pathlib import Path
from typing import Callable

import numpy as np

from fieldloc.matching.cloud import write_pcd
from fieldloc.matching.config import Config
from fieldloc.matching.field import LikelihoodField
from fieldloc.matching.fieldcache import generated_map_file, load_field
from fieldloc.matching.localizer import Localizer
from fieldloc.matching.maps import merge_scans
from fieldloc.matching.se3 import pose_error

from .dataset import dataset_map, open_dataset


def _synthetic(config: Config, n_scans: int, echo: Callable):
    from .synthetic import simulate_dataset

    t0 = time.perf_counter()
    scans, poses = simulate_dataset(n_scans, seed=0)
    echo(f"simulated {len(scans)} scans of a 64-beam lidar along a synthetic street in {time.perf_counter() - t0:.1f} s")
    map_points = merge_scans(zip(scans[0::2], poses[0::2]), config.map.voxel, config.preprocess.min_range,
                             config.preprocess.max_range)
    t0 = time.perf_counter()
    field = LikelihoodField.build(map_points, config.field)
    echo(f"map of the even scans: {len(map_points)} points; field built in {time.perf_counter() - t0:.1f} s, "
         f"{field.nbytes / 1e6:.1f} MB")
    return field, [(f"sim{i:03d}", scans[i], poses[i]) for i in range(1, len(scans), 2)]


def _dataset(config: Config, root: Path, echo: Callable):
    ds = open_dataset(root)
    pre = config.preprocess
    map_path = generated_map_file("demo", ds.root.resolve(), len(ds), config.map.voxel, pre.min_range, pre.max_range)
    if not map_path.is_file():
        write_pcd(map_path, dataset_map(ds, range(0, len(ds), 2), config.map.voxel, pre.min_range, pre.max_range))
    field, info = load_field(map_path, config.field)
    echo(f"map {map_path} ({'cached' if info['cached'] else 'built'}); field "
         f"{'loaded' if info['cached'] else 'built'} in {info['seconds']:.1f} s, {field.nbytes / 1e6:.1f} MB")
    queries = [i for i in range(1, len(ds), 2)]
    return field, ((ds.scan_files[i].name, ds.scan(i), ds.poses[i]) for i in queries)


def run_demo(config: Config, dataset: Path | None, n_scans: int, echo: Callable) -> dict:
    """Localise the odd scans against the map of the even ones, from the first one's ground truth; print errors."""
    field, queries = _synthetic(config, n_scans, echo) if dataset is None else _dataset(config, dataset, echo)
    localizer = Localizer(field, config)
    errors, step_ms = [], []
    echo(f"{'scan':<12} {'err m':>7} {'err deg':>8} {'inliers':>8} {'step ms':>8} state")
    for k, (name, points, T_gt) in enumerate(queries):
        if k == 0:
            localizer.reset(T_gt)
        est = localizer.step(points, name=name)
        e = pose_error(T_gt, est.T_map_lidar)
        errors.append(e)
        step_ms.append(est.step_ms)
        echo(f"{name:<12} {e[0]:>7.3f} {e[1]:>8.2f} {est.match.inlier_fraction:>8.1%} {est.step_ms:>8.1f} {est.state}")
    e = np.array(errors)
    summary = {"scans": len(e), "ate_rmse_m": float(np.sqrt(np.mean(e[:, 0] ** 2))), "max_err_m": float(e[:, 0].max()),
               "mean_rot_deg": float(e[:, 1].mean()), "median_step_ms": float(np.median(step_ms))}
    echo(f"summary: {summary['scans']} scans, ATE RMSE {summary['ate_rmse_m']:.3f} m, max {summary['max_err_m']:.3f} m, "
         f"mean rotation error {summary['mean_rot_deg']:.2f} deg, median step {summary['median_step_ms']:.1f} ms")
    return summary
