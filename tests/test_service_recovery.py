"""Relocalisation over the service (real Zenoh sessions on 127.0.0.1): a robot that sends scans with no initial
pose is relocalised, a kidnapped robot goes LOST, RELOCALISING and back to TRACKING with the reasons in its status
stream and no wrong pose published as TRACKING; the relocalize queryable and its errors."""

from contextlib import contextmanager

import numpy as np
import pytest
from test_service import Raw, wait_for

from fieldloc.matching.se3 import pose_error
from fieldloc.service.config import Config
from fieldloc.service.server import Server, map_info
from fieldloc.service.transport.client import Client
from fieldloc.service.transport.codecs import decode_pose, encode_pose
from fieldloc.service.transport.session import free_port, open_session, zenoh_config

pytestmark = pytest.mark.slow


@contextmanager
def service(points, field):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(zenoh_config("peer", listen=[endpoint])) as session, \
            Server(session, field, Config(), map_info(points, field), points):
        yield endpoint


def test_relocalised_with_no_prior_and_after_a_kidnap(sim_street):
    ds, points, field, _ = sim_street
    with service(points, field) as endpoint, Client(endpoint, robot="r") as client, \
            Raw(endpoint, "fieldloc/r/*") as raw:
        raw.ready()
        client.wait_for_service()
        statuses = []
        client.on_status(statuses.append)
        stream = list(range(1, 21, 2)) + list(range(39, 21, -2))  # then a 40 m kidnap, driving back
        for k, i in enumerate(stream):
            n = len(statuses)
            client.publish_scan(ds.scan(i), 1.0 + 0.2 * k)
            wait_for(lambda: len(statuses) > n, timeout=60)
        truth = {round(1.0 + 0.2 * k, 6): ds.poses[i] for k, i in enumerate(stream)}
        poses = {round(p.stamp, 6): p for p in (decode_pose(b, "pose") for key, b in raw.samples
                                                  if key == "fieldloc/r/pose")}
        states = [s["state"] for s in statuses]
        assert states[0] == "RELOCALISING" and statuses[0]["reason"] in ("scan without an initial pose",
                                                                          "candidate from mcl, to be confirmed")
        changes = [(t["from"], t["to"], t["reason"]) for s in statuses for t in s["transitions"]]
        assert [c[:2] for c in changes] == [("WAITING_FOR_POSE", "RELOCALISING"), ("RELOCALISING", "TRACKING"),
                                            ("TRACKING", "LOST"), ("LOST", "RELOCALISING"),
                                            ("RELOCALISING", "TRACKING")], changes
        assert changes[0][2] == "scan without an initial pose" and changes[1][2] == "candidate confirmed"
        assert changes[2][2].startswith(("inlier fraction", "score")) and changes[3][2] == "2 scans lost in a row"
        for a, b in zip(statuses, statuses[1:]):  # a change of state between two statuses is in the second's list
            assert a["state"] == b["state"] or (b["transitions"] and b["transitions"][-1]["to"] == b["state"])
        tracking = [s for s in statuses if s["state"] == "TRACKING"]
        assert statuses[-1]["state"] == "TRACKING" and len(tracking) >= 4
        for s in tracking:  # every TRACKING status has its pose, and none is wrong
            meters, degrees = pose_error(truth[round(s["stamp"], 6)], poses[round(s["stamp"], 6)].T)
            assert meters < 1.0 and degrees < 5.0, s
        assert all(s["last_error"] is None for s in statuses)

        reply = client.relocalize("r")
        assert reply["robot"] == "r" and reply["state"] in ("RELOCALISING", "TRACKING")
        assert reply["candidate"] is None or len(reply["candidate"]["pose"]) == 6
        assert client.relocalize("ghost")["code"] == "ROBOT_UNKNOWN"
        client.set_initial_pose(ds.poses[1], robot="q")
        wait_for(lambda: client.robots() == ["q", "r"])
        assert client.relocalize("q")["code"] == "NO_SCAN"


def test_a_robot_resumes_from_a_kept_pose(sim_street):
    """Server.resume takes the pose the service last published for a robot (a checkpoint's, or another instance's)
    as the robot's initial pose: status input "resume", reason "resumed", then TRACKING on its next scan."""
    ds, points, field, _ = sim_street
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    kept = encode_pose(ds.poses[1], np.diag([0.01] * 6), 1.0)
    with open_session(zenoh_config("peer", listen=[endpoint])) as session, \
            Server(session, field, Config(), map_info(points, field), points) as server, \
            Client(endpoint, robot="r") as client:
        client.wait_for_service()
        statuses = []
        client.on_status(statuses.append)
        assert not server.resume("map", kept)  # a reserved id is refused
        assert server.resume("r", kept)
        wait_for(lambda: statuses)
        assert statuses[0]["input"] == "resume" and statuses[0]["state"] == "TRACKING"
        assert statuses[0]["reason"] == "resumed"
        poses = []
        client.on_pose(poses.append)
        client.publish_scan(ds.scan(2), 1.1)
        wait_for(lambda: poses)
        meters, degrees = pose_error(ds.poses[2], poses[0].T_map_base)
        assert meters < 0.5 and degrees < 2.0 and statuses[-1]["state"] == "TRACKING"
