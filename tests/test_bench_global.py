"""CI-sized `fieldloc bench-global` through the CLI on a simulated street (exact poses): global localisation with
no prior from two starts, three kidnaps recovered with no wrong pose published as TRACKING, the SPEC's JSON keys;
and a dataset too short to be kidnapped across."""

import json

import pytest

from conftest import fieldloc


@pytest.mark.slow
def test_bench_global_on_a_simulated_street(tmp_path):
    sim = tmp_path / "sim"
    assert fieldloc("simulate", sim, "--scans", "60", "--spacing", "2.0").returncode == 0
    out = tmp_path / "global.json"
    r = fieldloc("bench-global", sim, "--limit", "2", "--json", out)
    assert r.returncode == 0, r.stderr
    result = json.loads(out.read_text())
    assert result["command"].startswith("fieldloc bench-global ") and result["starts"] == [1, 11]
    mcl, kidnap = result["global"]["mcl"], result["kidnap"]
    assert set(mcl) >= {"success_rate", "median_scans"} and mcl["success_rate"] == 1.0 and mcl["median_scans"] <= 10
    assert set(kidnap) >= {"recovered", "median_scans_to_recover", "false_tracking"}
    assert kidnap["kidnaps"] == 3 and kidnap["recovered"] == 3 and kidnap["false_tracking"] == 0
    assert "MCL over the whole map" in r.stdout


@pytest.mark.slow
def test_bench_global_needs_room_to_kidnap(sim_street):
    ds = sim_street[0]  # 40 scans: from the middle of its 78 m nothing is 50 m away
    r = fieldloc("bench-global", ds.root)
    assert r.returncode == 2 and r.stderr.strip().startswith("fieldloc: error: BENCH_GLOBAL_SMALL:"), r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_kidnap_stream_jumps_about_100_m_and_stays_on_the_drive():
    import numpy as np

    from fieldloc.service.bench.relocalization import kidnap_stream

    positions = np.c_[np.arange(100) * 3.4, np.zeros(100), np.zeros(100)]  # a straight drive of 337 m
    stream, kidnaps = kidnap_stream(positions)
    assert len(stream) == 100 and len(kidnaps) == 3 and min(stream) >= 0 and max(stream) < 100
    for k in kidnaps:
        jump = np.linalg.norm(positions[stream[k]] - positions[stream[k - 1]])
        assert abs(jump - 100.0) < 3.4
    steps = np.abs(np.diff(stream))
    assert np.all(np.delete(steps, np.array(kidnaps) - 1) == 1)  # between the kidnaps, scan after scan
