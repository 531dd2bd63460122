"""Position fixes from landmarks alone: trilateration from ranges and resection from bearings.

Landmarks and results are in the map frame (metres); bearings are in the robot's frame (radians, counter-clockwise
from its heading). Each solves a linear least-squares problem first and refines it by Gauss-Newton.
"""

import numpy as np

from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.motion import normalize_angle

_DEGENERATE_RTOL = 1e-8


def _inputs(landmarks: np.ndarray, values: np.ndarray, name: str, dims: tuple[int, ...]) -> tuple:
    landmarks, values = np.asarray(landmarks, dtype=float), np.asarray(values, dtype=float)
    if landmarks.ndim != 2 or landmarks.shape[1] not in dims or values.shape != (landmarks.shape[0],):
        raise FieldlocError(Code.TRIANGULATION_BAD_INPUT,
                            f"landmarks must be (K, {'|'.join(map(str, dims))}) and {name} (K,), got "
                            f"{landmarks.shape} and {values.shape}")
    if not (np.all(np.isfinite(landmarks)) and np.all(np.isfinite(values))):
        raise FieldlocError(Code.TRIANGULATION_BAD_INPUT, f"landmarks and {name} must be finite")
    return landmarks, values


def triangulate_distances(
    landmarks: np.ndarray, distances: np.ndarray, iterations: int = 20, tol: float = 1e-12,
) -> np.ndarray:
    """Least-squares position (D,) in the map frame from distances (K,) m to landmarks (K, D), D = 2 or 3.

    Needs K >= D + 1 landmarks not all on one line (D = 2) or plane (D = 3).
    """
    landmarks, distances = _inputs(landmarks, distances, "distances", (2, 3))
    K, D = landmarks.shape
    if np.any(distances < 0):
        raise FieldlocError(Code.TRIANGULATION_BAD_INPUT, "distances must be >= 0")
    if K < D + 1:
        raise FieldlocError(Code.TRIANGULATION_DEGENERATE, f"{K} landmarks in {D}D; at least {D + 1} are needed")
    centroid = landmarks.mean(axis=0)
    m = landmarks - centroid
    sv = np.linalg.svd(m, compute_uv=False)
    if sv[D - 1] <= _DEGENERATE_RTOL * max(sv[0], 1e-300):
        raise FieldlocError(Code.TRIANGULATION_DEGENERATE,
                            f"the {K} landmarks are {'collinear' if D == 2 else 'coplanar'}; the fix is ambiguous")
    # |p - m_i|^2 = d_i^2 minus its mean over i is linear in p: 2 (m_i - mean m) . p = |m_i|^2 - d_i^2 - mean(...)
    sq = np.sum(m**2, axis=1) - distances**2
    p = np.linalg.lstsq(2.0 * m, sq - sq.mean(), rcond=None)[0]
    for _ in range(iterations):
        diff = p - m
        r = np.linalg.norm(diff, axis=1)
        r = np.where(r > 0, r, np.finfo(float).eps)
        J = diff / r[:, None]
        step = np.linalg.lstsq(J, distances - r, rcond=None)[0]
        p = p + step
        if np.linalg.norm(step) <= tol * (1.0 + np.linalg.norm(p)):
            break
    return p + centroid


def bearing_residuals(pose: np.ndarray, m: np.ndarray, bearings: np.ndarray) -> np.ndarray:
    """Predicted minus measured bearings (K,) of landmarks m (K, 2) from the planar pose (x, y, theta)."""
    return normalize_angle(np.arctan2(m[:, 1] - pose[1], m[:, 0] - pose[0]) - pose[2] - bearings)


def triangulate_bearings(
    landmarks: np.ndarray, bearings: np.ndarray, iterations: int = 20, tol: float = 1e-12,
) -> np.ndarray:
    """Least-squares planar pose (x m, y m, theta rad) in the map frame from bearings (K,) to landmarks (K, 2).

    Needs K >= 3; raises TRIANGULATION_DEGENERATE when the bearings do not fix the pose (fewer landmarks, all
    landmarks collinear with the robot on their line, or the robot on the circle through three landmarks).
    """
    landmarks, bearings = _inputs(landmarks, bearings, "bearings", (2,))
    K = landmarks.shape[0]
    if K < 3:
        raise FieldlocError(Code.TRIANGULATION_DEGENERATE, f"{K} landmarks; at least 3 bearings are needed")
    centroid = landmarks.mean(axis=0)
    scale = np.sqrt(np.mean(np.sum((landmarks - centroid) ** 2, axis=1)))
    if scale == 0:
        raise FieldlocError(Code.TRIANGULATION_DEGENERATE, "all landmarks are at one point")
    m = (landmarks - centroid) / scale  # bearings are invariant to translation and scale
    # (m_i - p) x (cos(theta + beta_i), sin(theta + beta_i)) = 0 is linear in (cos theta, sin theta, a, b) with
    # (a, b) = R(theta)^T p:  c (mx sb - my cb) + s (mx cb + my sb) - sb a + cb b = 0
    sb, cb = np.sin(bearings), np.cos(bearings)
    A = np.stack([m[:, 0] * sb - m[:, 1] * cb, m[:, 0] * cb + m[:, 1] * sb, -sb, cb], axis=1)
    _, sv, Vt = np.linalg.svd(A, full_matrices=True)
    if sv[2] <= _DEGENERATE_RTOL * sv[0] * 1e2:
        raise FieldlocError(Code.TRIANGULATION_DEGENERATE,
                            "the bearings leave the pose undetermined (robot on the landmarks' line or circle)")
    c, s, a, b = Vt[-1]
    norm = np.hypot(c, s)
    if norm <= _DEGENERATE_RTOL:
        raise FieldlocError(Code.TRIANGULATION_DEGENERATE, "the bearings give no heading")
    candidates = []
    for sign in (1.0, -1.0):  # the cross-product constraint cannot tell a bearing from its opposite
        cs, sn, aa, bb = sign * np.array([c, s, a, b]) / norm
        theta = np.arctan2(sn, cs)
        p = np.array([cs * aa - sn * bb, sn * aa + cs * bb])
        candidates.append(np.array([p[0], p[1], theta]))
    pose = min(candidates, key=lambda q: float(np.sum(bearing_residuals(q, m, bearings) ** 2)))
    for _ in range(iterations):
        dx, dy = m[:, 0] - pose[0], m[:, 1] - pose[1]
        q = np.maximum(dx**2 + dy**2, np.finfo(float).tiny)
        J = np.stack([dy / q, -dx / q, -np.ones(K)], axis=1)
        step = np.linalg.lstsq(J, -bearing_residuals(pose, m, bearings), rcond=None)[0]
        pose = pose + step
        if np.linalg.norm(step) <= tol * (1.0 + np.linalg.norm(pose[:2])):
            break
    return np.array([pose[0] * scale + centroid[0], pose[1] * scale + centroid[1], normalize_angle(pose[2])])
