import math

import numpy as np
import pytest

from fieldloc.landmarks.detection import (
    Association,
    landmark_detection_model,
    landmark_detection_model_vec,
    mahalanobis_associate,
    mahalanobis_associate_many,
    mahalanobis_distances,
    predict_range_bearing,
    range_bearing_jacobian,
)
from fieldloc.matching.errors import FieldlocError

PARAMS = dict(eps_d=0.2, eps_alpha=0.05, z_det=0.9, z_fp=0.1, r_max=10.0)


def _normal(a: float, b: float) -> float:
    return math.exp(-a * a / (2 * b * b)) / math.sqrt(2 * math.pi * b * b)


def test_detection_model_matches_hand_value():
    x, m = np.array([0.0, 0.0, 0.0]), np.array([3.0, 4.0])
    z = np.array([5.1, math.atan2(4, 3) - 0.02])
    expected = 0.9 * _normal(-0.1, 0.2) * _normal(0.02, 0.05) + 0.1 / (10.0 * 2 * math.pi)
    assert landmark_detection_model(z, x, m, **PARAMS) == pytest.approx(expected, rel=1e-12)


def test_detection_model_in_a_moved_frame_and_across_the_bearing_seam():
    # robot at (1, 1) facing +y; landmark straight behind it at (1, -2): bearing pi, observed as -pi + 0.01
    x, m = np.array([1.0, 1.0, math.pi / 2]), np.array([1.0, -2.0])
    z = np.array([3.0, -math.pi + 0.01])
    expected = 0.9 * _normal(0.0, 0.2) * _normal(0.01, 0.05) + 0.1 / (10.0 * 2 * math.pi)
    assert landmark_detection_model(z, x, m, **PARAMS) == pytest.approx(expected, rel=1e-9)


def test_detection_model_with_elevation():
    x, m = np.array([0.0, 0.0, 0.0]), np.array([3.0, 4.0, 12.0])  # range 13, elevation atan2(12, 5)
    z = np.array([13.0, math.atan2(4, 3), math.atan2(12, 5) + 0.03])
    params = dict(PARAMS, r_max=20.0)
    expected = (0.9 * _normal(0.0, 0.2) * _normal(0.0, 0.05) * _normal(-0.03, 0.1)
                + 0.1 / (20.0 * 2 * math.pi * math.pi))
    assert landmark_detection_model(z, x, m, eps_elev=0.1, **params) == pytest.approx(expected, rel=1e-12)


def test_beyond_r_max_only_the_detection_term_is_left():
    x, m = np.array([0.0, 0.0, 0.0]), np.array([12.0, 0.0])
    z = np.array([12.0, 0.0])
    assert landmark_detection_model(z, x, m, **PARAMS) == pytest.approx(0.9 * _normal(0, 0.2) * _normal(0, 0.05))


def test_detection_model_refuses_bad_parameters_and_shapes():
    x, m, z = np.zeros(3), np.array([1.0, 0.0]), np.array([1.0, 0.0])
    with pytest.raises(FieldlocError) as err:
        landmark_detection_model(z, x, m, **dict(PARAMS, z_fp=0.2))
    assert err.value.code == "DETECTION_BAD_PARAMS"
    with pytest.raises(FieldlocError) as err:
        landmark_detection_model(np.array([1.0, 0.0, 0.0]), x, m, **PARAMS)  # elevation without a 3D landmark
    assert err.value.code == "DETECTION_BAD_INPUT"


@pytest.mark.parametrize("dim", [2, 3])
def test_vectorised_detection_model_equals_the_box(dim):
    rng = np.random.default_rng(0)
    x = np.array([0.5, -1.0, 2.5])
    m = rng.uniform(-6, 6, (30, dim))
    z = predict_range_bearing(x, m) + rng.normal(0, [0.2, 0.05, 0.1][:dim], (30, dim))
    eps_elev = 0.1 if dim == 3 else None
    vec = landmark_detection_model_vec(z, x, m, eps_elev=eps_elev, **PARAMS)
    box = [landmark_detection_model(zk, x, mk, eps_elev=eps_elev, **PARAMS) for zk, mk in zip(z, m)]
    np.testing.assert_allclose(vec, box, rtol=1e-12)


def test_predict_range_bearing_and_its_jacobian_against_finite_differences():
    x = np.array([1.0, 2.0, 3.0])
    m2 = np.array([[4.0, 6.0], [1.0, -1.0], [-2.0, 2.5]])
    z = predict_range_bearing(x, m2)
    np.testing.assert_allclose(z[0], [5.0, math.atan2(4, 3) - 3.0], atol=1e-12)
    assert np.all((z[:, 1] >= -math.pi) & (z[:, 1] < math.pi))
    for m in (m2, np.c_[m2, [1.0, -2.0, 0.5]]):
        H = range_bearing_jacobian(x, m)
        h = 1e-6
        numeric = np.stack([(predict_range_bearing(x + h * e, m) - predict_range_bearing(x - h * e, m)) / (2 * h)
                            for e in np.eye(3)], axis=-1)
        np.testing.assert_allclose(H, numeric, atol=1e-7)


LANDMARKS = np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0], [5.0, 5.3], [5.0, 5.5]])
S = np.diag([0.1**2, 0.02**2])


def test_association_picks_the_right_landmark():
    x = np.array([1.0, 1.0, 0.2])
    predicted = predict_range_bearing(x, LANDMARKS)
    z = predicted[2] + [0.05, -0.01]
    result = mahalanobis_associate(z, predicted, S, gate_chi2=9.21, ambiguity_ratio=0.1)
    assert result.status == "matched" and result.index == 2
    assert result.d2 == pytest.approx(0.05**2 / 0.01 + 0.01**2 / 0.02**2)


def test_association_rejects_an_ambiguous_pair_and_gates_an_outlier():
    # landmarks 3 and 4 are 0.2 m apart, about 6 m away: their predictions are within one sigma of each other
    x = np.array([1.0, 1.0, 0.2])
    predicted = predict_range_bearing(x, LANDMARKS)
    S_wide = np.diag([0.3**2, 0.05**2])
    z = (predicted[3] + predicted[4]) / 2
    result = mahalanobis_associate(z, predicted, S_wide, gate_chi2=9.21, ambiguity_ratio=0.1)
    assert result.status == "ambiguous" and result.index == -1 and result.second_d2 <= 9.21
    # with tight noise the same pair is told apart
    S_tight = np.diag([0.05**2, 0.005**2])
    assert mahalanobis_associate(predicted[4], predicted, S_tight, 9.21, 0.1).index == 4
    # and the runner-up's likelihood ratio is what decides: exp(-d2 / 2) for equal S
    d2 = mahalanobis_distances(predicted[4], predicted, S)[0][0, 3]
    assert mahalanobis_associate(predicted[4], predicted, S, 9.21, 0.9 * math.exp(-d2 / 2)).status == "ambiguous"
    assert mahalanobis_associate(predicted[4], predicted, S, 9.21, 1.1 * math.exp(-d2 / 2)).index == 4
    outlier = mahalanobis_associate(predicted[1] + [1.0, 0.0], predicted, S, 9.21, 0.1)
    assert outlier == Association(-1, pytest.approx(100.0), "gate")


def test_association_wraps_the_bearing_and_many_equals_one_by_one():
    predicted = np.array([[3.0, math.pi - 0.01], [3.0, 0.0]])
    z = np.array([[3.0, -math.pi + 0.01], [3.0, 0.01], [9.0, 1.0]])
    d2, logdet = mahalanobis_distances(z, predicted, S)
    assert d2[0, 0] == pytest.approx(0.02**2 / 0.02**2)
    assert logdet.shape == (2,)
    many = mahalanobis_associate_many(z, predicted, np.stack([S, S]), 9.21, 0.1)
    assert many == [mahalanobis_associate(zk, predicted, S, 9.21, 0.1) for zk in z]
    assert [a.index for a in many] == [0, 1, -1]


def test_association_refuses_bad_covariance():
    with pytest.raises(FieldlocError) as err:
        mahalanobis_associate(np.zeros(2), np.zeros((1, 2)), -np.eye(2), 9.21, 0.1)
    assert err.value.code == "ASSOCIATION_BAD_INPUT"
