"""A cluster of real `fieldloc serve --cluster` processes behind a `fieldloc router` on 127.0.0.1: robots spread
over the instances, one instance SIGKILLed and its robots TRACKING again on the others from their last poses with no
wrong pose published as TRACKING; the bad inputs (another map under the same name, no router)."""

import os
import signal
import subprocess
import threading
import time
from collections import defaultdict

import numpy as np
import pytest
from test_service import wait_for

from fieldloc.matching.cloud import write_pcd
from fieldloc.matching.fieldcache import load_field
from fieldloc.matching.se3 import pose_error
from fieldloc.service.bench.children import command
from fieldloc.service.config import Config
from fieldloc.service.transport.client import Client
from fieldloc.service.transport.session import free_port

from conftest import ROOT

pytestmark = pytest.mark.slow

ROBOTS = [f"r{k}" for k in range(4)]


class Proc:
    """A fieldloc process whose output lines are collected as they come."""

    def __init__(self, *args):
        self.proc = subprocess.Popen(command(*args), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     cwd=ROOT, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.lines: list[str] = []
        self.reader = threading.Thread(target=lambda: self.lines.extend(self.proc.stdout), daemon=True)
        self.reader.start()

    def wait_line(self, text: str, timeout: float = 90.0) -> str:
        wait_for(lambda: any(text in line for line in self.lines) or self.proc.poll() is not None, timeout)
        line = next((line for line in self.lines if text in line), None)
        assert line is not None, self.lines
        return line

    def stop(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@pytest.fixture(scope="module")
def site(sim_street, tmp_path_factory):
    """A router and three instances of cluster `t` serving the street's map (trackers in the instance's process)."""
    _, points, _, _ = sim_street
    root = tmp_path_factory.mktemp("cluster")
    write_pcd(root / "map.pcd", points)
    load_field(root / "map.pcd", Config().field)  # cached beside the map once, loaded by every instance
    (root / "config.yaml").write_text("service:\n  processes: 0\n  workers: 1\n")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs = [Proc("router", "--listen", endpoint)]
    try:
        procs[0].wait_line("listening on")
        for _ in range(3):
            procs.append(Proc("serve", "--map", root / "map.pcd", "--cluster", "t", "--connect", endpoint,
                              "--config", root / "config.yaml"))
            procs[-1].wait_line("cluster t as instance")
        ids = {p.wait_line("as instance").split("as instance ")[1].split()[0]: p for p in procs[1:]}
        yield endpoint, root, ids
    finally:
        for p in reversed(procs):
            p.stop()


def test_another_map_under_the_same_name_is_refused(site, tmp_path):
    endpoint, root, _ = site
    other = tmp_path / "other.pcd"
    write_pcd(other, np.random.default_rng(0).uniform(0, 10, (2000, 3)).astype(np.float32))
    r = subprocess.run(command("serve", "--map", other, "--cluster", "t", "--connect", endpoint), cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert lines[-1].startswith("fieldloc: error: CLUSTER_MAP_MISMATCH") and "other.pcd" in lines[-1]
    assert str(root / "map.pcd") in lines[-1]


def test_no_router_is_an_error_not_a_solo_service(tmp_path):
    write_pcd(tmp_path / "m.pcd", np.random.default_rng(0).uniform(0, 10, (500, 3)).astype(np.float32))
    for mode in ("client", "peer"):
        r = subprocess.run(command("serve", "--map", tmp_path / "m.pcd", "--cluster", "t", "--mode", mode,
                                   "--connect", f"tcp/127.0.0.1:{free_port()}", "--listen",
                                   f"tcp/127.0.0.1:{free_port()}"), cwd=ROOT, capture_output=True, text=True,
                           timeout=60)
        assert r.returncode == 2, r.stderr
        assert r.stderr.strip().splitlines()[-1].startswith("fieldloc: error: CLUSTER_UNREACHABLE"), r.stderr


def test_an_instance_killed_its_robots_resume_on_the_others(site, sim_street):
    ds, *_ = sim_street
    endpoint, _, ids = site
    statuses, poses = defaultdict(list), {}
    with Client(endpoint) as client:
        client.wait_for_service()
        client.on_status(lambda s: statuses[s["robot"]].append((time.monotonic(), s)))
        client.on_pose(lambda p: poses.__setitem__((p.robot, round(p.stamp, 6)), p.T_map_base))
        time.sleep(0.5)  # the subscriptions reach the instances through the router
        for r in ROBOTS:
            client.set_initial_pose(ds.poses[0], robot=r)
        try:
            # answered by its instance, or, when the next robot's arrival moved it first, resumed from it by another
            wait_for(lambda: all(any(s["input"] in ("initialpose", "resume") for _, s in statuses[r]) for r in ROBOTS))
        except AssertionError:
            for i, p in ids.items():
                print(i, "".join(p.lines))
            raise
        truth, killed, t_kill, owner = {}, None, None, {}
        for k, i in enumerate(range(1, 40)):
            stamp = 1.0 + 0.3 * k
            truth[round(stamp, 6)] = ds.poses[i]
            for r in ROBOTS:
                client.publish_scan(ds.scan(i), stamp, robot=r)
            if k == 6:  # the robots have settled (each arrival may move others): SIGKILL the busiest instance
                owner = {r: statuses[r][-1][1]["instance"] for r in ROBOTS}
                assert set(owner.values()) <= set(ids) and max(list(owner.values()).count(i) for i in ids) <= 2
                assert all(len({s["instance"] for _, s in statuses[r][-3:]}) == 1 for r in ROBOTS), statuses
                killed = max(ids, key=lambda i: list(owner.values()).count(i))
                ids[killed].proc.send_signal(signal.SIGKILL)
                t_kill = time.monotonic()
            time.sleep(0.3)
        time.sleep(3.0)
    moved = [r for r in ROBOTS if owner[r] == killed]
    assert moved
    for r in ROBOTS:
        after = [(t, s) for t, s in statuses[r] if t > t_kill + 2.0]
        assert {s["instance"] for _, s in after} - {killed} and len({s["instance"] for _, s in after}) == 1, r
        assert after[-1][1]["state"] == "TRACKING", (r, after[-1])
    for r in moved:
        resumed = [(t, s) for t, s in statuses[r] if s["input"] == "resume" and t > t_kill]
        assert resumed and resumed[0][1]["instance"] != killed and resumed[0][1]["reason"] == "resumed"
        back = next(t for t, s in statuses[r] if t > resumed[0][0] and s["state"] == "TRACKING" and s["input"] == "scan")
        assert back - t_kill < 5.0, back - t_kill
    for r in ROBOTS:  # no pose published as TRACKING is wrong
        for _, s in statuses[r]:
            if s["input"] == "scan" and s["state"] == "TRACKING":
                meters, degrees = pose_error(truth[round(s["stamp"], 6)], poses[(r, round(s["stamp"], 6))])
                assert meters < 1.0 and degrees < 5.0, (r, s)
