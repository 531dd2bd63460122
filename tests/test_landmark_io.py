"""Landmark maps and observations: formats, and every bad input refused or rejected with its reason."""

import math

import numpy as np
import pytest

from fieldloc.landmarks.landmark_map import load_landmark_map
from fieldloc.landmarks.observations import load_observations, parse_landmark_message
from fieldloc.matching.errors import FieldlocError


def test_landmark_map_yaml_and_csv_agree(tmp_path):
    (tmp_path / "m.yaml").write_text("landmarks:\n  a: {position: [1, 2], sigma: 0.1}\n  b: {position: [3, 4, 5]}\n")
    (tmp_path / "m.csv").write_text("id,x,y,z,sigma\na,1,2,,0.1\nb,3,4,5,\n")
    for name in ("m.yaml", "m.csv"):
        m = load_landmark_map(tmp_path / name)
        assert m.ids == ("a", "b") and m.index("b") == 1 and m.index("zz") is None
        np.testing.assert_array_equal(m.positions, [[1, 2, 0], [3, 4, 5]])
        np.testing.assert_array_equal(m.sigmas, [0.1, 0.0])


@pytest.mark.parametrize("name, text, words", [
    ("d.csv", "id,x,y\na,1,2\na,3,4\n", "duplicate landmark id 'a'"),
    ("d.yaml", "landmarks:\n  a: {position: [1, .nan]}\n", "finite"),
    ("d.yaml", "landmarks:\n  a: {position: [1, 2], sigma: -1}\n", "sigma must be >= 0"),
    ("d.yaml", "landmarks:\n  a: {pos: [1, 2]}\n", "expected position"),
    ("d.csv", "id,x\na,1\n", "columns are id, x, y"),
    ("d.txt", "", "unknown format"),
])
def test_landmark_map_bad_files_are_refused_naming_the_problem(tmp_path, name, text, words):
    (tmp_path / name).write_text(text)
    with pytest.raises(FieldlocError) as e:
        load_landmark_map(tmp_path / name)
    assert e.value.code == "LANDMARK_MAP_INVALID" and words in e.value.message and name in e.value.message


def test_message_keeps_good_observations_and_rejects_bad_ones_with_reasons():
    msg = parse_landmark_message({"stamp": 2.5, "observations": [
        {"id": "a", "range": 3.0, "bearing": 0.1, "sigma_range": 0.2, "sigma_bearing": 0.01},
        {"id": None, "range": 1.0, "bearing": -0.2, "elevation": 0.05},
        {"id": "b", "range": math.nan, "bearing": 0.0},
        {"id": "c", "range": -1.0, "bearing": 0.0},
        {"id": "d", "range": 1.0},
        {"id": "e", "range": 1.0, "bearing": 0.0, "sigma_range": 0},
        {"id": "f", "range": 1.0, "bearing": 0.0, "colour": "red"},
    ]}, "robot1/landmarks")
    assert msg.stamp == 2.5 and [o.id for o in msg.observations] == ["a", None]
    assert msg.observations[1].elevation == 0.05 and msg.observations[0].sigma_range == 0.2
    reasons = [m for _, m in msg.rejected]
    assert {c for c, _ in msg.rejected} == {"OBSERVATION_INVALID"} and len(reasons) == 5
    for words in ("range is nan", "negative range", "missing 'bearing'", "sigma_range must be > 0", "colour"):
        assert any(words in r for r in reasons), words


@pytest.mark.parametrize("payload", [[], {"observations": []}, {"stamp": "x", "observations": []},
                                     {"stamp": 1.0, "observations": {}}, {"stamp": 1.0, "observations": [], "x": 1}])
def test_malformed_messages_are_refused(payload):
    with pytest.raises(FieldlocError) as e:
        parse_landmark_message(payload, "robot1/landmarks")
    assert e.value.code == "LANDMARKS_INVALID" and "robot1/landmarks" in e.value.message


def test_observation_file_groups_by_stamp_and_rejects_out_of_order_rows(tmp_path):
    path = tmp_path / "obs.csv"
    path.write_text("stamp,id,range,bearing\n1.0,a,2,0.1\n1.0,b,3,0.2\n2.0,a,2,0.1\n1.5,b,2,0.1\n3.0,,4,nan\n")
    messages = load_observations(path)
    assert [m.stamp for m in messages] == [1.0, 2.0, 3.0]
    assert [len(m.observations) for m in messages] == [2, 1, 0]
    assert messages[1].rejected[0][0] == "OUT_OF_ORDER" and "obs.csv:5" in messages[1].rejected[0][1]
    assert messages[2].rejected[0][0] == "OBSERVATION_INVALID" and messages[2].observations == []
