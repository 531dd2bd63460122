"""Rebalancing the tracker processes: the rule (balance.lane_to_relieve) on exact counts, and a robot whose process
drops scans moving to the other process in a real service, resumed there from its last published pose."""

import time
from contextlib import ExitStack

import pytest
from test_service import service, street, wait_for  # noqa: F401 (a fixture)

from fieldloc.matching.se3 import pose_error
from fieldloc.service.config import Config
from fieldloc.service.transport.balance import lane_to_relieve
from fieldloc.service.transport.client import Client


def test_the_lane_dropping_most_hands_a_robot_to_the_one_dropping_least():
    assert lane_to_relieve([100, 100, 100], [40, 5, 0], [2, 2, 2], 0.1) == (0, 2)
    assert lane_to_relieve([100, 100], [15, 10], [2, 2], 0.1) is None  # 0.05 apart: within the gap
    assert lane_to_relieve([100, 100], [50, 0], [1, 2], 0.1) is None  # its only robot would just move the load
    assert lane_to_relieve([100, 0], [50, 0], [3, 0], 0.1) == (0, 1)  # an idle lane dropped nothing
    assert lane_to_relieve([0, 0], [0, 0], [2, 2], 0.0) is None


@pytest.mark.slow
def test_a_robot_moves_off_a_process_that_drops_its_scans(street):  # noqa: F811
    """Robots a and c share process 0 (b is alone on 1); bursts of their scans overwrite their slots (dropped), so
    at the next check process 0 hands one of them (tracking, with a pose) to process 1: a status "resume" /
    "resumed" and poses on the truth again, from process 1; the other stays."""
    config = Config.model_validate({"service": {"processes": 2, "rebalance_interval": 0.5}})
    # warmed up (as `fieldloc serve` is): with numba's cache still cold, the tracker processes' first scans would
    # compile the kernels for longer than the waits below
    with service(street, config, warm_up=True) as (endpoint, server), ExitStack() as stack:
        clients = {n: stack.enter_context(Client(endpoint, robot=n)) for n in ("a", "b", "c")}
        statuses, poses = {n: [] for n in clients}, {n: [] for n in clients}
        for n, c in clients.items():
            c.on_status(statuses[n].append)
            c.on_pose(poses[n].append)
        clients["a"].wait_for_service()
        for n in clients:  # joining in turn: a to process 0, b to 1, c to 0
            clients[n].set_initial_pose(street.poses[1])
            wait_for(lambda: statuses[n] and statuses[n][-1]["state"] == "TRACKING")
        assert [server.robots[n].lane for n in ("a", "b", "c")] == [0, 1, 0]
        for n in ("a", "c"):
            clients[n].publish_scan(street.scans[1], 1.0)
            wait_for(lambda: len(poses[n]) == 1)
        time.sleep(0.5)  # the next input is checked
        for k, i in enumerate((3, 5, 7, 9)):  # at once: each slot keeps the newest, the rest are dropped
            for n in ("a", "c"):
                clients[n].publish_scan(street.scans[i], 2.0 + k)
        wait_for(lambda: all(statuses[n][-1]["stamp"] == 5.0 for n in ("a", "c")))
        moved = [n for n in ("a", "c") if server.robots[n].lane == 1]
        assert len(moved) == 1 and server.robots[{"a": "c", "c": "a"}[moved[0]]].lane == 0
        n = moved[0]
        resumed = [s for s in statuses[n] if s["input"] == "resume"]
        assert len(resumed) == 1 and resumed[0]["reason"] == "resumed" and resumed[0]["state"] == "TRACKING"
        assert statuses[n][-1]["scans_dropped"] >= 1 and statuses[n][-1]["last_error"] is None
        clients[n].publish_scan(street.scans[11], 6.0)
        wait_for(lambda: statuses[n][-1]["stamp"] == 6.0)
        assert statuses[n][-1]["state"] == "TRACKING" and statuses[n][-1]["last_error"] is None
        assert pose_error(street.poses[11], poses[n][-1].T_map_base)[0] < 0.3 and poses[n][-1].sec == 6
