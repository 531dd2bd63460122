"""`fieldloc bench-reliability` in a CI-sized run against real `fieldloc serve` processes on 127.0.0.1: every
access rule both ways, fuzzed inputs and a soak of 6 robots at 10 Hz for one minute (FIELDLOC_SOAK_MINUTES=10
for the issue's ten). FIELDLOC_BENCH_RELIABILITY=all adds the restart and router_restart parts, which
tests/test_reliability.py covers with real processes too; the starvation run needs the KITTI key frames and a
quiet machine: `fieldloc bench-reliability --part starvation`."""

import os

import pytest

from fieldloc.service.bench.reliability import format_table, run_bench_reliability
from fieldloc.service.config import Config

from conftest import ROOT

pytestmark = pytest.mark.slow


def test_bench_reliability_ci_sized():
    minutes = float(os.environ.get("FIELDLOC_SOAK_MINUTES", "1"))
    lines = []
    everything = os.environ.get("FIELDLOC_BENCH_RELIABILITY") == "all"
    parts = ("auth", "fuzz", "soak") + (("restart", "router_restart") if everything else ())
    result = run_bench_reliability(ROOT / "../shared/data/kitti00-keyframes", Config(), None, fuzz_inputs=2000,
                                   live_inputs=200, soak_minutes=minutes, parts=parts, echo=lines.append)
    print("\n".join(lines), format_table(result), sep="\n")
    auth, fuzz, soak = result["auth"], result["fuzz"], result["soak"]
    assert auth["cases"] >= 20 and auth["passed"] == auth["cases"], auth["failed"]
    assert fuzz["inputs"] == 2200 and fuzz["crashes"] == 0 and fuzz["hangs"] == 0 and fuzz["service"]["alive"]
    assert "RATE_LIMITED" not in fuzz["service"]["rejected"]  # every scan of the live run was decoded
    assert not soak["crashed"] and soak["exit_code"] == 0 and soak["memory_growth"] < 0.10
    assert soak["false_tracking"] == 0 and soak["scans_received"] > 0
    if everything:
        restart, router = result["restart"], result["router_restart"]
        assert restart["poses_lost"] == 0 and restart["poses_before_kill"] > 10 and restart["false_tracking"] == 0
        assert restart["resume_s"] is not None and restart["resume_s"] < 2.0
        assert restart["tracker_resume_s"] is not None and restart["tracker_resume_s"] < 5.0
        assert router["reconnect_s"] is not None and router["reconnect_s"] < 5.0
