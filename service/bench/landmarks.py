"""`fieldloc bench-landmarks`: dead reckoning vs the fused estimate on an MRCLAM log, by the data README's protocol.

The scored robot starts from its ground-truth pose at its first command and runs causally: at each epoch (a
distinct sighting time) the commands since the last epoch give an odometry factor, the epoch's sightings of
landmarks are gated and added, and iSAM2 updates. Every motion and sighting-noise parameter is fitted on the
other robots at run time (leave-one-out); nothing is fitted on the scored robot's ground truth.
"""

import time
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np

from fieldloc.landmarks.calibration import (
    fit_common_instant,
    fit_common_mode,
    fit_group_offsets,
    fit_latency,
    fit_odometry_alphas,
    fit_range_by_bearing,
    fit_scale,
    fit_sighting_noise,
)
from fieldloc.landmarks.landmark_map import LandmarkMap
from fieldloc.landmarks.observations import Observation
from fieldloc.landmarks.smoother import Fusion, planar
from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.motion import increment_covariance, integrate_velocity, normalize_angle, odometry_deltas
from fieldloc.matching.se3 import inverse, pose_from_xyzrpy
from fieldloc.service.config import Config
from fieldloc.service.datasets.mrclam import MrclamLog, groundtruth_at, motion_windows, open_mrclam, sighting_errors

SWAPPED = ("11", "17")  # the published files' mislabelled pair (data README)
LEVER_PRIOR_M = 0.05  # generic prior sigma of the camera's lever arm (learned online) when the config leaves it off
# generic prior sigma of the camera's own slope of its relative range error against the bearing (learned online;
# on MRCLAM it is -0.035 to +0.014 per robot against the ground truth, which a pooled fit on the others cannot know)
RANGE_SLOPE_PRIOR = 0.05


def _pose(x: np.ndarray) -> np.ndarray:
    return pose_from_xyzrpy(x[0], x[1], 0.0, 0.0, 0.0, x[2])


def fit_leave_one_out(log: MrclamLog, robot: int, config: Config) -> Config:
    """config with command scales, odometry alphas and sighting noise fitted on every robot but `robot`: the
    sighting noise (with range_relative as fractions of the range, after the range's dependence on the bearing
    is taken out), its correlated parts (per landmark, common to all landmarks), the spread of a per-robot offset
    (the prior of the offset state the estimator learns online) and the camera's latency."""
    others = [n for n in log.robots if n != robot]
    if not others:
        raise FieldlocError(Code.CALIBRATION_NO_DATA, f"{log.root}: no robot other than {robot} to fit on")
    motion = _fit_motion(log, others, config)
    errors = [sighting_errors(log, n) for n in others]
    times = np.concatenate([e[0] for e in errors])
    ids = np.concatenate([e[1] + 100 * n for e, n in zip(errors, others)])  # a landmark per robot
    robots = np.concatenate([np.full(len(e[0]), n) for e, n in zip(errors, others)])
    relative = True  # MRCLAM ranges come from the tubes' apparent size: their errors scale with the range
    values = {"range": np.concatenate([e[2] / e[4] if relative else e[2] for e in errors]),
              "bearing": np.concatenate([e[3] for e in errors])}
    noise = {}
    if relative and config.landmarks.range_by_bearing_fit:
        measured_bearing = np.concatenate([e[5] for e in errors])
        c1, c2 = fit_range_by_bearing(values["range"], measured_bearing, robots)
        noise["range_by_bearing"] = [c1, c2]
        # the errors left once the estimator has taken the model out (range / (1 + c1 b + c2 b^2))
        true_range = np.concatenate([e[4] - e[2] for e in errors])
        ranges = np.concatenate([e[4] for e in errors])
        values["range"] = ranges / (1.0 + c1 * measured_bearing + c2 * measured_bearing**2) / true_range - 1.0
    offset = config.landmarks.offset_state
    for name in ("range", "bearing"):
        fit = fit_sighting_noise(times, ids, values[name], spread=config.landmarks.noise_spread,
                                 group=robots if offset else None)
        noise[name] = config.landmarks.range.model_copy(update=fit.__dict__)
    if config.landmarks.common_state:
        noise.update(_fit_common(times, ids, values, robots, noise, config.landmarks.common_fast_fit))
    if offset:
        noise["offset_sigma"] = [fit_group_offsets(values[name], robots, floor=1e-3) for name in ("range", "bearing")]
    if config.landmarks.latency_fit:
        noise["latency"] = _fit_latency(log, others, errors)
    noise["range_relative"] = relative
    noise["lever_sigma"] = config.landmarks.lever_sigma or LEVER_PRIOR_M
    noise["range_slope_sigma"] = config.landmarks.range_slope_sigma or RANGE_SLOPE_PRIOR
    landmarks = config.landmarks.model_copy(update=noise)
    return config.model_copy(update={"motion": motion, "landmarks": landmarks})


def _fit_motion(log: MrclamLog, others: list[int], config: Config):
    """config.motion with the command scales (v, w) and the odometry alphas fitted on the robots `others`."""
    raw = [motion_windows(log.robots[n]) for n in others]
    deltas = [(odometry_deltas(w.odo_prev, w.odo), odometry_deltas(w.gt_prev, w.gt)) for w in raw]
    k_v = fit_scale(np.concatenate([c[1] for c, _ in deltas]), np.concatenate([g[1] for _, g in deltas]))
    turn = [(normalize_angle(w.odo[:, 2] - w.odo_prev[:, 2]), normalize_angle(w.gt[:, 2] - w.gt_prev[:, 2]))
            for w in raw]
    k_w = fit_scale(np.concatenate([c for c, _ in turn]), np.concatenate([g for _, g in turn]))
    scaled = [motion_windows(log.robots[n], scale=(k_v, k_w)) for n in others]
    alpha, floor_xy, floor_yaw = fit_odometry_alphas(
        *(np.concatenate([getattr(w, k) for w in scaled]) for k in ("odo_prev", "odo", "gt_prev", "gt", "dt")),
        spot_turn_below=config.motion.spot_turn_below)
    return config.motion.model_copy(update={"velocity_scale": [k_v, k_w], "odometry_alpha": alpha.tolist(),
                                            "floor_sigma_xy": floor_xy, "floor_sigma_yaw": floor_yaw})


def _fit_common(times: np.ndarray, ids: np.ndarray, values: dict, robots: np.ndarray, noise: dict,
                fast_fit: bool) -> dict:
    """The error common to all landmarks (sigma, tau per range and bearing), the landmarks' own correlated parts
    (noise's, less the common one) and, with `fast_fit`, the part shared by one instant's sightings."""
    common = [fit_common_mode(times, ids, values[name], robots) for name in ("range", "bearing")]
    out = {"common_sigma": [c[0] for c in common], "common_tau": [c[1] for c in common]}
    for name, (sigma, _) in zip(("range", "bearing"), common):  # the landmark's own part is what is left
        own = noise[name].sigma_correlated
        out[name] = noise[name].model_copy(update={
            "sigma_correlated": float(np.sqrt(max(own**2 - sigma**2, (0.3 * own) ** 2)))})
    if fast_fit:
        # the part shared by the landmarks of one instant beyond the slow common error (white in time); the
        # white sigma is left as fitted (taking this part out of it scored worse on MRCLAM robots 2-5)
        fast = []
        for name, (sigma, _) in zip(("range", "bearing"), common):
            instant = fit_common_instant(times, ids, values[name], robots)
            fast.append(float(np.sqrt(max(instant**2 - sigma**2, 0.0))))
        out["common_fast_sigma"] = fast
    return out


def _fit_latency(log: MrclamLog, others: list[int], errors: list) -> float:
    """The camera's latency (s), fitted from the bearing errors against the true turn rates at the sightings."""
    rates = []
    for e, n in zip(errors, others):
        a, _ = groundtruth_at(log.robots[n].groundtruth, e[0] - 0.05)
        b, _ = groundtruth_at(log.robots[n].groundtruth, e[0] + 0.05)
        rates.append(normalize_angle(b[:, 2] - a[:, 2]) / 0.1)
    return fit_latency(np.concatenate([e[3] for e in errors]), np.concatenate(rates))


def _epochs(log: MrclamLog, robot: int):
    """(stamp, [Observation], Counter of rejected by reason) per distinct sighting time, and the landmark epochs."""
    m = log.robots[robot].measurements
    for stamp in np.unique(m[:, 0]):
        rows = m[m[:, 0] == stamp]
        observations, rejected = [], Counter()
        for _, barcode, rng, bearing in rows:
            subject = log.subject(barcode)
            if subject is None:
                rejected["unknown_barcode"] += 1
            elif subject <= 5:
                rejected["other_robot"] += 1
            else:
                observations.append(Observation(str(subject), float(rng), float(bearing)))
        yield float(stamp), observations, rejected


def run_fused(log: MrclamLog, robot: int, config: Config, landmarks: LandmarkMap) -> dict:
    """Run the smoother causally over the robot's log; per-epoch estimates (x, y, yaw), covariances and timings."""
    r = log.robots[robot]
    t0 = r.odometry[0, 0]
    x0, _ = groundtruth_at(r.groundtruth, np.array([t0]))
    scale = tuple(config.motion.velocity_scale)
    epochs = list(_epochs(log, robot))
    stamps = np.array([e[0] for e in epochs])
    odo = integrate_velocity(r.odometry, np.zeros(3), np.concatenate([[t0], stamps]), scale)
    latency = config.landmarks.latency
    if latency != 0:  # a sighting shows the landmark as seen `latency` before its stamp: moved into the stamp's frame
        before = integrate_velocity(r.odometry, np.zeros(3), stamps - latency, scale)
        for observations, x_then, x_now in zip((e[1] for e in epochs), before, odo[1:]):
            T = inverse(_pose(x_now)) @ _pose(x_then)
            for i, obs in enumerate(observations):
                p = T[:2, :2] @ (obs.range * np.array([np.cos(obs.bearing), np.sin(obs.bearing)])) + T[:2, 3]
                observations[i] = replace(obs, range=float(np.hypot(p[0], p[1])),
                                          bearing=float(np.arctan2(p[1], p[0])))
    fusion = Fusion(config, landmarks)
    start_cov = np.diag([1e-4, 1e-4, 1e-4, 1e-4, 1e-4, 1e-4])
    fusion.reset(_pose(x0[0]), start_cov, t0)
    rejected = Counter()
    estimates, covariances, landmark_epoch, ms = [], [], [], []
    previous, previous_t = odo[0], t0
    for (stamp, observations, epoch_rejected), x_odo in zip(epochs, odo[1:]):
        rejected.update(epoch_rejected)
        tick = time.perf_counter()
        T_inc = inverse(_pose(previous)) @ _pose(x_odo)
        fusion.predict(T_inc, increment_covariance(T_inc, stamp - previous_t, config.motion), stamp)
        fusion.observe(observations)
        T, cov = fusion.update()
        ms.append((time.perf_counter() - tick) * 1e3)
        x, c = planar(T, cov)
        estimates.append(x)
        covariances.append(c)
        landmark_epoch.append(bool(observations))
        previous, previous_t = x_odo, stamp
    rejected.update(fusion.rejected)
    return {"stamps": stamps, "estimates": np.array(estimates), "covariances": np.array(covariances),
            "landmark_epoch": np.array(landmark_epoch), "ms": np.array(ms), "rejected": rejected,
            "reassociated": fusion.reassociated, "odometry_scale": scale}


def _errors(estimate: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.hypot(*(estimate[:, :2] - truth[:, :2]).T), normalize_angle(estimate[:, 2] - truth[:, 2])


def _on_grid(log: MrclamLog, robot: int, run: dict, grid: np.ndarray) -> np.ndarray:
    """The causal estimate at grid times: the last epoch's estimate moved on by the commands since (scaled)."""
    r = log.robots[robot]
    scale = run["odometry_scale"]
    t0 = r.odometry[0, 0]
    x0, _ = groundtruth_at(r.groundtruth, np.array([t0]))
    stamps = np.concatenate([[t0], run["stamps"]])
    anchors = np.vstack([x0, run["estimates"]])
    j = np.searchsorted(stamps, grid, side="right") - 1
    odo_grid = integrate_velocity(r.odometry, np.zeros(3), grid, scale)
    odo_anchor = integrate_velocity(r.odometry, np.zeros(3), stamps, scale)
    out = np.empty((len(grid), 3))
    for k, (i, x) in enumerate(zip(j, odo_grid)):
        T = _pose(anchors[i]) @ inverse(_pose(odo_anchor[i])) @ _pose(x)
        out[k] = T[0, 3], T[1, 3], np.arctan2(T[1, 0], T[0, 0])
    return out


def score_fused(log: MrclamLog, robot: int, run: dict) -> dict:
    """ATE at the scoring epochs and on a 10 Hz grid, mean |yaw error|, NEES of (x, y, yaw) and of (x, y) alone
    (ideal 2), update time."""
    r = log.robots[robot]
    truth, valid = groundtruth_at(r.groundtruth, run["stamps"])
    at = valid & run["landmark_epoch"]
    trans, yaw = _errors(run["estimates"][at], truth[at])
    e = np.column_stack([run["estimates"][at, :2] - truth[at, :2], yaw])
    nees = np.einsum("ni,nij,nj->n", e, np.linalg.inv(run["covariances"][at]), e)
    nees_xy = np.einsum("ni,nij,nj->n", e[:, :2], np.linalg.inv(run["covariances"][at][:, :2, :2]), e[:, :2])
    grid = np.arange(r.odometry[0, 0], r.odometry[-1, 0], 0.1)
    truth_grid, valid_grid = groundtruth_at(r.groundtruth, grid)
    trans_grid, _ = _errors(_on_grid(log, robot, run, grid[valid_grid]), truth_grid[valid_grid])
    return {"ate_rmse_m": float(np.sqrt(np.mean(trans**2))), "ate_rmse_10hz_m": float(np.sqrt(np.mean(trans_grid**2))),
            "mean_yaw_err_deg": float(np.degrees(np.mean(np.abs(yaw)))), "nees_mean": float(np.mean(nees)),
            "nees_median": float(np.median(nees)), "nees_xy_mean": float(np.mean(nees_xy)),
            "ms_per_update": float(np.median(run["ms"])),
            "outliers_rejected": int(run["rejected"]["gate"] + run["rejected"]["ambiguous"]),
            "reassociated": int(run["reassociated"]), "epochs_scored": int(at.sum())}


def score_dead_reckoning(log: MrclamLog, robot: int) -> tuple[dict, np.ndarray]:
    """The velocity commands alone (as logged, exact arcs) from the first ground-truth pose."""
    r = log.robots[robot]
    t0 = r.odometry[0, 0]
    x0, _ = groundtruth_at(r.groundtruth, np.array([t0]))
    result = {}
    for key, times in (("ate_rmse_m", np.unique(r.measurements[:, 0])),
                       ("ate_rmse_10hz_m", np.arange(t0, r.odometry[-1, 0], 0.1))):
        truth, valid = groundtruth_at(r.groundtruth, times)
        trans, _ = _errors(integrate_velocity(r.odometry, x0[0], times[valid]), truth[valid])
        result[key] = float(np.sqrt(np.mean(trans**2)))
    return result


def swapped_map(landmarks: LandmarkMap, pair: tuple[str, str] = SWAPPED) -> LandmarkMap:
    """The map with the positions of the two landmarks of `pair` exchanged."""
    positions = landmarks.positions.copy()
    a, b = landmarks.index(pair[0]), landmarks.index(pair[1])
    positions[[a, b]] = positions[[b, a]]
    return LandmarkMap(landmarks.ids, positions, landmarks.sigmas.copy())


def run_bench_landmarks(root: Path, robot: int, config: Config, plot: Path | None = None, echo=print) -> dict:
    log = open_mrclam(root)
    if robot not in log.robots:
        raise FieldlocError(Code.ROBOT_UNKNOWN, f"{root}: no robot {robot} (have {sorted(log.robots)})")
    tick = time.perf_counter()
    fitted = fit_leave_one_out(log, robot, config)
    lm = fitted.landmarks
    echo(f"fitted on robots {[n for n in log.robots if n != robot]} in {time.perf_counter() - tick:.1f} s: "
         f"command scale {fitted.motion.velocity_scale[0]:.3f}, {fitted.motion.velocity_scale[1]:.3f}; "
         f"odometry alpha {np.round(fitted.motion.odometry_alpha, 4).tolist()}; "
         f"range {fitted.landmarks.range}; bearing {fitted.landmarks.bearing}; "
         f"latency {lm.latency:.3f} s; range by bearing {np.round(lm.range_by_bearing, 3).tolist()}; "
         f"common sigma {np.round(lm.common_sigma, 4).tolist()} tau {np.round(lm.common_tau, 1).tolist()} "
         f"instant {np.round(lm.common_fast_sigma, 4).tolist()}; "
         f"offset sigma {np.round(lm.offset_sigma, 4).tolist()}")
    runs = {"fused": run_fused(log, robot, fitted, log.landmarks),
            "fused_corrected": run_fused(log, robot, fitted, swapped_map(log.landmarks))}
    result = {"robot": robot, "dead_reckoning": score_dead_reckoning(log, robot)}
    for name, run in runs.items():
        result[name] = score_fused(log, robot, run)
    rejected = runs["fused"]["rejected"]
    result["rejected"] = {k: int(rejected[k]) for k in ("other_robot", "unknown_barcode", "gate")}
    result["rejected"]["ambiguous"] = int(rejected["ambiguous"])
    if plot is not None:
        from fieldloc.service.bench.plots import plot_landmark_run

        r = log.robots[robot]
        grid = np.arange(r.odometry[0, 0], r.odometry[-1, 0], 0.1)
        truth, valid = groundtruth_at(r.groundtruth, grid)
        x0, _ = groundtruth_at(r.groundtruth, grid[:1])
        fused = result["fused"]
        plot_landmark_run(plot, truth[valid], integrate_velocity(r.odometry, x0[0], grid[valid]),
                          _on_grid(log, robot, runs["fused"], grid[valid]), log.landmarks.positions,
                          log.landmarks.ids, f"MRCLAM robot {robot}: fused ATE {fused['ate_rmse_m']:.3f} m, "
                          f"dead reckoning {result['dead_reckoning']['ate_rmse_m']:.2f} m (published map)")
    return result


def format_landmarks_table(result: dict) -> str:
    rows = [f"robot {result['robot']}: {'':<16} {'ATE m':>7} {'10 Hz m':>8} {'yaw deg':>8} {'NEES':>6} "
            f"{'NEES med':>8} {'ms/upd':>7} {'rejected':>8}"]
    dr = result["dead_reckoning"]
    rows.append(f"{'':9}{'dead reckoning':<16} {dr['ate_rmse_m']:>7.3f} {dr['ate_rmse_10hz_m']:>8.3f}")
    for name in ("fused", "fused_corrected"):
        f = result[name]
        rows.append(f"{'':9}{name:<16} {f['ate_rmse_m']:>7.3f} {f['ate_rmse_10hz_m']:>8.3f} "
                    f"{f['mean_yaw_err_deg']:>8.2f} {f['nees_mean']:>6.2f} {f['nees_median']:>8.2f} "
                    f"{f['ms_per_update']:>7.2f} {f['outliers_rejected']:>8d}")
    rows.append(f"rejected sightings: {result['rejected']}")
    return "\n".join(rows)
