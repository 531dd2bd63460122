"""CI-sized smoke run of `fieldloc simulate` then `fieldloc bench` with the open3d_icp peer, through the CLI: on the
exact synthetic world fieldloc's P1 and P2 errors sit at the millimetre level, unbiased, with a finite NEES.

The drive is longer than the scored stretch (--limit 8: the queries are scans 1..15, the first 30 m) so the map runs
on for 80 m ahead of every query, the crop's reach: a query at the map's far end sees street the map lacks and is
pulled back along the road (16 scans bench without --limit: P1 median 0.017 m, mean x error +0.013 m)."""

import json
import math
import time

import pytest

from conftest import fieldloc

pytestmark = pytest.mark.slow


def test_simulate_then_bench(tmp_path):
    t0 = time.perf_counter()
    sim = tmp_path / "sim"
    r = fieldloc("simulate", sim, "--scans", "56", "--spacing", "2.0")
    assert r.returncode == 0, r.stderr
    out = tmp_path / "bench.json"
    r = fieldloc("bench", sim, "--limit", "8", "--peers", "open3d_icp", "--json", out)
    assert r.returncode == 0, r.stderr
    result = json.loads(out.read_text())
    assert result["queries_scored"] == 8 and set(result["methods"]) == {"fieldloc", "open3d_icp"}
    assert result["simulated"]["scans"] == 56 and result["command"].startswith("fieldloc bench ")
    assert result["machine"]["cores"] >= 1 and "numba" in result["machine"]["packages"]
    p1, p2 = result["methods"]["fieldloc"]["p1"], result["methods"]["fieldloc"]["p2"]
    print(f"\nsimulate+bench {time.perf_counter() - t0:.1f} s; P1 median {p1['median_trans_m']:.4f} m, "
          f"mean {p1['mean_error_xyz_m']}; P2 ATE {p2['ate_rmse_m']:.4f} m, mean {p2['mean_error_xyz_m']}, "
          f"NEES {p2['nees_mean']:.2f}")
    assert p1["success_rate"] == 1.0 and p1["failed"] == []
    assert p1["median_trans_m"] <= 0.010
    for key in ("p1", "p2"):  # no bias on any lidar axis
        xyz = result["methods"]["fieldloc"][key]["mean_error_xyz_m"]
        assert len(xyz) == 3 and all(abs(e) <= 0.003 for e in xyz), (key, xyz)
    assert not p2["diverged"] and p2["ate_rmse_m"] <= 0.015
    assert p2["nees_mean"] is not None and math.isfinite(p2["nees_mean"]) and p2["nees_mean"] > 0
    assert "p1" in result["methods"]["open3d_icp"]
