"""`fieldloc calibrate`: every motion and sighting-noise parameter fitted on an MRCLAM log's robots (motion); the
beam and endpoint sensor models fitted on scans with known poses (sensor)."""

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from fieldloc.landmarks.calibration import fit_velocity_alphas
from fieldloc.matching.beam import expected_ranges
from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.field import FieldGrid
from fieldloc.matching.fieldcache import load_field
from fieldloc.matching.learn import (
    BEAM_KEYS,
    beam_mean_log_likelihood,
    bin_index,
    endpoint_config_weights,
    endpoint_fit_weights,
    endpoint_mean_log_likelihood,
    learn_endpoint_parameters,
    learn_intrinsic_parameters,
    merge_sparse_bins,
)
from fieldloc.matching.preprocess import clean_and_crop
from fieldloc.service.bench.landmarks import fit_leave_one_out
from fieldloc.service.config import Config
from fieldloc.service.datasets.kitti import open_dataset
from fieldloc.service.datasets.mrclam import motion_windows, open_mrclam


def calibrate_mrclam(root: Path, exclude: int | None, config: Config) -> Config:
    """config with the fits on all robots of the log but `exclude` (None: all): command scales, odometry alphas
    and floors, sighting noise (fit_leave_one_out) and the velocity model's alpha1-6 on 1 s windows."""
    log = open_mrclam(root)
    fitted = fit_leave_one_out(log, -1 if exclude is None else exclude, config)
    scale = tuple(fitted.motion.velocity_scale)
    windows = [motion_windows(log.robots[n], scale=scale) for n in log.robots if n != exclude]
    v, w, dt, gt_prev, gt = (np.concatenate([getattr(x, k) for x in windows]) for k in ("v", "w", "dt", "gt_prev", "gt"))
    alpha = fit_velocity_alphas(v, w, dt, gt_prev, gt)
    return fitted.model_copy(update={"motion": fitted.motion.model_copy(update={"velocity_alpha": alpha.tolist()})})


# --- `fieldloc calibrate sensor`: the beam and endpoint models learned from scans with known poses --------------

ANGLE_EDGES = (0.0, 15.0, 30.0, 45.0, 60.0, 75.0, 90.0)  # deg, the angle-of-incidence bins of --by-angle


@dataclass
class SensorSamples:
    """Beams of scans at their known poses: measured range r and expected range z_star (N,) m, the endpoint's
    distance d to the map (N,) m, and the beam's angle of incidence at the ray-cast hit (N,) deg (NaN for no hit),
    the bins' covariate for both models: it does not depend on the measured range."""

    r: np.ndarray
    z_star: np.ndarray
    d: np.ndarray
    angle: np.ndarray


def parse_scan_range(text: str, n_scans: int) -> list[int]:
    """'A-B' as the odd scans from A to B (both included), each within the dataset's n_scans."""
    try:
        a, b = (int(v) for v in text.split("-"))
    except ValueError:
        raise FieldlocError(Code.CALIBRATION_SCANS, f"scan range {text!r}: expected A-B, e.g. 1-99") from None
    scans = [i for i in range(a, b + 1) if i % 2 == 1]
    if not scans or scans[0] < 0 or scans[-1] >= n_scans:
        raise FieldlocError(Code.CALIBRATION_SCANS, f"scan range {text!r}: no odd scans within 0-{n_scans - 1}")
    return scans


def sensor_samples(ds, scans: list[int], grid: FieldGrid, config: Config, beams: int,
                   progress: bool = True) -> SensorSamples:
    """`beams` beams drawn at random (seeded by the scan index) from each cropped scan, at its ground-truth pose,
    against the field's finest level `grid`."""
    parts = []
    for i in tqdm(scans, desc="sampling beams", disable=not progress):
        points = clean_and_crop(ds.scan(i), config.preprocess.min_range, config.preprocess.max_range,
                                name=ds.name(i)).points.astype(np.float64)
        points = points[np.random.default_rng(i).permutation(len(points))[:beams]]
        T = ds.poses[i]
        z_star, cos = expected_ranges(points, T, grid, config.beam.max_range, config.beam.hit_threshold)
        hit = z_star[0] < config.beam.max_range
        points_map = points @ T[:3, :3].T + T[:3, 3]
        parts.append((np.linalg.norm(points, axis=1), z_star[0], grid.distance(points_map)[0],
                      np.where(hit, np.degrees(np.arccos(np.clip(cos[0], 0.0, 1.0))), np.nan)))
    return SensorSamples(*(np.concatenate(c) for c in zip(*parts)))


def angle_bin_edges(angles: np.ndarray, min_samples: int, say) -> list[float]:
    """The edges of ANGLE_EDGES' bins (deg) after merging those with fewer than min_samples of `angles` (each merge
    said through `say`)."""
    counts = [int(np.count_nonzero(bin_index(angles, list(ANGLE_EDGES)) == k)) for k in range(len(ANGLE_EDGES) - 1)]
    edges, messages = merge_sparse_bins(list(ANGLE_EDGES), counts, min_samples)
    for m in messages:
        say(m)
    return edges


def _by_angle_log_likelihood(angles: np.ndarray, bins: list, global_fit: dict, score) -> float:
    """Mean log-likelihood with each sample scored by its angle bin's fit (the global fit where it has no angle)."""
    k = bin_index(angles, [bins[0][0]] + [b[1] for b in bins])
    total = 0.0
    for j in range(-1, len(bins)):
        mask = k == j
        if mask.any():
            total += score(mask, global_fit if j < 0 else bins[j][2]) * np.count_nonzero(mask)
    return total / len(angles)


def calibrate_sensor(dataset: Path, map_file: Path, config: Config, by_angle: bool = False, learn: str = "1-99",
                     evaluate: str = "101-199", beams: int = 2000, min_samples: int = 1000, progress: bool = True,
                     say=print) -> tuple[dict, dict, tuple]:
    """Fit the beam model (EM, Table 6.2) and the endpoint model (EM) on the odd scans `learn` of a dataset with
    poses, against the map's field (finest level), optionally per angle of incidence; score every model on the odd
    scans `evaluate` (the dataset's unscored scans left out of both). Returns (the config overrides, a report of
    fits and figures, the plots: (model, label, mask of the learning samples, fit), and the learning samples)."""
    ds = open_dataset(dataset)
    if ds.poses is None:
        raise FieldlocError(Code.CALIBRATION_NO_POSES, f"{ds.root}: calibration needs the scans' poses (poses.txt)")
    learn_scans = [i for i in parse_scan_range(learn, len(ds)) if i not in ds.unscored]
    eval_scans = [i for i in parse_scan_range(evaluate, len(ds)) if i not in ds.unscored]
    field_, _ = load_field(map_file, config.field)
    grid = field_.levels[-1]
    train = sensor_samples(ds, learn_scans, grid, config, beams, progress)
    test = sensor_samples(ds, eval_scans, grid, config, beams, progress)
    b, m = config.beam, config.model
    max_range, trunc, z_max = b.max_range, grid.truncation, m.z_max

    beam_default = {k: getattr(b, k) for k in BEAM_KEYS}
    beam_fit = learn_intrinsic_parameters(train.r, train.z_star, max_range, **beam_default)
    endpoint_default = {**endpoint_fit_weights(m.z_hit, m.z_rand), "sigma_hit": grid.sigma_hit}
    endpoint_fit = learn_endpoint_parameters(train.d, trunc, z_max, endpoint_default["z_hit"] /
                                             (endpoint_default["z_hit"] + endpoint_default["z_rand"]), grid.sigma_hit)

    beam_score, endpoint_score = _beam_scorer(test, max_range), _endpoint_scorer(test, trunc, z_max)
    everything = np.ones(len(test.r), dtype=bool)  # the evaluation's samples
    report = {"dataset": str(ds.root), "map": str(map_file), "learn_scans": learn, "evaluate_scans": evaluate,
              "beams_per_scan": beams, "learn_beams": len(train.r), "evaluate_beams": len(test.r),
              "no_hit_fraction": float(np.mean(test.z_star >= max_range)),
              "median_abs_range_residual_m": float(np.median(np.abs(test.r - test.z_star))),
              "saturated_fraction": float(np.mean(test.d >= trunc)),
              "beam": {"default": beam_default, "learned": beam_fit,
                       "log_likelihood": {"default": beam_score(everything, beam_default),
                                          "learned": beam_score(everything, beam_fit)}},
              "endpoint": {"default": endpoint_default, "learned": endpoint_fit,
                           "log_likelihood": {"default": endpoint_score(everything, endpoint_default),
                                              "learned": endpoint_score(everything, endpoint_fit)}}}
    z_hit, z_rand = endpoint_config_weights(endpoint_fit)
    levels = [lv.model_dump() for lv in config.field.levels]
    levels[-1]["sigma_hit"] = endpoint_fit["sigma_hit"]
    overrides = {"beam": {k: beam_fit[k] for k in BEAM_KEYS}, "model": {"z_hit": z_hit, "z_rand": z_rand},
                 "field": {"levels": levels}}
    everything = np.ones(len(train.r), dtype=bool)
    plots = [("beam", "all angles", everything, beam_fit), ("endpoint", "all angles", everything, endpoint_fit)]
    if by_angle:
        plots += _fit_by_angle(train, test, beam_fit, endpoint_fit, report, overrides, (max_range, trunc, z_max),
                               min_samples, say)
    Config.model_validate(overrides)  # what is written must load
    report["grid"] = {"truncation_m": trunc, "z_max_m": z_max, "max_range_m": max_range}
    return overrides, report, (plots, train)


def _beam_scorer(s: SensorSamples, max_range: float):
    """score(mask, parameters): the beam model's mean log-likelihood per beam over the samples `mask` of s."""
    return lambda mask, p: beam_mean_log_likelihood(s.r[mask], s.z_star[mask], p, max_range)


def _endpoint_scorer(s: SensorSamples, trunc: float, z_max: float):
    """score(mask, parameters): the endpoint model's mean log-likelihood per beam over the samples `mask` of s."""
    return lambda mask, p: endpoint_mean_log_likelihood(s.d[mask], p, trunc, z_max)


def _fit_by_angle(train: SensorSamples, test: SensorSamples, beam_fit: dict, endpoint_fit: dict, report: dict,
                  overrides: dict, limits: tuple[float, float, float], min_samples: int, say) -> list:
    """Both models fitted per angle-of-incidence bin (from the overall fits), into `report` (fits, scores on
    `test`) and `overrides` (the by_angle config); returns their plots. `limits`: (max_range, truncation, z_max)."""
    max_range, trunc, z_max = limits
    edges = angle_bin_edges(train.angle, min_samples, say)
    k = bin_index(train.angle, edges)
    beam_bins = [(edges[j], edges[j + 1], learn_intrinsic_parameters(
        train.r[k == j], train.z_star[k == j], max_range, **{n: beam_fit[n] for n in BEAM_KEYS}))
        for j in range(len(edges) - 1)]
    endpoint_bins = [(edges[j], edges[j + 1], learn_endpoint_parameters(
        train.d[k == j], trunc, z_max, endpoint_fit["z_hit"], endpoint_fit["sigma_hit"]))
        for j in range(len(edges) - 1)]
    plots = []
    for name, bins, score, fit in (("beam", beam_bins, _beam_scorer(test, max_range), beam_fit),
                                   ("endpoint", endpoint_bins, _endpoint_scorer(test, trunc, z_max), endpoint_fit)):
        report[name]["by_angle"] = [{"from_deg": lo, "to_deg": hi, "samples": int(np.count_nonzero(k == j)),
                                     **f} for j, (lo, hi, f) in enumerate(bins)]
        report[name]["log_likelihood"]["by_angle"] = _by_angle_log_likelihood(test.angle, bins, fit, score)
        plots += [(name, f"{lo:g}-{hi:g} deg", k == j, f) for j, (lo, hi, f) in enumerate(bins)]
    overrides["beam"]["by_angle"] = [{"up_to_deg": hi, **{n: f[n] for n in BEAM_KEYS}} for _, hi, f in beam_bins]
    overrides["model"]["by_angle"] = [{"up_to_deg": hi, "sigma_hit": f["sigma_hit"],
                                       **dict(zip(("z_hit", "z_rand"), endpoint_config_weights(f)))}
                                      for _, hi, f in endpoint_bins]
    return plots
