"""Motion and sighting noise learned from data by maximum likelihood (odometry or commands against ground truth).

Inputs are windows: consecutive pairs of planar poses (x, y, theta) from odometry or dead reckoning and from the
ground truth over the same interval, and for sightings the residuals of each against the ground truth.
"""

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.motion import motion_model_velocity_vec, normalize_angle, odometry_deltas


def fit_scale(commanded: np.ndarray, true: np.ndarray) -> float:
    """Least-squares k in true = k * commanded (through the origin), e.g. distances or rotations per window."""
    commanded, true = np.asarray(commanded, float), np.asarray(true, float)
    denominator = float(commanded @ commanded)
    if not denominator > 0:
        raise FieldlocError(Code.CALIBRATION_NO_DATA, "no motion to fit a command scale on")
    return float(commanded @ true) / denominator


def _ml(negative_log_likelihood, n: int, start: float) -> np.ndarray:
    """Minimise over n parameters >= 0 (searched as logs, so none is negative)."""
    res = minimize(lambda p: negative_log_likelihood(np.exp(p)), np.full(n, np.log(start)), method="L-BFGS-B")
    return np.exp(res.x)


def _log_normal(a: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    sigma = np.maximum(sigma, 1e-9)
    return -0.5 * (a / sigma) ** 2 - np.log(sigma) - 0.5 * np.log(2 * np.pi)


def _moving(gt_prev: np.ndarray, gt: np.ndarray, min_motion: float) -> np.ndarray:
    rot1, trans, rot2 = odometry_deltas(gt_prev, gt, min_motion)
    return trans + np.abs(rot1) + np.abs(rot2) >= min_motion


def fit_odometry_alphas(odo_prev: np.ndarray, odo: np.ndarray, gt_prev: np.ndarray, gt: np.ndarray, dt: np.ndarray,
                        min_motion: float = 0.02, spot_turn_below: float = 0.2) -> tuple[np.ndarray, float, float]:
    """alpha1..alpha4 of the odometry motion model (normal noise) and the floor sigmas (xy m/sqrt(s), yaw
    rad/sqrt(s)) of matching.motion.increment_covariance, maximising the likelihood of the ground-truth moves
    given the odometry moves over windows (N, 3) each of dt (N,) s. Windows whose true move (trans + |rot1| +
    |rot2|) is under min_motion are left out; moves shorter than spot_turn_below are turns on the spot."""
    keep = _moving(gt_prev, gt, min_motion)
    if keep.sum() < 10:
        raise FieldlocError(Code.CALIBRATION_NO_DATA, f"only {int(keep.sum())} moving windows to fit alpha1..4 on")
    r1, t, r2 = odometry_deltas(odo_prev[keep], odo[keep], spot_turn_below)
    h1, ht, h2 = odometry_deltas(gt_prev[keep], gt[keep], spot_turn_below)
    dt = np.asarray(dt, float)[keep]

    spot = ht < spot_turn_below  # rot1 is 0 by definition there: one heading term carries both rotations

    def nll(p):
        a, floor_xy, floor_yaw = p[:4], p[4], p[5]
        v_rot1 = (a[0] * np.abs(h1) + a[1] * ht) ** 2
        v_rot2 = (a[0] * np.abs(h2) + a[1] * ht) ** 2
        v_trans = (a[2] * ht + a[3] * (np.abs(h1) + np.abs(h2))) ** 2 + floor_xy**2 * dt
        v_yaw = floor_yaw**2 * dt
        turn = np.where(spot, _log_normal(normalize_angle(r2 - h2), np.sqrt(v_rot1 + v_rot2 + v_yaw)),
                        _log_normal(normalize_angle(r1 - h1), np.sqrt(v_rot1 + v_yaw / 2))
                        + _log_normal(normalize_angle(r2 - h2), np.sqrt(v_rot2 + v_yaw / 2)))
        return -np.sum(turn + _log_normal(t - ht, np.sqrt(v_trans)))
    p = _ml(nll, 6, 0.05)
    return p[:4], float(p[4]), float(p[5])


def fit_velocity_alphas(v: np.ndarray, w: np.ndarray, dt: np.ndarray, gt_prev: np.ndarray, gt: np.ndarray,
                        min_motion: float = 0.02) -> np.ndarray:
    """alpha1..alpha6 of the velocity motion model maximising the likelihood of the ground-truth moves over
    windows of dt (N,) s with the (scaled) commands v, w (N,) held over each; still windows left out."""
    keep = _moving(gt_prev, gt, min_motion)
    if keep.sum() < 10:
        raise FieldlocError(Code.CALIBRATION_NO_DATA, f"only {int(keep.sum())} moving windows to fit alpha1..6 on")
    v, w, dt, gt_prev, gt = v[keep], w[keep], dt[keep], gt_prev[keep], gt[keep]

    def nll(a):
        return -np.sum(np.log(np.maximum(motion_model_velocity_vec(gt, gt_prev, (v, w), dt, a), 1e-300)))
    return _ml(nll, 6, 0.01)


@dataclass(frozen=True)
class NoiseFit:
    """A sighting error e = bias + c + n: c a Gauss-Markov process per landmark (stationary sigma_correlated,
    correlation exp(-dt / tau) between sightings dt apart), n white (sigma)."""

    bias: float
    sigma: float
    sigma_correlated: float
    tau: float


def fit_sighting_noise(times: np.ndarray, landmark: np.ndarray, error: np.ndarray, max_gap: float = 30.0,
                       max_rho: float = 0.9, spread: str = "mad", group: np.ndarray | None = None) -> NoiseFit:
    """Fit NoiseFit to sighting errors (N,) at times (N,) of landmark ids (N,), outliers removed by the caller.

    The bias is the median; the variance is robust (MAD), or with spread "trimmed" the variance of the errors
    within 5 MAD sigmas (heavy tails: the MAD alone understates the spread a filter sees); with `group` (N,)
    (e.g. the robot of each sighting) each group's own median is taken out first (a per-group offset that an
    estimator learns online, see fit_group_offsets). The correlation of consecutive sightings of one landmark
    as a function of their time gap is fitted by least squares with rho0 * exp(-gap / tau), rho0 capped at max_rho
    so that some white noise is always left."""
    times, landmark, error = (np.asarray(a) for a in (times, landmark, error))
    if len(error) < 20:
        raise FieldlocError(Code.CALIBRATION_NO_DATA, f"only {len(error)} sightings to fit the noise on")
    bias = float(np.median(error))
    e = error - bias
    if group is not None:
        group = np.asarray(group)
        for g in np.unique(group):
            e[group == g] -= np.median(e[group == g])
    variance = float((1.4826 * np.median(np.abs(e))) ** 2)
    if spread == "trimmed":
        variance = float(np.var(e[np.abs(e) < 5.0 * np.sqrt(variance)]))
    order = np.lexsort((times, landmark))
    t, lm, e = times[order], landmark[order], e[order] / np.sqrt(variance)
    same = (lm[1:] == lm[:-1]) & (np.diff(t) > 0) & (np.diff(t) < max_gap)
    gap, product = np.diff(t)[same], (e[1:] * e[:-1])[same]
    # a robust product: clip standardised errors so that a few gross ones do not set the correlation
    product = np.clip(product, -9.0, 9.0)
    edges = np.quantile(gap, np.linspace(0, 1, 11)) if len(gap) >= 20 else np.array([0.0, max_gap])
    centres, rho = [], []
    for lo, hi in zip(edges[:-1], edges[1:]):
        inside = (gap >= lo) & (gap <= hi)
        if inside.sum() >= 5:
            centres.append(float(np.mean(gap[inside])))
            rho.append(float(np.mean(product[inside])))
    centres, rho = np.array(centres), np.clip(np.array(rho), 0.0, 1.0)
    best = (np.inf, 0.0, 1.0)
    for tau in np.geomspace(0.1, 100.0, 200):
        basis = np.exp(-centres / tau)
        rho0 = float(np.clip(basis @ rho / max(basis @ basis, 1e-12), 0.0, max_rho))
        cost = float(np.sum((rho - rho0 * basis) ** 2))
        if cost < best[0]:
            best = (cost, rho0, tau)
    _, rho0, tau = best
    return NoiseFit(bias, float(np.sqrt(variance * (1 - rho0))), float(np.sqrt(variance * rho0)), float(tau))


def fit_group_offsets(error: np.ndarray, group: np.ndarray, floor: float = 0.0) -> float:
    """Sigma of the per-group (e.g. per-robot) median error: the prior of an offset state learned online."""
    error, group = np.asarray(error), np.asarray(group)
    medians = np.array([np.median(error[group == g]) for g in np.unique(group)])
    return float(max(np.std(medians, ddof=1) if len(medians) > 1 else 0.0, floor))


def fit_latency(bearing_error: np.ndarray, turn_rate: np.ndarray, max_error: float = 0.1) -> float:
    """Sensor latency (s) from bearing errors (rad) against the true turn rate (rad/s) at each sighting's stamp:
    a sighting taken `latency` before its stamp sees the landmark at a bearing larger by turn_rate * latency.
    Least squares with an intercept, errors over max_error left out."""
    e, w = np.asarray(bearing_error, float), np.asarray(turn_rate, float)
    keep = np.abs(e) < max_error
    if keep.sum() < 20:
        raise FieldlocError(Code.CALIBRATION_NO_DATA, f"only {int(keep.sum())} sightings to fit a latency on")
    A = np.column_stack([np.ones(keep.sum()), w[keep]])
    coef, *_ = np.linalg.lstsq(A, e[keep], rcond=None)
    return float(coef[1])


def _pairs(times: np.ndarray, landmark: np.ndarray, error: np.ndarray, group: np.ndarray, max_gap: float,
           max_lag: int) -> tuple[np.ndarray, np.ndarray]:
    """Time gaps and error products of the pairs of sightings of different landmarks, per group, fewer than
    max_lag apart in time order and under max_gap s; errors centred per group (median), clipped at 5 MAD sigmas."""
    times, landmark, error, group = (np.asarray(a) for a in (times, landmark, error, group))
    gaps, products = [np.zeros(0)], [np.zeros(0)]
    for g in np.unique(group):
        inside = group == g
        order = np.argsort(times[inside])
        t, lm, e = times[inside][order], landmark[inside][order], error[inside][order]
        e = e - np.median(e)
        mad = 1.4826 * np.median(np.abs(e))
        e = np.clip(e, -5 * mad, 5 * mad)
        for lag in range(1, min(max_lag, len(t))):
            gap = t[lag:] - t[:-lag]
            keep = (gap < max_gap) & (lm[lag:] != lm[:-lag])
            gaps.append(gap[keep])
            products.append((e[lag:] * e[:-lag])[keep])
    return np.concatenate(gaps), np.concatenate(products)


def fit_common_mode(times: np.ndarray, landmark: np.ndarray, error: np.ndarray, group: np.ndarray,
                    max_gap: float = 20.0, max_lag: int = 200) -> tuple[float, float]:
    """(sigma, tau) of an error part shared by every landmark at one time (a Gauss-Markov process per group,
    e.g. per robot): the covariance of the errors of different landmarks against their time gap, fitted by least
    squares with sigma^2 exp(-gap / tau). Errors are centred per group (median) and clipped at 5 MAD sigmas."""
    gap, product = _pairs(times, landmark, error, group, max_gap, max_lag)
    if len(gap) < 50:
        return 0.0, 1.0
    edges = np.quantile(gap, np.linspace(0, 1, 16))
    centres = np.array([gap[(gap >= lo) & (gap <= hi)].mean() for lo, hi in zip(edges[:-1], edges[1:])])
    cov = np.array([product[(gap >= lo) & (gap <= hi)].mean() for lo, hi in zip(edges[:-1], edges[1:])])
    best = (np.inf, 0.0, 1.0)
    for tau in np.geomspace(0.1, 100.0, 200):
        basis = np.exp(-centres / tau)
        c0 = float(max(basis @ cov / max(basis @ basis, 1e-30), 0.0))
        cost = float(np.sum((cov - c0 * basis) ** 2))
        if cost < best[0]:
            best = (cost, c0, tau)
    return float(np.sqrt(best[1])), float(best[2])


def fit_common_instant(times: np.ndarray, landmark: np.ndarray, error: np.ndarray, group: np.ndarray) -> float:
    """Sigma of the error part shared by different landmarks seen at the same instant (the mean product of their
    errors), centred and clipped as in fit_common_mode; 0 with fewer than 50 such pairs."""
    gap, product = _pairs(times, landmark, error, group, max_gap=np.inf, max_lag=20)
    product = product[gap == 0]
    if len(product) < 50:
        return 0.0
    return float(np.sqrt(max(product.mean(), 0.0)))


def fit_range_by_bearing(relative_error: np.ndarray, bearing: np.ndarray, group: np.ndarray | None = None,
                         max_error: float = 0.3) -> list[float]:
    """[c1, c2] of the relative range error c0 + c1 b + c2 b^2 as a function of the measured bearing b (a
    camera's ranging from apparent size is off towards the image edges), least squares; c0 (the bias) is left
    to NoiseFit, with `group` one c0 per group (per robot). Errors over max_error are left out."""
    e, b = np.asarray(relative_error, float), np.asarray(bearing, float)
    keep = np.abs(e) < max_error
    if keep.sum() < 20:
        raise FieldlocError(Code.CALIBRATION_NO_DATA, f"only {int(keep.sum())} sightings to fit a range model on")
    groups = np.zeros(len(e)) if group is None else np.asarray(group)
    columns = [(groups[keep] == g).astype(float) for g in np.unique(groups[keep])]
    A = np.column_stack(columns + [b[keep], b[keep] ** 2])
    coef, *_ = np.linalg.lstsq(A, e[keep], rcond=None)
    return [float(coef[-2]), float(coef[-1])]
