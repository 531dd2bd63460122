"""One clustered Server in this process behind a Zenoh router (127.0.0.1), other instances played by bare
liveliness tokens and poses: a robot handed to an older instance and back (resumed from its last pose), and a
robot whose poses come from another, older instance too (two owners: this one steps back)."""

import json
import time
from contextlib import contextmanager

import pytest
from test_service import wait_for

from fieldloc.service.config import Config
from fieldloc.service.server import Server, map_info
from fieldloc.service.transport.client import Client
from fieldloc.service.transport.cluster import Cluster
from fieldloc.service.transport.session import free_port, open_session, zenoh_config

pytestmark = pytest.mark.slow

OLDER = "0000000000001-other-1"  # an id older than any real instance's


@contextmanager
def clustered(sim_street, tmp_path):
    _, points, field, _ = sim_street
    map_file = tmp_path / "map.bin"
    map_file.write_bytes(b"the map")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    zconfig = zenoh_config("client", connect=[endpoint])
    with open_session(zenoh_config("router", listen=[endpoint])), open_session(zconfig) as session:
        cluster = Cluster(session, zconfig, "fieldloc", "t", map_file, 5.0)
        config = Config.model_validate({"service": {"processes": 0, "workers": 1}})
        with Server(session, field, config, map_info(points, field), None, cluster) as server, \
                open_session(zenoh_config("client", connect=[endpoint])) as other, \
                Client(endpoint, robot="r") as client:
            client.wait_for_service()
            yield server, cluster, other, client


def test_a_robot_handed_to_another_instance_and_back(sim_street, tmp_path):
    ds, *_ = sim_street
    with clustered(sim_street, tmp_path) as (server, cluster, other, client):
        statuses = []
        client.on_status(statuses.append)
        client.set_initial_pose(ds.poses[1])
        wait_for(lambda: statuses)
        assert statuses[0]["instance"] == cluster.id and statuses[0]["state"] == "TRACKING"
        client.publish_scan(ds.scan(2), 1.1)
        wait_for(lambda: len(statuses) == 2)
        assert statuses[1]["input"] == "scan" and statuses[1]["state"] == "TRACKING"
        token = other.liveliness().declare_token(f"fieldloc/cluster/t/{OLDER}/{cluster.digest}")
        wait_for(lambda: "r" not in server.owned)  # one robot, two instances: the older holds it
        assert cluster.members == {cluster.id, OLDER}
        client.publish_scan(ds.scan(3), 1.2)
        time.sleep(1.0)
        assert len(statuses) == 2  # not this instance's robot now: ignored
        token.undeclare()  # the other instance dies: the robot comes back, from its last pose
        wait_for(lambda: len(statuses) >= 3)
        assert statuses[2]["input"] == "resume" and statuses[2]["reason"] == "resumed"
        assert statuses[2]["stamp"] == 1.1  # the pose of its last answered scan
        wait_for(lambda: len(statuses) >= 4)  # then its newest scan, which nobody answered
        assert statuses[3]["input"] == "scan" and statuses[3]["stamp"] == 1.2 and statuses[3]["state"] == "TRACKING"
        assert client.robots() == ["r"]


def test_two_owners_the_younger_steps_back(sim_street, tmp_path, caplog):
    ds, *_ = sim_street
    with clustered(sim_street, tmp_path) as (server, cluster, other, client):
        statuses = []
        client.on_status(statuses.append)
        client.set_initial_pose(ds.poses[1])
        wait_for(lambda: statuses)
        pose = other.declare_publisher("fieldloc/r/pose")
        time.sleep(0.5)
        pose.put(b"\x00\x01\x00\x00" + bytes(8), attachment=OLDER.encode())  # one in flight at a hand-over: normal
        time.sleep(0.5)
        assert "r" in server.owned
        pose.put(b"\x00\x01\x00\x00" + bytes(8), attachment=OLDER.encode())
        wait_for(lambda: "r" not in server.owned)
        assert any("ROBOT_TWO_OWNERS: robot r: instance " + OLDER in m for m in caplog.messages)
        client.publish_scan(ds.scan(2), 1.1)
        time.sleep(1.0)
        assert len(statuses) == 1
        assert json.loads(next(other.get(f"fieldloc/cluster/t/{cluster.id}/*")).ok.payload.to_bytes())["owned"] == []
