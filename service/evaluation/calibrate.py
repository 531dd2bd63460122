"""`fieldloc calibrate motion`: every motion and sighting-noise parameter fitted on an MRCLAM log's robots."""

from pathlib import Path

import numpy as np

from fieldloc.landmarks.calibration import fit_velocity_alphas
from fieldloc.matching.config import Config
from fieldloc.service.bench.landmarks import fit_leave_one_out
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
