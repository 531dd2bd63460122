"""The view (the `view` extra): the service's debug keys, `fieldloc view` of a service and `fieldloc demo --save`
read back with Rerun's own reader, `eval --record`, the bad inputs, and Rerun's web viewer in a real headless
Chromium during a demo (screenshot kept as an artifact)."""

import json
import os
import shutil
import signal
import socket
import subprocess
import threading
import time
from collections import Counter
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from fieldloc.matching.field import LikelihoodField
from fieldloc.matching.maps import merge_scans
from fieldloc.service.bench.children import command
from fieldloc.service.config import Config
from fieldloc.service.datasets.synthetic import simulate_dataset
from fieldloc.service.server import Server, debug_replies, map_info
from fieldloc.service.transport.client import Client
from fieldloc.service.transport.codecs import decode_scan, encode_pose, encode_scan
from fieldloc.service.transport.session import free_port, open_session, zenoh_config
from fieldloc.service.transport.track import Track

from conftest import ROOT, fieldloc

rerun = pytest.importorskip("rerun", reason="the view extra (rerun-sdk) is part of the test extra")
from rerun.chunk import RrdReader  # noqa: E402

pytestmark = pytest.mark.slow

CHROMIUM = Path("/usr/bin/chromium-headless-shell")


@pytest.fixture(scope="module")
def street():
    scans, poses = simulate_dataset(12, seed=0)
    config = Config()
    points = merge_scans(zip(scans[0::2], poses[0::2]), config.map.voxel, config.preprocess.min_range,
                         config.preprocess.max_range)
    return SimpleNamespace(scans=scans, poses=poses, map_points=points,
                           field=LikelihoodField.build(points, config.field))


def debug_config(rate: float = 2.0) -> Config:
    return Config.model_validate({"service": {"debug": True, "debug_rate": rate, "processes": 0}})


def rows(path: Path) -> Counter:
    """Rows per entity of an .rrd file, read by Rerun's own reader."""
    counts = Counter()
    for chunk in RrdReader(path).stream():
        counts[chunk.entity_path] += chunk.num_rows
    return counts


def map_point_count(path: Path) -> int:
    for chunk in RrdReader(path).stream():
        if chunk.entity_path == "/map":
            batch = chunk.to_record_batch()
            column = next(c for c in batch.schema.names if c.endswith("positions"))
            return len(batch.column(column)[0].values)
    raise AssertionError(f"{path}: no /map")


def test_debug_scan_is_off_by_default_and_rate_limited_in_the_map_frame(street):
    T0 = street.poses[1]
    payload = encode_scan(street.scans[1], 0.1)
    off = Track("r", street.field, Config())
    off.handle("initialpose", encode_pose(T0, np.eye(6) * 1e-4, 0.0))
    assert off.handle("scan", payload).debug_scan is None
    on = Track("r", street.field, debug_config(rate=2.0))
    on.handle("initialpose", encode_pose(T0, np.eye(6) * 1e-4, 0.0))
    first = on.handle("scan", payload)
    second = on.handle("scan", encode_scan(street.scans[3], 0.3))  # within 0.5 s of the first: none
    assert first.pose is not None and second.pose is not None and second.debug_scan is None
    scan = decode_scan(first.debug_scan)
    assert scan.frame_id == "map" and scan.stamp == pytest.approx(0.1) and len(scan.points) <= 5000
    stride = -(-len(street.scans[1]) // 5000)
    expected = street.scans[1][::stride] @ T0[:3, :3].T + T0[:3, 3]
    assert np.abs(scan.points - expected).max() < 0.5  # the matched pose is within centimetres of the truth


def test_debug_map_replies(street, tmp_path):
    (tmp_path / "lm.csv").write_text("id,x,y,z\n7,1.0,2.0,0.5\n9,-3.0,4.0,1.0\n")
    assert debug_replies(street.map_points, Config()).keys() == {"cloud"}  # fusion off: no landmarks
    config = Config.model_validate({"service": {"debug": True, "debug_map_points": 1000},
                                    "fusion": {"enabled": True}, "landmarks": {"map": str(tmp_path / "lm.csv")}})
    replies = debug_replies(street.map_points, config)
    cloud = decode_scan(replies["cloud"], max_points=1 << 31)
    stride = -(-len(street.map_points) // 1000)
    assert cloud.frame_id == "map" and 500 < len(cloud.points) <= 1000
    assert np.array_equal(cloud.points, street.map_points[::stride].astype(np.float32))
    assert json.loads(replies["landmarks"]) == {"ids": ["7", "9"], "positions": [[1.0, 2.0, 0.5], [-3.0, 4.0, 1.0]]}


def test_view_of_a_service_records_map_poses_scans_and_counters(street, tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "service.rrd"
    config = debug_config(rate=100.0)
    with open_session(zenoh_config("peer", listen=[endpoint])) as session, \
            Server(session, street.field, config, map_info(street.map_points, street.field), street.map_points):
        view = subprocess.Popen(command("view", "--connect", endpoint, "--save", out, "--seconds", "6"),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        assert "recording to" in view.stdout.readline()  # connected and subscribed
        time.sleep(0.5)
        with Client(endpoint, robot="r1") as client:
            client.set_initial_pose(street.poses[1])
            time.sleep(0.3)
            for i in (1, 3, 5, 7):
                client.publish_scan(street.scans[i], 0.1 * i)
                time.sleep(0.3)
            client.publish_landmarks(0.75, [{"id": "7", "range": 4.2, "bearing": 0.3, "sigma_range": 0.1,
                                             "sigma_bearing": 0.02}])  # refused (fusion off), drawn all the same
            time.sleep(0.3)
        stdout, stderr = view.communicate(timeout=30)
    assert view.returncode == 0, stderr
    assert "4 poses, 4 scans" in stdout and "1 sightings" in stdout
    counts = rows(out)
    for entity in ("pose", "heading", "trail", "covariance", "scan"):
        assert counts[f"/robots/r1/{entity}"] == 4, (entity, counts)
    assert counts["/map"] == 1 and map_point_count(out) == len(street.map_points)  # under debug_map_points
    assert counts["/status/r1/scans_processed"] == 6  # the statuses of the initial pose, 4 scans, the landmarks'
    assert counts["/robots/r1/state"] == 1  # TRACKING throughout: one state change
    assert counts["/robots/r1/sightings"] == 1


def test_demo_recording_has_every_answer(tmp_path):
    out = tmp_path / "demo.rrd"
    r = fieldloc("demo", "--scans", "8", "--save", out)
    assert r.returncode == 0, r.stderr
    answered = [line for line in r.stdout.splitlines() if line.startswith("robot0 ") and "TRACKING" in line]
    counts = rows(out)
    assert len(answered) == 4 and counts["/robots/robot0/pose"] == 4 and counts["/robots/robot0/scan"] == 4
    assert counts["/status/robot0/latency_ms"] == 4 and map_point_count(out) > 10_000


def test_localize_save_records_the_offline_run(kitti12, tmp_path):
    assert fieldloc("map", "build", kitti12, "--every", "2", "-o", tmp_path / "map.pcd").returncode == 0
    r = fieldloc("localize", kitti12, "--map", tmp_path / "map.pcd", "--every", "2", "--offset", "1", "-o",
                 tmp_path / "traj.txt", "--save", tmp_path / "run.rrd")
    assert r.returncode == 0, r.stderr
    counts = rows(tmp_path / "run.rrd")
    assert counts["/robots/robot/pose"] == counts["/robots/robot/covariance"] == counts["/robots/robot/scan"] == 6
    assert counts["/map"] == 1 and counts["/status/robot/score"] == 6


def test_eval_record_writes_a_recording_per_run(kitti12, tmp_path):
    spec = tmp_path / "spec.yaml"
    spec.write_text(f"runs:\n  - name: k\n    dataset: {kitti12}\n    map: {{every: 2, offset: 0}}\n"
                    "    localize: {every: 2, offset: 1}\n")
    r = fieldloc("eval", spec, "--out", tmp_path / "out", "--record")
    assert r.returncode == 0, r.stderr
    counts = rows(tmp_path / "out" / "k" / "run.rrd")
    assert counts["/robots/k/pose"] == 6 and counts["/robots/k/scan"] == 6 and counts["/map"] == 1
    assert counts["/status/k/step_ms"] == 6 and (tmp_path / "out" / "k" / "trajectory.png").is_file()


def test_bad_input_is_one_line_naming_the_fix(tmp_path):
    port = free_port()
    r = fieldloc("view", "--connect", f"tcp/127.0.0.1:{port}", "--wait", "1", "--save", tmp_path / "x.rrd")
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1].startswith(
        f"fieldloc: error: SERVICE_UNREACHABLE: tcp/127.0.0.1:{port}: nothing to connect to within 1 s")
    with open_session(zenoh_config("peer", listen=[f"tcp/127.0.0.1:{port}"])):  # Zenoh there, no service
        r = fieldloc("view", "--connect", f"tcp/127.0.0.1:{port}", "--wait", "1", "--save", tmp_path / "x.rrd")
    assert r.returncode == 2 and r.stderr.strip().splitlines()[-1] == (
        f"fieldloc: error: SERVICE_UNREACHABLE: tcp/127.0.0.1:{port}: no fieldloc service answered fieldloc/map/info "
        "within 1 s")
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        taken = busy.getsockname()[1]
        r = fieldloc("view", "--web-port", taken)
        assert r.returncode == 2 and f"PORT_IN_USE: port {taken} on 127.0.0.1 is in use" in r.stderr
        assert "--web-port PORT" in r.stderr
        r = fieldloc("demo", "--view", "--web-port", free_port(), "--grpc-port", taken)
        assert r.returncode == 2 and "--grpc-port PORT" in r.stderr
    for args in (["view"], ["demo", "--view"], ["eval", "configs/eval/kitti00-shared.yaml", "--record"]):
        r = fieldloc(*args, without=["rerun"])  # as if the extra were not installed
        assert r.returncode == 2 and r.stderr.strip() == ("fieldloc: error: VIEW_NOT_INSTALLED: the view needs "
                                                          "rerun-sdk: pip install 'fieldloc[view]' (in a checkout: "
                                                          ".venv/bin/pip install '.[view]')"), (args, r.stderr)


def _browser_ready() -> str | None:
    try:
        import playwright  # noqa: F401
    except ImportError:
        return "playwright is not installed"
    return None if CHROMIUM.is_file() else f"{CHROMIUM} is missing (apt-get install chromium-headless-shell)"


def test_web_viewer_in_a_real_browser_shows_the_demo(tmp_path):
    """`fieldloc demo --view` in headless Chromium: the page is Rerun's viewer (no error page) and its canvas draws
    the map (the screenshot's 3D view is far from blank); the screenshot is kept (FIELDLOC_SCREENSHOT=1: docs/)."""
    missing = _browser_ready()
    if missing:
        if os.environ.get("CI"):
            pytest.fail(f"CI must run the browser test: {missing} (.ci/run installs both)")
        pytest.skip(missing)
    from PIL import Image
    from playwright.sync_api import sync_playwright

    web, grpc = free_port(), free_port()
    demo = subprocess.Popen(command("demo", "--scans", "12", "--view", "--web-port", web, "--grpc-port", grpc),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    deadline = threading.Timer(400, demo.kill)  # a hung demo fails the test (its output ends) instead of hanging it
    deadline.start()
    try:
        lines = []
        while not any("serving" in line for line in lines):  # the demo is done, the viewer stays up
            line = demo.stdout.readline()
            assert line, "".join(lines)
            lines.append(line)
        url = next(line.split("open ", 1)[1].strip() for line in lines if line.startswith("view: open "))
        assert url.startswith(f"http://127.0.0.1:{web}/?url=")
        shot = tmp_path / "view.png"
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=[
                "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"])
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            response = page.goto(url)
            assert response.status == 200 and page.title() == "Rerun Viewer"
            t0, spread = time.monotonic(), 0.0
            while time.monotonic() - t0 < 180:  # the wasm takes tens of seconds here: wait for the drawing
                time.sleep(3)
                page.screenshot(path=shot)
                image = np.asarray(Image.open(shot).convert("RGB"), dtype=float)
                view3d = image[60:580, 220:960]  # the 3D view of the default layout, left of the time series
                spread = view3d.std()
                colours = len(np.unique(view3d.reshape(-1, 3).astype(np.uint8), axis=0))
                if spread > 25 and colours > 500:
                    break
            body = page.inner_text("body").lower()
            browser.close()
        assert spread > 25 and colours > 500, f"blank 3D view after {time.monotonic() - t0:.0f} s: std {spread:.1f}"
        assert "error" not in body and "failed" not in body, body[:500]
        if os.environ.get("FIELDLOC_SCREENSHOT"):
            shutil.copy(shot, ROOT / "docs" / "view.png")
    finally:
        demo.send_signal(signal.SIGINT)
        out, _ = demo.communicate(timeout=30)
        deadline.cancel()
    assert demo.returncode == 0, out
