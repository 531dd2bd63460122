"""Scores of estimated poses against the ground truth, for bench, bench-global, eval and localize: pose errors,
signed lidar-frame errors, NEES, ATE, P1 and P2 figures, evo's APE/RPE, and the success thresholds (the protocol's
numbers, data README and SPEC, not model parameters)."""

import numpy as np

from fieldloc.matching.se3 import inverse, pose_error, se3_log, so3_log

SUCCESS_M, SUCCESS_DEG = 0.25, 1.0  # P1 (and eval's success rate): a registration within these succeeded
DIVERGED_M = 1.0  # a scored scan farther off than this: the run diverged
GLOBAL_SUCCESS_M, GLOBAL_SUCCESS_DEG = 0.5, 2.0  # SPEC: a global localisation succeeds within these
WRONG_M, WRONG_DEG = 1.0, 5.0  # SPEC: a TRACKING pose farther off than these is false tracking
RPE_DELTA_M = 100.0  # eval's RPE: translation over pairs this far apart


def within(T_gt: np.ndarray, T: np.ndarray | None, meters: float, degrees: float) -> bool:
    """Whether T is strictly within `meters` and `degrees` of T_gt (False for no pose)."""
    if T is None:
        return False
    m, deg = pose_error(T_gt, T)
    return m < meters and deg < degrees


def wrong(T_gt: np.ndarray, T: np.ndarray) -> bool:
    """Whether T is farther than WRONG_M or WRONG_DEG from T_gt (false tracking when published as TRACKING)."""
    m, deg = pose_error(T_gt, T)
    return m > WRONG_M or deg > WRONG_DEG


def ate_rmse(trans_errors) -> float:
    """The absolute trajectory error: RMSE of the translation errors (m), no alignment."""
    e = np.asarray(trans_errors, dtype=float)
    return float(np.sqrt(np.mean(e**2)))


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


def p1_scores(errors: dict[int, tuple[float, float]], ms: list[float], prep_ms: list[float],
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


def p2_scores(errors: dict[int, tuple[float, float]], ms: list[float], step_ms: list[float],
              signed: dict[int, tuple[np.ndarray, np.ndarray]], nees_values: list[float] | None = None) -> dict:
    """P2's figures. `mean_error_xyz_m` (and the extra `mean_error_rpy_deg`) is the mean signed_error over every
    scored scan; `nees_mean` and `nees_median` (of `nees`, ground-truth noise included) only for a method that gives
    a covariance."""
    trans = np.array([e[0] for e in errors.values()])
    rot = np.array([e[1] for e in errors.values()])
    mean_xyz, mean_rot = mean_signed_error(list(signed.values()))
    out = {"ate_rmse_m": ate_rmse(trans), "max_err_m": float(trans.max()),
           "mean_rot_deg": float(rot.mean()), "diverged": bool(trans.max() > DIVERGED_M),
           "scans_over_1m": int((trans > DIVERGED_M).sum()),
           "mean_error_xyz_m": mean_xyz, "mean_error_rpy_deg": mean_rot,
           "median_ms": float(np.median(ms)), "median_step_ms": float(np.median(step_ms))}
    if nees_values:
        out["nees_mean"] = float(np.mean(nees_values))
        out["nees_median"] = float(np.median(nees_values))
    return out


def evo_scores(truth: list[np.ndarray], estimate: list[np.ndarray]) -> tuple[dict, np.ndarray]:
    """evo's APE (translation RMSE m, rotation mean deg) and RPE (translation over all pairs RPE_DELTA_M apart, RMSE
    / RPE_DELTA_M in %, None when the path is shorter) of paired poses, the success rate (share of poses within
    SUCCESS_M and SUCCESS_DEG); and the per-pose translation errors (m), for plots."""
    from evo.core import filters, metrics
    from evo.core.trajectory import PosePath3D

    ref, est = PosePath3D(poses_se3=list(truth)), PosePath3D(poses_se3=list(estimate))
    ape_t = metrics.APE(metrics.PoseRelation.translation_part)
    ape_t.process_data((ref, est))
    ape_r = metrics.APE(metrics.PoseRelation.rotation_angle_deg)
    ape_r.process_data((ref, est))
    rpe = None
    try:
        r = metrics.RPE(metrics.PoseRelation.translation_part, delta=RPE_DELTA_M, delta_unit=metrics.Unit.meters,
                        all_pairs=True)
        r.process_data((ref, est))
        rpe = float(r.get_statistic(metrics.StatisticsType.rmse)) / RPE_DELTA_M * 100.0
    except (metrics.MetricsException, filters.FilterException):  # no pair RPE_DELTA_M apart
        pass
    errors = np.asarray(ape_t.error, dtype=float)
    success = (errors <= SUCCESS_M) & (np.asarray(ape_r.error, dtype=float) <= SUCCESS_DEG)
    return {"ape_trans_rmse_m": float(ape_t.get_statistic(metrics.StatisticsType.rmse)),
            "ape_rot_mean_deg": float(ape_r.get_statistic(metrics.StatisticsType.mean)),
            "rpe_trans_pct": rpe, "diverged": bool(errors.max() > DIVERGED_M),
            "scans_over_1m": int((errors > DIVERGED_M).sum()), "success_rate": float(success.mean()),
            "max_err_m": float(errors.max())}, errors
