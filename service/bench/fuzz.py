"""The fuzz run of `fieldloc bench-reliability`: inputs a robot could send, fed to the decoders and then to a live
service. Three kinds: PointCloud2 messages built by hypothesis (any fields, datatypes, offsets, steps, sizes, byte
order, data length), byte mutations of valid CDR (flips, truncations, extensions, splices, length words set to
extremes) of scans and poses, and JSON documents (hypothesis' recursive JSON, landmark-shaped objects, deep
nesting). Each input is decoded as the service decodes its topic; an input either decodes, or is rejected with a
FieldlocError (its code counted), or is a crash (any other exception) or a hang (longer than HANG_S, and again
each time it is re-timed alone)."""

import gc
import json
import time
from collections import Counter
from typing import Callable, Iterator

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import seed as fixed_seed
from hypothesis import strategies as st

from fieldloc.landmarks.observations import parse_landmark_message
from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.service.transport.codecs import (
    _T,
    POINTCLOUD2,
    TYPESTORE,
    decode_json,
    decode_pose,
    decode_scan,
    encode_landmarks,
    encode_pose,
    encode_scan,
)
from fieldloc.service.transport.contract import Input

HANG_S = 1.0  # an input taking longer than this to be decoded or rejected is a hang
RETIMES = 3  # ... each of this many times more that it is timed alone, after a collection


def decode(topic: str, payload: bytes) -> None:
    """Decode a payload as the service decodes that topic's inputs (raises FieldlocError on bad input)."""
    if topic == Input.SCAN:
        decode_scan(payload, "fuzz/scan")
    elif topic == Input.INITIALPOSE:
        decode_pose(payload, "fuzz/initialpose")
    else:
        parse_landmark_message(decode_json(payload, Code.LANDMARKS_INVALID, "fuzz/landmarks"), "fuzz/landmarks")


def timed(decoder: Callable[[str, bytes], None], topic: str, payload: bytes) -> tuple[float, Exception | None]:
    """Wall seconds of decoder(topic, payload) with the garbage collector off (a collection walks the whole bench
    process's heap, hypothesis' included: its pause is not the input's), and what it raised."""
    was_enabled = gc.isenabled()
    gc.disable()
    t0 = time.perf_counter()
    try:
        decoder(topic, payload)
        error = None
    except Exception as e:
        error = e
    finally:
        seconds = time.perf_counter() - t0
        if was_enabled:
            gc.enable()
    return seconds, error


class Tally:
    """Outcomes of fed inputs: decoded, rejected (by code), crashes (by exception type, with one example), hangs
    and retimed (slower than hang_s once, faster when re-timed alone: a pause of the bench, not the input)."""

    def __init__(self, decoder: Callable[[str, bytes], None] = decode, hang_s: float = HANG_S):
        self.decoder, self.hang_s = decoder, hang_s
        self.inputs, self.decoded, self.hangs, self.slowest = 0, 0, 0, (0.0, "", 0)
        self.codes: Counter = Counter()
        self.crashes: Counter = Counter()
        self.examples: dict[str, str] = {}
        self.retimed: list[dict] = []

    def feed(self, topic: str, payload: bytes) -> None:
        self.inputs += 1
        seconds, error = timed(self.decoder, topic, payload)
        if error is None:
            self.decoded += 1
        elif isinstance(error, FieldlocError):
            self.codes[error.code] += 1
        else:  # a crash: what the service must never meet
            what = f"{topic}: {type(error).__name__}"
            self.crashes[what] += 1
            self.examples.setdefault(what, f"{error} (payload {payload[:64].hex()}..., {len(payload)} bytes)")
        if seconds > self.hang_s:
            seconds = self._alone(topic, payload, seconds)
        if seconds > self.slowest[0]:
            self.slowest = (seconds, topic, len(payload))

    def _alone(self, topic: str, payload: bytes, first: float) -> float:
        """Re-time a slow input RETIMES times, each after a full collection: a hang if every time is over hang_s,
        else a retimed input. Returns its fastest time."""
        times = []
        for _ in range(RETIMES):
            gc.collect()
            times.append(timed(self.decoder, topic, payload)[0])
        if min(times) > self.hang_s:
            self.hangs += 1
        else:
            self.retimed.append({"seconds": first, "alone_s": times, "topic": topic, "bytes": len(payload)})
        return min(times)

    def summary(self) -> dict:
        """Counts, codes, the slowest input (its fastest time alone when it was re-timed) and up to 10 retimed."""
        return {"inputs": self.inputs, "crashes": sum(self.crashes.values()), "hangs": self.hangs,
                "decoded": self.decoded, "rejected": dict(self.codes.most_common()),
                "slowest": {"seconds": self.slowest[0], "topic": self.slowest[1], "bytes": self.slowest[2]},
                "retimed": len(self.retimed), "retimed_inputs": self.retimed[:10], "crash_kinds": dict(self.crashes),
                "crash_examples": self.examples}


# ---- PointCloud2 messages built by hypothesis ----

_FIELD_NAMES = st.sampled_from(["x", "y", "z", "t", "time", "timestamp", "intensity", "ring", ""])


@st.composite
def point_clouds(draw) -> bytes:
    """The CDR of a PointCloud2 whose every header field is drawn independently (mostly small, sometimes extreme)."""
    PointField = _T["sensor_msgs/msg/PointField"]
    small = st.integers(0, 64) | st.sampled_from([2**31 - 1, 2**32 - 1])
    fields = draw(st.lists(st.builds(PointField, _FIELD_NAMES, small, st.integers(0, 9), st.integers(0, 3)),
                           max_size=6))
    height, width = draw(st.integers(0, 4) | st.just(2**32 - 1)), draw(small)
    point_step, row_step = draw(small), draw(small | st.integers(0, 4096))
    data = draw(st.binary(max_size=4096) | st.builds(lambda n, b: b * n, st.integers(1, 64), st.binary(min_size=1,
                                                                                                        max_size=64)))
    if draw(st.booleans()):  # often sizes that agree with the data, so the decoder gets past its size checks
        point_step = max(point_step, 1)
        width = len(data) // point_step
        height, row_step = 1, width * point_step
        data = data[:row_step]
    header = _T["std_msgs/msg/Header"](_T["builtin_interfaces/msg/Time"](draw(st.integers(-2**31, 2**31 - 1)),
                                                                         draw(st.integers(0, 2**32 - 1))), "lidar")
    msg = _T[POINTCLOUD2](header, height, width, fields, draw(st.booleans()), point_step, row_step,
                          np.frombuffer(data, dtype=np.uint8), draw(st.booleans()))
    return bytes(TYPESTORE.serialize_cdr(msg, POINTCLOUD2))


def _json_documents():
    scalars = (st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True, allow_infinity=True)
               | st.text(max_size=20))
    anything = st.recursive(scalars, lambda inner: st.lists(inner, max_size=5)
                            | st.dictionaries(st.text(max_size=10), inner, max_size=5), max_leaves=20)
    observation = st.dictionaries(st.sampled_from(["id", "range", "bearing", "elevation", "sigma_range",
                                                   "sigma_bearing", "sigma_elevation", "other"]),
                                  scalars | anything, max_size=7)
    landmark = st.fixed_dictionaries({"stamp": scalars, "observations": st.lists(observation, max_size=5)})
    return st.one_of(anything, landmark, observation).map(lambda d: json.dumps(d, allow_nan=True).encode())


def _run(strategy, topic: str, sink: Callable[[str, bytes], None], count: int, seed: int) -> None:
    @settings(max_examples=count, database=None, deadline=None, suppress_health_check=list(HealthCheck))
    @given(strategy)
    def fed(payload):
        sink(topic, payload)

    fixed_seed(seed)(fed)()


# ---- byte mutations of valid CDR ----

def valid_inputs() -> list[tuple[str, bytes]]:
    """Valid inputs of each topic, the mutations' starting points."""
    rng = np.random.default_rng(0)
    points = rng.normal(0, 10, (200, 3)).astype(np.float32)
    return [(Input.SCAN, encode_scan(points, 1.5)), (Input.SCAN, encode_scan(points, 2.5, times=np.linspace(0, 0.1, 200))),
            (Input.INITIALPOSE, encode_pose(np.eye(4), np.eye(6) * 0.01, 3.0)),
            (Input.LANDMARKS, encode_landmarks(4.0, [{"id": 7, "range": 3.2, "bearing": 0.4}]))]


def mutations(count: int, rng: np.random.Generator) -> Iterator[tuple[str, bytes]]:
    """`count` (topic, payload) made from valid_inputs(): flipped bytes, a truncation, an extension, a splice of two
    of them, a 32-bit word set to an extreme, or deep JSON nesting."""
    base = valid_inputs()
    extremes = np.array([0, 1, 2**31 - 1, 2**31, 2**32 - 1], dtype=np.uint32)
    for k in range(count):
        topic, payload = base[rng.integers(len(base))]
        b = bytearray(payload)
        op = k % 6
        if op == 0:
            for i in rng.integers(0, len(b), rng.integers(1, 9)):
                b[i] = rng.integers(256)
        elif op == 1:
            del b[rng.integers(0, len(b)):]
        elif op == 2:
            b += rng.bytes(int(rng.integers(1, 256)))
        elif op == 3:
            other = base[rng.integers(len(base))][1]
            cut = int(rng.integers(0, min(len(b), len(other))))
            b = b[:cut] + other[cut:]
        elif op == 4 and len(b) >= 8:
            i = 4 * int(rng.integers(1, len(b) // 4))
            b[i:i + 4] = extremes[rng.integers(len(extremes))].tobytes()
        else:
            depth = int(rng.integers(1, 100_000))
            topic, b = Input.LANDMARKS, bytearray(b"[" * depth + b"]" * depth)
        yield topic, bytes(b)


def generate(count: int, sink: Callable[[str, bytes], None], seed: int = 0) -> None:
    """`count` inputs, each handed to sink(topic, payload): 2/5 PointCloud2 from hypothesis, 2/5 CDR mutations,
    1/5 JSON documents."""
    clouds, mutated = 2 * count // 5, 2 * count // 5
    _run(point_clouds(), Input.SCAN, sink, clouds, seed)
    for topic, payload in mutations(mutated, np.random.default_rng(seed)):
        sink(topic, payload)
    _run(_json_documents(), Input.LANDMARKS, sink, count - clouds - mutated, seed)


def fuzz_decoders(count: int, echo: Callable = print, seed: int = 0) -> dict:
    """`count` inputs of generate() fed to the decoders; the tally's summary."""
    tally = Tally()
    t0 = time.perf_counter()
    generate(count, tally.feed, seed)
    echo(f"fuzz: {tally.inputs} inputs to the decoders in {time.perf_counter() - t0:.0f} s, "
         f"{sum(tally.crashes.values())} crashes, {tally.hangs} hangs ({len(tally.retimed)} slow once, fast alone)")
    return tally.summary()


def fuzz_service(session, prefix: str, count: int, echo: Callable = print, seed: int = 1,
                 timeout: float = 10.0) -> dict:
    """`count` inputs of generate() put one at a time on robot `fuzz`'s keys of a live service (over `session`),
    each waited for until its status comes (a hang when none comes within `timeout` s). Every rejection must carry
    a code other than INTERNAL_ERROR (a crash); at the end the service must still answer `<prefix>/map/info`. Run
    the service with service.max_scan_rate 0, or most scans are RATE_LIMITED before they are decoded."""
    import threading

    from fieldloc.service.transport.codecs import decode_json as status_json

    statuses, cond = [], threading.Condition()

    def on_status(sample):
        with cond:
            statuses.append(status_json(sample.payload.to_bytes(), Code.STATUS_INVALID, "status"))
            cond.notify_all()

    sub = session.declare_subscriber(f"{prefix}/fuzz/status", on_status)
    publishers = {t: session.declare_publisher(f"{prefix}/fuzz/{t}") for t in (Input.SCAN, Input.INITIALPOSE, Input.LANDMARKS)}
    tally = {"inputs": 0, "crashes": 0, "hangs": 0, "uncoded": 0}
    codes: Counter = Counter()
    inputs: list[tuple[str, bytes]] = []
    generate(count, lambda topic, payload: inputs.append((topic, payload[:1 << 20])), seed)
    t0 = time.perf_counter()
    try:
        for topic, payload in inputs:
            with cond:
                n = len(statuses)
            publishers[topic].put(payload)
            tally["inputs"] += 1
            with cond:
                if not cond.wait_for(lambda: len(statuses) > n, timeout):
                    tally["hangs"] += 1
                    continue
                status = statuses[n]
            error = status["last_error"]
            if error is not None:
                codes[error.get("code")] += 1
                tally["crashes"] += error.get("code") == Code.INTERNAL_ERROR
                tally["uncoded"] += not error.get("code")
        alive = any(r.ok is not None for r in session.get(f"{prefix}/map/info", timeout=timeout))
    finally:
        sub.undeclare()
        for p in publishers.values():
            p.undeclare()
    echo(f"fuzz: {tally['inputs']} inputs to the live service in {time.perf_counter() - t0:.0f} s, "
         f"{tally['crashes']} crashes, {tally['hangs']} hangs; it {'still answers' if alive else 'DOES NOT ANSWER'}")
    return tally | {"alive": alive, "rejected": dict(codes.most_common())}
