import math

import numpy as np
import pytest

from fieldloc.landmarks.triangulation import triangulate_bearings, triangulate_distances
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.motion import normalize_angle


def _bearings(pose: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
    return normalize_angle(np.arctan2(landmarks[:, 1] - pose[1], landmarks[:, 0] - pose[0]) - pose[2])


@pytest.mark.parametrize("seed", range(5))
def test_distances_exact_on_noise_free_data(seed):
    rng = np.random.default_rng(seed)
    for dim, k in ((2, 3), (2, 7), (3, 4), (3, 8)):
        landmarks = rng.uniform(-20, 20, (k, dim)) + 1000.0  # far from the origin: conditioning matters
        p = rng.uniform(-20, 20, dim) + 1000.0
        est = triangulate_distances(landmarks, np.linalg.norm(landmarks - p, axis=1))
        np.testing.assert_allclose(est, p, atol=1e-8)


def test_distances_least_squares_with_noise_is_a_stationary_point():
    rng = np.random.default_rng(10)
    landmarks = rng.uniform(-10, 10, (8, 2))
    p = np.array([1.0, -2.0])
    d = np.linalg.norm(landmarks - p, axis=1) + rng.normal(0, 0.05, 8)
    est = triangulate_distances(landmarks, d)
    diff = est - landmarks
    r = np.linalg.norm(diff, axis=1)
    gradient = (diff / r[:, None]).T @ (r - d)
    assert np.linalg.norm(gradient) < 1e-9
    assert np.linalg.norm(est - p) < 0.1


def test_distances_degenerate_inputs_raise():
    collinear = np.array([[0.0, 0.0], [1.0, 1.0], [3.0, 3.0], [-2.0, -2.0]])
    with pytest.raises(FieldlocError) as err:
        triangulate_distances(collinear, np.array([1.0, 1.0, 3.0, 3.0]))
    assert err.value.code == "TRIANGULATION_DEGENERATE"
    with pytest.raises(FieldlocError) as err:
        triangulate_distances(np.array([[0.0, 0.0], [1.0, 0.0]]), np.array([1.0, 1.0]))
    assert err.value.code == "TRIANGULATION_DEGENERATE"
    coplanar = np.array([[0.0, 0, 1], [1, 0, 1], [0, 1, 1], [1, 1, 1]])
    with pytest.raises(FieldlocError) as err:
        triangulate_distances(coplanar, np.ones(4))
    assert err.value.code == "TRIANGULATION_DEGENERATE"
    with pytest.raises(FieldlocError) as err:
        triangulate_distances(collinear, np.ones(3))
    assert err.value.code == "TRIANGULATION_BAD_INPUT"


@pytest.mark.parametrize("seed", range(5))
def test_bearings_exact_on_noise_free_data(seed):
    rng = np.random.default_rng(seed)
    for k in (3, 6):
        landmarks = rng.uniform(-10, 10, (k, 2)) + [500.0, -300.0]
        pose = np.array([*(rng.uniform(-10, 10, 2) + [500.0, -300.0]), rng.uniform(-math.pi, math.pi)])
        est = triangulate_bearings(landmarks, _bearings(pose, landmarks))
        np.testing.assert_allclose(est[:2], pose[:2], atol=1e-7)
        assert abs(normalize_angle(est[2] - pose[2])) < 1e-9


def test_bearings_heading_across_the_seam_and_with_noise():
    rng = np.random.default_rng(11)
    landmarks = np.array([[4.0, 0.0], [0.0, 4.0], [-4.0, 0.5], [0.5, -4.0], [3.0, 3.0]])
    pose = np.array([0.3, -0.2, math.pi - 1e-3])
    est = triangulate_bearings(landmarks, _bearings(pose, landmarks))
    assert abs(normalize_angle(est[2] - pose[2])) < 1e-9 and -math.pi <= est[2] < math.pi
    noisy = triangulate_bearings(landmarks, _bearings(pose, landmarks) + rng.normal(0, 0.01, 5))
    assert np.linalg.norm(noisy[:2] - pose[:2]) < 0.1 and abs(normalize_angle(noisy[2] - pose[2])) < 0.03


def test_bearings_from_collinear_landmarks_fix_a_robot_off_their_line():
    # signed bearings tell the robot's side of the line, so this is not degenerate
    landmarks = np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0]])
    pose = np.array([0.5, 2.0, 0.3])
    np.testing.assert_allclose(triangulate_bearings(landmarks, _bearings(pose, landmarks)), pose, atol=1e-9)


def test_bearings_degenerate_inputs_raise():
    collinear = np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0]])
    on_the_line = np.array([5.0, 0.0, 0.3])
    with pytest.raises(FieldlocError) as err:
        triangulate_bearings(collinear, _bearings(on_the_line, collinear))
    assert err.value.code == "TRIANGULATION_DEGENERATE"
    # on the circle through three landmarks every point of the circle sees the same angles
    circle = np.array([[math.cos(a), math.sin(a)] for a in (0.0, 2.0, 4.0)]) * 3.0
    on_the_circle = np.array([3.0 * math.cos(1.0), 3.0 * math.sin(1.0), 0.4])
    with pytest.raises(FieldlocError) as err:
        triangulate_bearings(circle, _bearings(on_the_circle, circle))
    assert err.value.code == "TRIANGULATION_DEGENERATE"
    with pytest.raises(FieldlocError) as err:
        triangulate_bearings(collinear[:2], np.zeros(2))
    assert err.value.code == "TRIANGULATION_DEGENERATE"
