"""Fuzzed inputs (service/bench/fuzz.py): hypothesis-built PointCloud2 messages, byte mutations of valid CDR and
JSON documents fed to the decoders, and then to a live service over Zenoh on 127.0.0.1: no crash, no hang, every
rejection with a code, and the service still answers. (`fieldloc bench-reliability` runs 10^5 of them.)"""

import json
import time

import numpy as np
import pytest

from fieldloc.matching.errors import FieldlocError
from fieldloc.service.bench.fuzz import RETIMES, Tally, fuzz_decoders, fuzz_service, mutations
from fieldloc.service.config import Config
from fieldloc.service.server import Server, map_info
from fieldloc.service.transport.codecs import decode_json, decode_pose
from fieldloc.service.transport.session import free_port, open_session, zenoh_config


@pytest.mark.slow
def test_the_decoders_reject_every_fuzzed_input_with_a_code():
    result = fuzz_decoders(3000, echo=lambda _: None)
    assert result["inputs"] == 3000 and result["crashes"] == 0 and result["hangs"] == 0, result["crash_examples"]
    assert result["decoded"] > 0  # valid messages are among them, so the size checks were passed too
    assert {"SCAN_SIZE", "SCAN_FIELDS", "DECODE_FAILED", "LANDMARKS_INVALID"} <= set(result["rejected"])


def test_a_crash_is_counted_as_one():
    tally = Tally()
    tally.feed("landmarks", json.dumps({"stamp": 1.0, "observations": []}).encode())
    tally.feed("scan", b"\x00\x01\x00\x00")
    assert tally.decoded == 1 and tally.codes == {"DECODE_FAILED": 1} and not tally.crashes


def test_a_slow_decoder_is_a_hang_and_a_one_off_pause_is_not():
    slow = Tally(decoder=lambda topic, payload: time.sleep(0.06), hang_s=0.05)
    slow.feed("landmarks", b"{}")
    assert slow.hangs == 1 and slow.retimed == [] and slow.slowest[0] > 0.05
    calls = []

    def paused_once(topic, payload):  # the bench process pausing once, during this input's first timing
        calls.append(topic)
        if len(calls) == 1:
            time.sleep(0.06)

    once = Tally(decoder=paused_once, hang_s=0.05)
    once.feed("landmarks", b"{}")
    assert once.hangs == 0 and len(calls) == 1 + RETIMES and once.decoded == 1 and once.slowest[0] < 0.05
    assert once.summary()["retimed"] == 1 and once.summary()["retimed_inputs"][0]["seconds"] > 0.05
    fast = Tally(hang_s=0.05)
    fast.feed("landmarks", b"{}")  # rejected fast: timed once only
    assert fast.hangs == 0 and fast.retimed == [] and fast.codes == {"LANDMARKS_INVALID": 1}


def test_deep_json_and_huge_quaternions_are_rejected_not_raised():
    with pytest.raises(FieldlocError) as e:
        decode_json(b"[" * 100_000 + b"]" * 100_000, "LANDMARKS_INVALID", "r/landmarks")
    assert e.value.code == "LANDMARKS_INVALID" and "nested too deeply" in e.value.message
    kinds = {op: [] for op in range(6)}
    for k, (topic, payload) in enumerate(mutations(60, np.random.default_rng(3))):
        kinds[k % 6].append(topic)
    assert kinds[5] == ["landmarks"] * 10  # every sixth is deep nesting
    from fieldloc.service.transport.codecs import encode_pose
    with pytest.raises(FieldlocError) as e:
        payload = bytearray(encode_pose(np.eye(4), np.eye(6), 1.0))
        payload[-36 * 8 - 8:-36 * 8] = np.float64(1e300).tobytes()  # the quaternion's w
        decode_pose(bytes(payload))
    assert e.value.code == "POSE_INVALID"


@pytest.mark.slow
def test_a_live_service_answers_every_fuzzed_input_with_a_status(sim_street):
    ds, points, field, _ = sim_street
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(zenoh_config("peer", listen=[endpoint])) as session, \
            Server(session, field, Config.model_validate({"service": {"max_scan_rate": 0}}), map_info(points, field),
                   points), \
            open_session(zenoh_config("client", connect=[endpoint])) as robot:
        result = fuzz_service(robot, "fieldloc", 150, echo=lambda _: None)
    assert result["inputs"] == 150 and result["crashes"] == 0 and result["hangs"] == 0, result
    assert result["uncoded"] == 0 and result["alive"] and sum(result["rejected"].values()) > 100
    assert "RATE_LIMITED" not in result["rejected"]  # every scan reached the decoders
