"""The service over real Zenoh sessions on 127.0.0.1 (multicast scouting off, a fresh port per test): the round trip
with a real map, read back with rosbags in the test, every bad input, several robots at once, latest-only drops,
and `fieldloc serve` / `fieldloc replay` as processes with a clean shutdown."""

import json
import os
import signal
import subprocess
import threading
import time
from contextlib import ExitStack, contextmanager
from types import SimpleNamespace

import numpy as np
import pytest
import zenoh
from rosbags.typesys import Stores, get_typestore
from test_codecs import FIELDS, LAYOUT, cloud, records

from fieldloc.matching.cloud import write_pcd
from fieldloc.matching.field import LikelihoodField
from fieldloc.matching.maps import merge_scans
from fieldloc.service.bench.children import command
from fieldloc.service.config import Config
from fieldloc.service.datasets.kitti import write_kitti_poses
from fieldloc.service.datasets.synthetic import simulate_dataset
from fieldloc.service.server import Server, map_info
from fieldloc.service.transport.client import Client
from fieldloc.service.transport.codecs import encode_landmarks, encode_pose, encode_scan
from fieldloc.service.transport.replay import Recorder, replay
from fieldloc.service.transport.session import free_port, open_session, zenoh_config

from conftest import ROOT

pytestmark = pytest.mark.slow

ts = get_typestore(Stores.ROS2_HUMBLE)
STATUS_KEYS = {"robot", "state", "stamp", "score", "inlier_fraction", "latency_ms", "scans_received",
               "scans_processed", "scans_dropped", "scans_rejected", "last_error"}


@pytest.fixture(scope="module")
def street(tmp_path_factory):
    """12 simulated scans of the synthetic street; the map of the even ones, its field, and all as a dataset."""
    scans, poses = simulate_dataset(12, seed=0)
    config = Config()
    map_points = merge_scans(zip(scans[0::2], poses[0::2]), config.map.voxel, config.preprocess.min_range,
                             config.preprocess.max_range)
    root = tmp_path_factory.mktemp("street")
    (root / "scans").mkdir()
    for i, points in enumerate(scans):
        write_pcd(root / "scans" / f"{i:06d}.pcd", points)
    write_kitti_poses(root / "poses.txt", poses)
    (root / "times.txt").write_text("".join(f"{0.1 * i:.1f}\n" for i in range(len(scans))))
    write_pcd(root / "map.pcd", map_points)
    return SimpleNamespace(scans=scans, poses=poses, map_points=map_points, root=root,
                           field=LikelihoodField.build(map_points, config.field))


@contextmanager
def service(street, config: Config | None = None, warm_up: bool = False):
    """The service in-process on an embedded peer at a fresh port; yields (endpoint, server). With `warm_up` its
    trackers warm up before the first input, as `fieldloc serve`'s do."""
    config = config or Config()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(zenoh_config("peer", listen=[endpoint])) as session, \
            Server(session, street.field, config, map_info(street.map_points, street.field),
                   street.map_points if warm_up else None) as server:
        yield endpoint, server


class Raw:
    """A Zenoh session of the test's own (client mode, multicast off) that records payloads on a key."""

    def __init__(self, endpoint: str, key_expr: str):
        config = zenoh.Config()
        config.insert_json5("mode", '"client"')
        config.insert_json5("connect/endpoints", json.dumps([endpoint]))
        config.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(config)
        self.samples: list[tuple[str, bytes]] = []
        self.session.declare_subscriber(key_expr, lambda s: self.samples.append((str(s.key_expr),
                                                                                 s.payload.to_bytes())))

    def ready(self):
        """Once a query through this session is answered, its subscription has reached the service too."""
        assert list(self.session.get("fieldloc/map/info", timeout=5.0))

    def __enter__(self):
        return self

    def __exit__(self, *_):
        self.session.close()


def wait_for(predicate, timeout: float = 20.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(0.01)
    raise AssertionError("timed out")


def test_round_trip_with_a_real_map(street):
    with service(street) as (endpoint, server), Client(endpoint, robot="r1") as client, \
            Raw(endpoint, "fieldloc/r1/*") as raw:
        raw.ready()
        info = client.wait_for_service()
        assert info["points"] == len(street.map_points) and info["frame_id"] == "map"
        assert np.allclose(info["bounds"]["min"], street.map_points.min(axis=0))
        statuses = []
        client.on_status(statuses.append)
        client.set_initial_pose(street.poses[1])
        wait_for(lambda: statuses)
        assert statuses[0]["input"] == "initialpose" and statuses[0]["state"] == "TRACKING"
        sent = {}
        for k, i in enumerate(range(1, 12, 2)):
            stamp = (1_700_000_000 + i, 123_456_789)  # exact on the wire, beyond float64's ns resolution
            sent[stamp] = i
            client.publish_scan(street.scans[i], stamp)
            wait_for(lambda: len(statuses) == k + 2)
        wait_for(lambda: sum(key == "fieldloc/r1/pose" for key, _ in raw.samples) == 6)
        poses = [ts.deserialize_cdr(p, "geometry_msgs/msg/PoseWithCovarianceStamped")
                 for key, p in raw.samples if key == "fieldloc/r1/pose"]
        assert len(poses) == 6
        for msg in poses:
            stamp = (msg.header.stamp.sec, msg.header.stamp.nanosec)
            T_gt = street.poses[sent.pop(stamp)]
            assert msg.header.frame_id == "map"
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            assert np.linalg.norm([p.x - T_gt[0, 3], p.y - T_gt[1, 3], p.z - T_gt[2, 3]]) < 0.3
            yaw = np.arctan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))
            assert abs(np.angle(np.exp(1j * (yaw - np.arctan2(T_gt[1, 0], T_gt[0, 0]))))) < np.radians(1)
            cov = msg.pose.covariance.reshape(6, 6)
            assert np.allclose(cov, cov.T) and np.linalg.eigvalsh(cov).min() > 0
            assert cov[:3, :3].trace() < 0.1 and cov[3:, 3:].trace() < 0.01  # m², rad²: translation comes first
        assert not sent
        status = [json.loads(s) for key, s in raw.samples if key == "fieldloc/r1/status"][-1]
        assert STATUS_KEYS <= set(status) and status["last_error"] is None and status["state"] == "TRACKING"
        assert status == statuses[-1] and status["stamp"] == 1_700_000_011 + 123_456_789 * 1e-9 and status["scans_processed"] == 6
        assert status["latency_ms"] >= status["step_ms"] > 0 and 0.5 < status["inlier_fraction"] <= 1
        assert client.robots() == ["r1"] and client.state("r1") == status and client.state("ghost") is None


def test_every_bad_input_gets_a_code_and_the_service_goes_on(street, caplog):
    config = Config.model_validate({"preprocess": {"max_points": 70_000}})
    with service(street, config) as (endpoint, server), Client(endpoint, robot="bad") as client, \
            Raw(endpoint, "fieldloc/bad/pose") as raw:
        raw.ready()
        client.wait_for_service()
        statuses = []
        client.on_status(statuses.append)

        def send(topic, payload, code):
            n = len(statuses)
            client.publish_raw(topic, payload)
            wait_for(lambda: len(statuses) > n)
            status = statuses[-1]
            assert (status["last_error"] or {}).get("code") == code, status
            return status

        scan = street.scans[1]
        r = records(40)
        assert send("scan", encode_scan(scan, 1.0), "NO_INITIAL_POSE")["state"] == "WAITING_FOR_POSE"
        send("initialpose", b"\x00\x01\x00\x00garbage", "DECODE_FAILED")
        send("initialpose", encode_pose(street.poses[1], np.eye(6), 0.0, frame_id="odom"), "POSE_FRAME")
        assert send("initialpose", encode_pose(street.poses[1], np.eye(6) * 0.01, 0.0), None)["state"] == "TRACKING"
        send("scan", b"\x00\x01\x00\x00\x07\x00", "DECODE_FAILED")
        send("scan", b"not CDR at all", "DECODE_FAILED")
        send("scan", cloud([f for f in FIELDS if f[0] != "z"], LAYOUT, r), "SCAN_FIELDS")
        send("scan", cloud(FIELDS, LAYOUT, r, data=np.zeros(100, np.uint8)), "SCAN_SIZE")
        nan = r.copy()
        nan["z"] = np.nan
        send("scan", cloud(FIELDS, LAYOUT, nan, dense=False), "SCAN_NONFINITE")
        send("scan", cloud(FIELDS, LAYOUT, r[:0]), "SCAN_EMPTY")
        send("scan", encode_scan(np.ones((70_001, 3), np.float32), 1.5), "SCAN_TOO_LARGE")
        good = send("scan", encode_scan(scan, 2.0), None)
        assert good["stamp"] == 2.0 and good["state"] == "TRACKING"
        send("scan", encode_scan(scan, 1.9), "STAMP_BACKWARDS")
        send("scan", encode_scan(scan, 2.0), "STAMP_BACKWARDS")
        send("landmarks", b'{"stamp": 2.0, "observations": [', "LANDMARKS_INVALID")
        send("landmarks", b'{"stamp": 2.0, "sightings": []}', "LANDMARKS_INVALID")
        send("landmarks", encode_landmarks(2.0, [{"id": "7", "range": 4.0, "bearing": 0.3, "sigma_range": 0.1,
                                                  "sigma_bearing": 0.02}]), "LANDMARKS_UNUSED")
        for robot in ("bad.id", "map"):  # no robot can be named: a log line, nothing else
            client.session.put(f"fieldloc/{robot}/scan", encode_scan(scan, 3.0))
        wait_for(lambda: caplog.text.count("ROBOT_ID_INVALID") >= 2)
        last = send("scan", encode_scan(scan, 3.0), None)
        assert (last["scans_received"], last["scans_processed"], last["scans_rejected"], last["scans_dropped"]) == \
            (12, 2, 10, 0)
        assert last["messages_rejected"] == 5 and client.robots() == ["bad"]
        # every accepted scan: exactly one answer; a pose only for the processed ones
        assert sum(s["input"] == "scan" for s in statuses) == 12 and len(raw.samples) == 2


@pytest.mark.parametrize("processes", [0, 2])  # the trackers in the service's process, or in two children
def test_robots_at_once_and_latest_only(street, processes):
    config = Config.model_validate({"service": {"processes": processes}})
    # warmed up, as `fieldloc serve` is: a tracker process loading its compiled kernels at its first scan would
    # drop the robots' first scans on a slow machine, which is not what this test is about
    with service(street, config, warm_up=True) as (endpoint, server), ExitStack() as stack:
        clients = {name: stack.enter_context(Client(endpoint, robot=name)) for name in ("a", "b", "c")}
        recorders = {name: Recorder(c) for name, c in clients.items()}
        c_statuses = []
        clients["c"].on_status(c_statuses.append)
        clients["a"].wait_for_service()
        streams = {"a": [(i, street.scans[i], 0.1 * i, street.poses[i]) for i in range(1, 12, 2)],
                   "b": [(i, street.scans[i], 50.0 + 0.1 * k, street.poses[i]) for k, i in enumerate(range(10, 1, -2))]}
        baselines = {"a": recorders["a"].start(clients["a"], "a", street.poses[1]),
                     "b": recorders["b"].start(clients["b"], "b", street.poses[10]),
                     "c": recorders["c"].start(clients["c"], "c", street.poses[5])}
        threads = [threading.Thread(target=replay, args=(clients[n], n, streams[n], 10.0, recorders[n]))
                   for n in ("a", "b")]
        for t in threads:
            t.start()
        # robot c floods: 12 scans back to back, faster than any tracker
        burst = [encode_scan(street.scans[5], 100.0 + 0.01 * k) for k in range(12)]
        for payload in burst:
            clients["c"].publish_raw("scan", payload)
        for t in threads:
            t.join()
        for n in ("a", "b"):
            recorders[n].settle({n: baselines[n]})
        wait_for(lambda: (lambda s: s["scans_received"] == 12 and s["scans_processed"] + s["scans_rejected"]
                          + s["scans_dropped"] == 12)(clients["c"].state() or {"scans_received": 0}))
        for n in ("a", "b"):
            answers = list(recorders[n].answers.values())
            status = recorders[n].statuses[n]
            poses = [a for a in answers if a.pose is not None]
            assert len(poses) + status["scans_dropped"] == len(answers) == len(streams[n]) and len(poses) >= 3
            for a in poses:  # each its own trajectory: a mix-up would be metres off
                assert np.linalg.norm(a.pose.T_map_base[:3, 3] - a.T_gt[:3, 3]) < 0.3, (n, a.index)
        c = clients["c"].state()
        assert c["scans_dropped"] >= 5 and c["scans_rejected"] == 0
        assert c["stamp"] == pytest.approx(100.11)  # the newest scan is never the one dropped
        scan_statuses = [s for s in c_statuses if s["input"] == "scan"]
        assert len(scan_statuses) == c["scans_processed"] == 12 - c["scans_dropped"]  # one answer each
    assert not [t for t in threading.enumerate() if t.name.startswith("fieldloc-")]


def test_tracker_processes_and_one_dying(street):
    """service.processes 2: robots a and c tracked in one child process, b in the other; killing a's child answers
    a's next scan TRACKER_DIED and starts a new child, while a and c move to the other process and resume there
    from their last published poses, without waiting for it; b is left alone."""
    config = Config.model_validate({"service": {"processes": 2}})
    with service(street, config) as (endpoint, server), ExitStack() as stack:
        clients = {n: stack.enter_context(Client(endpoint, robot=n)) for n in ("a", "b", "c")}
        statuses = {n: [] for n in clients}
        for n, c in clients.items():
            c.on_status(statuses[n].append)
        clients["a"].wait_for_service()
        assert len({lane.pid for lane in server.lanes}) == 2

        def send(n, i, stamp, expect):
            count = len(statuses[n])
            clients[n].publish_scan(street.scans[i], stamp)
            wait_for(lambda: len(statuses[n]) > count)
            s = statuses[n][count]  # its answer (a resume may follow at once)
            assert (s["last_error"] or {}).get("code") == expect and s["stamp"] == pytest.approx(stamp), s
            return s

        for n, first in (("a", 1), ("b", 2), ("c", 9)):
            clients[n].set_initial_pose(street.poses[first])
            wait_for(lambda: statuses[n] and statuses[n][-1]["state"] == "TRACKING")
            for k, i in enumerate(range(first, 12, 2)):
                send(n, i, 1.0 + k, None)
        assert {server.robots["a"].lane, server.robots["b"].lane} == {0, 1}
        assert server.robots["c"].lane == server.robots["a"].lane
        dead, alive = server.robots["a"].lane, server.robots["b"].lane
        lane = server.lanes[dead]
        old_pid = lane.pid
        os.kill(old_pid, signal.SIGKILL)
        t0 = time.monotonic()
        died = send("a", 5, 10.0, "TRACKER_DIED")
        assert died["state"] == "WAITING_FOR_POSE" and lane.pid != old_pid
        wait_for(lambda: statuses["a"][-1]["input"] == "resume")
        assert statuses["a"][-1]["state"] == "TRACKING" and statuses["a"][-1]["reason"] == "resumed"
        back = send("a", 11, 11.0, None)  # where it was last published: tracked on in the other process
        assert time.monotonic() - t0 < 5.0  # not after a new child's start-up (about 8 s here)
        assert server.robots["a"].lane == server.robots["c"].lane == alive
        assert back["state"] == "TRACKING" and back["inlier_fraction"] > 0.8
        wait_for(lambda: statuses["c"][-1]["input"] == "resume")  # c had no input in hand, resumed all the same
        assert send("c", 11, 12.0, None)["state"] == "TRACKING"
        send("b", 10, 10.0, None)  # the other process kept its track
        assert not [s for s in statuses["b"] if s["input"] == "resume"]
        s = statuses["a"][-1]
        assert s["scans_rejected"] == 1 and s["scans_processed"] == 7
    assert not [t for t in threading.enumerate() if t.name.startswith("fieldloc-")]


def fieldloc(*args):
    return command(*args)


def start_serve(street):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen(fieldloc("serve", "--map", street.root / "map.pcd", "--listen", endpoint),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    lines = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
    reader.start()
    wait_for(lambda: any("listening on" in line for line in lines) or proc.poll() is not None, timeout=60)
    assert any(f"listening on {endpoint}" in line for line in lines), lines
    return proc, endpoint, lines, reader


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_serve_replay_and_clean_shutdown(street, tmp_path, sig):
    proc, endpoint, lines, reader = start_serve(street)
    try:
        if sig == signal.SIGTERM:
            out = tmp_path / "replay.json"
            r = subprocess.run(fieldloc("replay", street.root, "--connect", endpoint, "--robot", "rp", "--offset", 1,
                                        "--every", 2, "--rate", 4, "--json", out), capture_output=True, text=True, cwd=ROOT,
                               timeout=120)
            assert r.returncode == 0, r.stderr
            result = json.loads(out.read_text())
            assert result["scans_sent"] == 6 and result["poses"] + result["dropped"] == 6 and result["poses"] >= 4
            assert result["unanswered"] == 0 and result["ate_rmse_m"] < 0.3
        proc.send_signal(sig)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    reader.join(timeout=5)
    assert lines[-1].strip() == "stopped", lines
    if sig == signal.SIGTERM:
        assert any("robot rp: first message" in line for line in lines)


def test_demo_two_robots_through_the_network():
    r = subprocess.run(fieldloc("demo", "--scans", "12", "--robots", "2"), capture_output=True, text=True, cwd=ROOT,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    summary = [line for line in r.stdout.splitlines() if line.startswith("summary")][0]
    assert "12 sent" in summary and "0 unanswered" in summary
    assert float(summary.split("ATE RMSE ")[1].split()[0]) < 0.2
    assert sum(line.startswith("robot1 ") for line in r.stdout.splitlines()) >= 4


def test_bench_service_smoke(kitti12, tmp_path):
    """`fieldloc bench-service` end to end on 12 real scans: 2 robots for 3 s, every accepted scan answered."""
    out = tmp_path / "bench-service.json"
    r = subprocess.run(fieldloc("bench-service", "--dataset", kitti12, "--robots", 2, "--rate", 2, "--seconds", 3,
                                "--json", out), capture_output=True, text=True, cwd=ROOT, timeout=300,
                       env={**os.environ, "FIELDLOC_CACHE": str(tmp_path / "cache")})
    assert r.returncode == 0, r.stderr
    result = json.loads(out.read_text())
    single, multi = result["single"], result["multi"]
    assert single["scans_sent"] == 6 and single["unanswered"] == 0 and single["answered"] + single["dropped"] == 6
    assert single["ate_rmse_m"] < 0.3
    assert multi["scans_sent"] == 12 and multi["seconds"] == 3 and multi["unanswered"] == 0
    # one resident and one proportional figure per tracker process (2 by default), MB
    assert len(result["memory_mb"]) == len(result["memory_pss_mb"]) == 2
    assert all(50 < pss < rss for rss, pss in zip(result["memory_mb"], result["memory_pss_mb"]))
    assert result["service_exit_code"] == 0


def test_bench_service_smoke_simulated_and_capacity(kitti12, tmp_path):
    """`--stream simulated --capacity` on a CI scale (2 Hz, 3 s runs, service.max_robots 3): the multi run streams
    the simulated stream, which bench-service made into FIELDLOC_CACHE; each stream's capacity is the robots of
    its last run that held, its runs counting up from 1 to the first that did not (or to the limit)."""
    out, cache = tmp_path / "bench-service.json", tmp_path / "cache"
    (tmp_path / "config.yaml").write_text("service:\n  max_robots: 3\n")
    r = subprocess.run(fieldloc("bench-service", "--dataset", kitti12, "--robots", 2, "--rate", 2, "--seconds", 3,
                                "--stream", "simulated", "--capacity", "--config", tmp_path / "config.yaml",
                                "--json", out), capture_output=True, text=True, cwd=ROOT, timeout=600,
                       env={**os.environ, "FIELDLOC_CACHE": str(cache)})
    assert r.returncode == 0, r.stderr
    result = json.loads(out.read_text())
    assert result["stream"] == "simulated" and result["multi"]["stream"] == "simulated"
    assert result["multi"]["scans_sent"] == 12 and result["multi"]["unanswered"] == 0
    assert result["single"]["scans_sent"] == 6
    assert [p.name.split("-")[0] for p in cache.iterdir() if p.is_dir()] == ["simulated"]
    for stream, limit in (("keyframes", 2), ("simulated", 3)):
        runs = [run for run in result["capacity_runs"] if run["stream"] == stream]
        held = [run["drop_rate"] <= 0.05 and run["latency_p99_ms"] <= 150 for run in runs]
        assert [run["robots"] for run in runs] == list(range(1, len(runs) + 1))
        assert all(held[:-1]) and (len(runs) == limit or not held[-1])
        assert result["capacity"][stream] == sum(held) and all(run["unanswered"] == 0 for run in runs)


def test_capacity_search_counts_up_to_the_first_count_that_fails():
    from fieldloc.service.bench.service import capacity_search

    def run(n, fails_at):
        return {"robots": n, "drop_rate": 0.2 if n >= fails_at else 0.01, "latency_p99_ms": 90.0}

    assert capacity_search(lambda n: run(n, 4), 10)[0] == 3 and len(capacity_search(lambda n: run(n, 4), 10)[1]) == 4
    assert capacity_search(lambda n: run(n, 1), 10)[0] == 0
    assert capacity_search(lambda n: run(n, 99), 5)[0] == 5
    slow = lambda n: {"robots": n, "drop_rate": 0.0, "latency_p99_ms": 151.0 if n == 2 else 50.0}  # noqa: E731
    assert capacity_search(slow, 10)[0] == 1


def test_back_and_forth():
    from fieldloc.service.bench.service import back_and_forth
    assert back_and_forth(4, 12) == [0, 1, 2, 3, 2, 1, 0, 1, 2, 3, 2, 1]
    assert back_and_forth(1, 3) == [0, 0, 0]
