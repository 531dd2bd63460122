"""The match covariance against Monte Carlo: scans of a corner whose points are displaced along the surface by a
spatially correlated error of known covariance; the modelled covariance must match the spread of the estimates."""

import numpy as np
import pytest

from fieldloc.matching.field import LikelihoodField
from fieldloc.matching.matcher import ScanMatcher
from fieldloc.matching.se3 import inverse, se3_log
from fieldloc.service.config import Config

SIGMA_N = 0.02  # m, the error of each query point along its surface's normal


def _grid(a, b, step):
    u, v = np.meshgrid(np.arange(a, b, step), np.arange(a, b, step))
    return u.ravel(), v.ravel()


def _corner_scene():
    """A floor and two walls (20 x 20 m, walls 5 m high) as a dense map, and 1 m spaced query points on them with
    their normals."""
    def faces(step):
        u, v = _grid(0.0, 20.0, step)
        w, h = _grid(0.0, 20.0, step)
        keep = h < 5.0
        zero = np.zeros_like(u)
        pts = [np.c_[u, v, zero], np.c_[zero[keep], w[keep], h[keep]], np.c_[w[keep], zero[keep], h[keep]]]
        normals = [np.tile(n, (len(p), 1)) for p, n in zip(pts, np.eye(3)[[2, 0, 1]])]
        return np.concatenate(pts), np.concatenate(normals)
    map_points, _ = faces(0.1)
    query, normals = faces(1.0)
    inside = np.all(query > 0.25, axis=1) | (np.count_nonzero(query > 0.25, axis=1) == 2)
    return map_points, query[inside] + 0.0, normals[inside]


@pytest.fixture(scope="module")
def scene():
    map_points, query, normals = _corner_scene()
    cfg = Config()
    field = LikelihoodField.build(map_points, cfg.field)
    return ScanMatcher(field, cfg.matcher, cfg.model), query, normals


def _wendland(points, reach):
    s = np.linalg.norm(points[:, None] - points[None], axis=2) / reach
    u = np.clip(1.0 - s, 0.0, None)
    return u**4 * (1.0 + 4.0 * s)


def _trials(matcher, query, normals, correlation, n_trials=60, seed=0):
    """Errors (n, 6) of the matches of noisy scans started at the truth, and the mean modelled covariance."""
    rng = np.random.default_rng(seed)
    L = np.linalg.cholesky(correlation + 1e-9 * np.eye(len(query)))
    T_true = np.eye(4)
    T_true[:3, 3] = (0.3, -0.2, 0.1)
    errors, covariances, scales = [], [], []
    for _ in range(n_trials):
        offset = SIGMA_N * (L @ rng.normal(size=len(query)))
        scan = query + offset[:, None] * normals - T_true[:3, 3]  # the lidar frame: the map moved by -t
        result = matcher.match(scan.astype(np.float32), T_true)
        errors.append(se3_log(inverse(result.T_map_lidar) @ T_true))
        covariances.append(result.covariance)
        scales.append(result.covariance_scale)
    return np.array(errors), np.mean(covariances, axis=0), np.array(scales)


def test_independent_errors_give_the_textbook_covariance(scene):
    matcher, query, normals = scene
    errors, predicted, scales = _trials(matcher, query, normals, np.eye(len(query)))
    sigma = matcher.field.levels[-1].sigma_hit
    # the residuals' own size replaces sigma_hit: the scale is about (SIGMA_N / sigma_hit)^2
    assert np.median(scales) == pytest.approx((SIGMA_N / sigma) ** 2, rel=0.3)
    nees = np.mean([e @ np.linalg.solve(predicted, e) for e in errors])
    assert 3.5 < nees < 9.5  # 6 expected; 60 trials


def test_correlated_errors_are_counted_once(scene):
    """Errors correlated over 3 m (Wendland, well within the model's reach): the covariance must grow by the
    correlation, and match the spread; independent endpoints would claim far less."""
    matcher, query, normals = scene
    errors, predicted, scales = _trials(matcher, query, normals, _wendland(query, 3.0), seed=1)
    nees = np.mean([e @ np.linalg.solve(predicted, e) for e in errors])
    assert 3.0 < nees < 10.0  # 6 expected
    ratio = np.var(errors[:, 3:], axis=0) / np.diag(predicted)[3:]  # translation spread per axis, against the model
    assert np.all((ratio > 0.4) & (ratio < 2.5))
    # the same scans with the residuals taken as independent (only the j = k terms): the same estimates, a
    # covariance too small to hold them
    same, naive, _ = _trials(ScanMatcher(matcher.field, matcher.config.model_copy(
        update={"residual_correlation_m": 1e-3}), matcher.model), query, normals, _wendland(query, 3.0), seed=1)
    assert np.allclose(same, errors)
    assert np.mean([e @ np.linalg.solve(naive, e) for e in errors]) > 12.0
