"""Crash-safe state, limits and faults of the service (real Zenoh sessions on 127.0.0.1): the trajectory log and
its torn last line, checkpoints, a SIGKILLed `fieldloc serve` resuming its robot, a failing disk, the limits
(payload, rate, robots), a stale robot freed and resumed, a router restart, and a missing or corrupt map."""

import os
import signal
import subprocess
import threading
import time
from contextlib import contextmanager

import numpy as np
import pytest
from test_service import fieldloc, wait_for

from fieldloc.matching.cloud import write_pcd
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.se3 import pose_error
from fieldloc.service.config import Config
from fieldloc.service.server import Server, map_info
from fieldloc.service.transport.client import Client
from fieldloc.service.transport.codecs import decode_pose, encode_pose
from fieldloc.service.transport.journal import Journal, read_trajectory
from fieldloc.service.transport.session import free_port, open_session, zenoh_config

from conftest import ROOT
from conftest import fieldloc as run_fieldloc

pytestmark = pytest.mark.slow


def pose(x: float, stamp: float) -> bytes:
    T = np.eye(4)
    T[0, 3] = x
    return encode_pose(T, np.eye(6) * 0.01, stamp)


def test_trajectory_log_drops_a_torn_last_line_and_checkpoints_the_last_tracking_pose(tmp_path):
    journal = Journal(tmp_path, sync_s=0.0)
    journal.record("r", pose(1.0, 1.0), "TRACKING")
    journal.record("r", pose(2.0, 2.0), "TRACKING")
    journal.record("r", pose(3.0, 3.0), "LOST")
    journal.close()
    log = tmp_path / "r.tum"
    rows = read_trajectory(log)
    assert [(stamp, T[0, 3], state) for stamp, T, state in rows] == [(1.0, 1.0, "TRACKING"), (2.0, 2.0, "TRACKING"),
                                                                      (3.0, 3.0, "LOST")]
    kept = Journal(tmp_path, sync_s=0.0).checkpoint("r", max_age=60.0)
    assert decode_pose(kept).T[0, 3] == 2.0  # the last TRACKING pose, not the LOST one
    assert Journal(tmp_path, sync_s=0.0).checkpoint("r", max_age=0.0) is None  # too old
    text = log.read_text()
    log.write_text(text[: len(text) - 20])  # the process died in the middle of the last line
    assert [T[0, 3] for _, T, _ in read_trajectory(log)] == [1.0, 2.0]
    log.write_text(text.replace(" TRACKING\n", " 7 TRACKING\n", 1))
    with pytest.raises(FieldlocError) as e:
        read_trajectory(log)
    assert e.value.code == "STATE_LOG_CORRUPT" and "r.tum:1" in e.value.message


def test_a_state_dir_that_cannot_be_made_is_one_error(tmp_path):
    (tmp_path / "file").write_text("")
    with pytest.raises(FieldlocError) as e:
        Journal(tmp_path / "file" / "state", sync_s=0.5)
    assert e.value.code == "STATE_DIR_UNWRITABLE" and "file/state" in e.value.message


@contextmanager
def service(sim_street, **settings):
    _, points, field, _ = sim_street
    config = Config.model_validate({"service": {"processes": 0, **settings}})
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(zenoh_config("peer", listen=[endpoint])) as session, \
            Server(session, field, config, map_info(points, field), points) as server:
        yield endpoint, server


def test_a_failing_disk_is_in_the_status_and_poses_still_flow(sim_street, tmp_path):
    ds = sim_street[0]
    (tmp_path / "r.tum").symlink_to("/dev/full")  # every write: ENOSPC
    with service(sim_street, state_dir=str(tmp_path)) as (endpoint, server), Client(endpoint, robot="r") as client:
        client.wait_for_service()
        statuses, poses = [], []
        client.on_status(statuses.append)
        client.on_pose(poses.append)
        client.set_initial_pose(ds.poses[1])
        wait_for(lambda: statuses)
        for k, i in enumerate((1, 2, 3)):
            client.publish_scan(ds.scan(i), 1.0 + k)
            wait_for(lambda: len(poses) == k + 1, timeout=60)
        wait_for(lambda: statuses[-1]["input"] == "scan" and statuses[-1]["scans_processed"] == 3)
        s = statuses[-1]
        assert s["state"] == "TRACKING" and s["last_error"] is None
        assert s["state_log"]["code"] == "STATE_LOG_FAILED" and "r.tum" in s["state_log"]["message"]
        assert s["state_log_failures"] == 3
        assert pose_error(ds.poses[3], poses[-1].T_map_base)[0] < 0.5


def test_limits_reject_with_a_code_and_a_count(sim_street):
    ds = sim_street[0]
    with service(sim_street, max_scan_rate=2, max_payload_bytes=100_000, max_robots=1) as (endpoint, server), \
            Client(endpoint, robot="r") as client, Client(endpoint, robot="other") as other:
        client.wait_for_service()
        statuses, refused = [], []
        client.on_status(statuses.append)
        other.on_status(refused.append)
        client.publish_scan(ds.scan(1)[:10_000], 1.0)  # 120 kB
        wait_for(lambda: statuses)
        assert statuses[0]["last_error"]["code"] == "PAYLOAD_TOO_LARGE" and statuses[0]["stamp"] is None
        assert "100000" in statuses[0]["last_error"]["message"]
        for k in range(3):  # within 1 s: the third is over the rate (the first two fail to decode, quickly)
            client.publish_raw("scan", b"not CDR")
            wait_for(lambda: len(statuses) == k + 2)
        assert [s["last_error"]["code"] for s in statuses[1:]] == ["DECODE_FAILED", "DECODE_FAILED", "RATE_LIMITED"]
        time.sleep(1.0)
        client.publish_raw("scan", b"not CDR")  # a second later: accepted again
        wait_for(lambda: len(statuses) == 5)
        last = statuses[-1]
        assert last["last_error"]["code"] == "DECODE_FAILED"
        assert last["rejected"] == {"PAYLOAD_TOO_LARGE": 1, "RATE_LIMITED": 1}
        assert (last["scans_received"], last["scans_rejected"]) == (5, 5)
        other.wait_for_service()
        other.publish_raw("initialpose", pose(0.0, 0.0))  # a second robot beyond max_robots 1
        wait_for(lambda: refused)
        assert refused[0]["state"] == "REFUSED" and refused[0]["last_error"]["code"] == "TOO_MANY_ROBOTS"
        assert client.robots() == ["r"]


def test_a_silent_robot_goes_stale_and_resumes_when_it_comes_back(sim_street, tmp_path):
    ds = sim_street[0]
    with service(sim_street, stale_after=1.0, state_dir=str(tmp_path), state_sync=0.05) as (endpoint, server), \
            Client(endpoint, robot="r") as client:
        client.wait_for_service()
        statuses = []
        client.on_status(statuses.append)
        client.set_initial_pose(ds.poses[1])
        client.publish_scan(ds.scan(1), 1.0)
        wait_for(lambda: any(s["input"] == "scan" for s in statuses), timeout=60)
        wait_for(lambda: statuses[-1]["state"] == "STALE", timeout=10)
        assert statuses[-1]["input"] == "stale" and client.robots() == []
        assert (tmp_path / "r.checkpoint.json").is_file() and len(read_trajectory(tmp_path / "r.tum")) == 1
        n = len(statuses)
        client.publish_scan(ds.scan(2), 2.0)  # it comes back: resumed from its checkpoint, counters from zero
        wait_for(lambda: len(statuses) >= n + 2, timeout=60)
        assert [s["input"] for s in statuses[n:n + 2]] == ["resume", "scan"]
        assert statuses[n + 1]["state"] == "TRACKING" and statuses[n + 1]["scans_received"] == 1


def serve(map_file, config_file, endpoint):
    proc = subprocess.Popen(fieldloc("serve", "--map", map_file, "--listen", endpoint, "--config", config_file),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    lines = []
    threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True).start()
    wait_for(lambda: any("listening on" in line for line in lines) or proc.poll() is not None, timeout=120)
    assert any("listening on" in line for line in lines), lines
    return proc, lines


@pytest.mark.parametrize("processes", [0, 2])  # the trackers in the service's process, or in two children
def test_a_killed_service_resumes_its_robot_from_the_checkpoint(sim_street, tmp_path, processes):
    """SIGKILL `fieldloc serve` while a robot streams: its log holds every pose it published, and the restarted
    service resumes the robot from its checkpoint: TRACKING on its first scan, no initial pose sent."""
    ds, points, _, _ = sim_street
    write_pcd(tmp_path / "map.pcd", points)
    config = tmp_path / "config.yaml"
    config.write_text(f"service: {{processes: {processes}, state_dir: {tmp_path / 'state'}, state_sync: 0.05}}\n")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc, _ = serve(tmp_path / "map.pcd", config, endpoint)
    try:
        with Client(endpoint, robot="r") as client:
            client.wait_for_service()
            poses, statuses = [], []
            client.on_pose(poses.append)
            client.on_status(statuses.append)
            client.set_initial_pose(ds.poses[1])
            wait_for(lambda: statuses, timeout=60)
            for k, i in enumerate((1, 2, 3, 4)):
                client.publish_scan(ds.scan(i), 1.0 + k)
                wait_for(lambda: len(poses) == k + 1, timeout=60)
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=10)
        logged = [stamp for stamp, _, _ in read_trajectory(tmp_path / "state" / "r.tum")]
        assert logged == [p.stamp for p in poses]
        proc, lines = serve(tmp_path / "map.pcd", config, endpoint)
        assert any("robot r: resuming from its checkpoint" in line for line in lines), lines
        with Client(endpoint, robot="r") as client:
            client.wait_for_service()
            wait_for(lambda: (client.state() or {}).get("input") == "resume", timeout=30)
            assert client.state()["state"] == "TRACKING"
            got = []
            client.on_pose(got.append)
            t0 = time.monotonic()
            client.publish_scan(ds.scan(5), 5.0)
            wait_for(lambda: got, timeout=30)
            resume_s = time.monotonic() - t0
            print(f"restart: first scan after the restart TRACKING {resume_s:.2f} s after it was sent")
            assert client.state()["state"] == "TRACKING" and resume_s < 2.0
            assert pose_error(ds.poses[5], got[0].T_map_base)[0] < 0.5
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()


def router(endpoint):
    proc = subprocess.Popen(fieldloc("router", "--listen", endpoint), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    assert "listening on" in proc.stdout.readline()
    return proc


def test_service_and_robot_reconnect_after_a_router_restart(sim_street):
    """The service (a peer) and a robot (a client) both connect to a `fieldloc router`; the router is killed and,
    some seconds later, restarted on the same port: both sessions come back by themselves and poses flow again
    within 5 s of the new router listening."""
    ds, points, field, _ = sim_street
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = router(endpoint)
    try:
        with open_session(zenoh_config("peer", connect=[endpoint])) as session, \
                Server(session, field, Config.model_validate({"service": {"processes": 0}}),
                       map_info(points, field), points), Client(endpoint, robot="r") as client:
            client.wait_for_service()
            poses = []
            client.on_pose(poses.append)
            client.set_initial_pose(ds.poses[1])
            client.publish_scan(ds.scan(1), 1.0)
            wait_for(lambda: poses, timeout=60)
            proc.kill()
            proc.wait()
            time.sleep(4.0)  # an outage of some seconds: the sessions' retries have backed off to their longest
            stamp = 2.0
            proc = router(endpoint)
            t0 = time.monotonic()
            while not len(poses) > 1 and time.monotonic() - t0 < 10:
                client.publish_scan(ds.scan(2), stamp)  # the scan that gets through is tracked from scan 1
                stamp += 0.1
                time.sleep(0.1)
            reconnect_s = time.monotonic() - t0
            print(f"router restart: poses again {reconnect_s:.2f} s after the router listened")
            assert len(poses) > 1 and reconnect_s < 5.0
    finally:
        proc.kill()
        proc.wait()


def test_a_missing_or_corrupt_map_is_one_clear_error(tmp_path):
    (tmp_path / "bad.pcd").write_text("garbage\n")
    for map_file, code in ((tmp_path / "missing.pcd", "MAP_UNREADABLE"), (tmp_path / "bad.pcd", "CLOUD_UNREADABLE")):
        r = run_fieldloc("serve", "--map", map_file, "--listen", f"tcp/127.0.0.1:{free_port()}")
        assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
        assert r.stderr.startswith(f"fieldloc: error: {code}: {map_file}")


def test_a_corrupt_field_cache_is_rebuilt_with_one_warning(sim_street, tmp_path):
    """`fieldloc serve` on a good map whose cached field is garbage: one warning naming the cache, then it serves."""
    write_pcd(tmp_path / "map.pcd", sim_street[1])
    cache = tmp_path / "map.pcd.field.npz"
    cache.write_bytes(b"PK\x03\x04 not a zip file")
    config = tmp_path / "config.yaml"
    config.write_text("service: {processes: 0}\n")
    proc, lines = serve(tmp_path / "map.pcd", config, f"tcp/127.0.0.1:{free_port()}")
    try:
        warnings = [line for line in lines if "FIELD_CACHE_INVALID" in line]
        assert len(warnings) == 1 and str(cache) in warnings[0] and "rebuilding" in warnings[0], lines
        assert any("field built" in line for line in lines)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
