import json

import pytest

from fieldloc.matching.errors import FieldlocError
from fieldloc.service.bench.report import README_BEGIN, README_END, build, replace_readme_block

from conftest import ROOT, fieldloc

MACHINE = {"cores": 2, "memory_gib": 24, "os": "Debian", "python": "3.11", "packages": {"numba": "0.68"}}


def test_benchmarks_md_and_the_readme_table_are_what_the_checked_in_json_gives():
    files = sorted((ROOT / "docs" / "results").glob("*.json"))
    assert len(files) >= 3
    document, block = build(files)
    assert (ROOT / "docs" / "benchmarks.md").read_text() == document, \
        "regenerate: fieldloc report docs/results/*.json -o docs/benchmarks.md --readme README.md"
    readme = (ROOT / "README.md").read_text()
    assert replace_readme_block(readme, block) == readme
    for f in files:  # every file's command is shown with its figures
        assert json.loads(f.read_text())["command"] in document


def _bench(hard: bool, success: float, command: str, simulated=None) -> dict:
    p1 = {"success_rate": success, "median_trans_m": 0.0381, "median_rot_deg": 0.134, "median_ms": 10.39,
          "p95_ms": 15.76, "median_prep_ms": 4.3, "failed": [143], "mean_error_xyz_m": [-0.0012, -0.0031, 0.0084]}
    p2 = {"ate_rmse_m": 0.0626, "max_err_m": 0.311, "mean_rot_deg": 0.17, "diverged": False, "median_ms": 9.7,
          "median_step_ms": 70.6, "nees_mean": 6.25}
    return {"command": command, "machine": MACHINE, "dataset": "data/kitti", "hard": hard, "queries_scored": 98,
            "unscored": [141, 145], "map": {"points": 922375, "build_s": 6.7},
            "field": {"build_s": 12.9, "bytes": 116258864, "load_s": 0.28}, "simulated": simulated,
            "groundtruth_sigma": {"trans_m": 0.03, "rot_deg": 0.15},
            "methods": {"fieldloc": {"p1": p1} if hard else {"p1": p1, "p2": p2}}, "skipped": {}}


def test_a_bench_pair_becomes_one_table_row_with_its_figures_and_commands(tmp_path):
    (tmp_path / "a.json").write_text(json.dumps(_bench(False, 0.9898, "fieldloc bench data/kitti --json a.json")))
    (tmp_path / "b.json").write_text(json.dumps(_bench(True, 0.969, "fieldloc bench data/kitti --hard")))
    document, block = build([tmp_path / "a.json", tmp_path / "b.json"])
    assert ("| fieldloc | 99.0% | 0.0381 m, 0.134 deg | [-1.2, -3.1, +8.4] | 10.4 / 15.8 | 96.9% | 0.0626 m | "
            "0.311 m | 6.25 | 71 |") in document
    assert "fieldloc bench data/kitti --json a.json\nfieldloc bench data/kitti --hard\n" in document
    assert "922,375 points" in document and "116.3 MB" in document and "failures: 143" in document
    assert block.startswith(README_BEGIN) and block.endswith(README_END)
    assert "| kitti | fieldloc | 99.0% | 0.0381 m, 0.134 deg | 10.4 | 96.9% | 0.0626 m | 6.25 |" in block


def test_variants_are_rows_of_the_table_beside_the_methods(tmp_path):
    bench = _bench(False, 0.9898, "fieldloc bench data/kitti --variant learned=l.yaml")
    bench["variants"] = {"learned": {"p1": dict(bench["methods"]["fieldloc"]["p1"], success_rate=1.0),
                                     "p2": dict(bench["methods"]["fieldloc"]["p2"], ate_rmse_m=0.0555)}}
    (tmp_path / "v.json").write_text(json.dumps(bench))
    document, block = build([tmp_path / "v.json"])
    assert ("| fieldloc, variant `learned` | 100.0% | 0.0381 m, 0.134 deg | [-1.2, -3.1, +8.4] | 10.4 / 15.8 | - | "
            "0.0555 m | 0.311 m | 6.25 | 71 |") in document
    assert "variant" not in block  # the README's table holds the default and the peers only


def test_a_simulated_dataset_shows_the_simulate_command_that_made_it(tmp_path):
    sim = {"scans": 100, "spacing": 2.0, "speed": 10.0, "noise": 0.02, "seed": 0, "yaw": 17.0}
    (tmp_path / "s.json").write_text(json.dumps(_bench(False, 1.0, "fieldloc bench sim17", simulated=sim)))
    document, _ = build([tmp_path / "s.json"])
    assert "fieldloc simulate data/kitti --scans 100 --spacing 2 --speed 10 --noise 0.02 --seed 0 --yaw 17" \
        in document and "simulated street, yaw 17 deg" in document


@pytest.mark.slow
@pytest.mark.parametrize("content, message", [
    ("not json", "not JSON"),
    ('{"methods": {}}', "not a bench JSON with its command and machine"),
    (json.dumps({"command": "x", "machine": MACHINE, "other": 1}), "not a bench, bench-landmarks"),
])
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, content, message):
    (tmp_path / "in.json").write_text(content)
    readme = tmp_path / "README.md"
    readme.write_text(f"x\n{README_BEGIN}\nold\n{README_END}\n")
    r = fieldloc("report", tmp_path / "in.json", "-o", tmp_path / "out.md", "--readme", readme)
    assert r.returncode == 2 and "REPORT_INVALID" in r.stderr and message in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "out.md").exists() and "old" in readme.read_text()


def test_two_runs_of_the_same_bench_and_a_readme_without_its_block_are_refused(tmp_path):
    (tmp_path / "a.json").write_text(json.dumps(_bench(False, 1.0, "fieldloc bench data/kitti")))
    with pytest.raises(FieldlocError, match="a second bench of kitti"):
        build([tmp_path / "a.json", tmp_path / "a.json"])
    with pytest.raises(FieldlocError, match="no '<!-- results"):
        replace_readme_block("no block here", "x")


def test_a_bench_reliability_json_is_a_section_and_a_readme_line(tmp_path):
    from fieldloc.service.bench.report import build

    result = {"command": "fieldloc bench-reliability --json r.json", "machine": MACHINE,
              "auth": {"cases": 24, "passed": 23, "failed": ["mutual TLS: r1 queries map/info"]},
              "fuzz": {"inputs": 1200, "crashes": 0, "hangs": 1, "service": {"inputs": 200}},
              "soak": {"minutes": 10, "robots": 6, "rate_hz": 10.0, "memory_growth": 0.021, "crashed": False,
                       "dropped_fraction": 0.031, "p50_ms": 41.0, "p99_ms": 133.4}}
    path = tmp_path / "r.json"
    path.write_text(json.dumps(result))
    document, block = build([path])
    assert "## Reliability" in document and "fieldloc bench-reliability --json r.json" in document
    assert "auth: 23 of 24 access cases passed" in document and "failed: mutual TLS: r1 queries map/info" in document
    assert "fuzz: 1200 inputs (200 of them to a live service, one at a time), 0 crashes, 1 hangs." in document
    assert "memory +2.1% after the warm-up, 3.1% dropped, latency p50 / p99 41 / 133 ms" in document
    assert "Reliability (`fieldloc bench-reliability`): auth: 23 of 24" in block
    path.write_text(json.dumps(result))
    other = tmp_path / "s.json"
    other.write_text(json.dumps(result))
    with pytest.raises(FieldlocError, match="a second bench-reliability"):
        build([path, other])


def test_a_failover_run_is_shown_with_the_service(tmp_path):
    run = {"scans_sent": 100, "answered": 93, "dropped": 7, "latency_p50_ms": 50.0, "latency_p99_ms": 300.0,
           "overhead_median_ms": 5.0, "ate_rmse_m": 0.066}
    multi = {"robots": 4, "rate_hz": 10.0, "seconds": 20.0, "scans_sent": 800, "answered": 464, "dropped": 336,
             "drop_rate": 0.42, "latency_p50_ms": 124.0, "latency_p99_ms": 478.0}
    failover = {"instances": 3, "robots": 6, "rate_hz": 1.5, "killed_robots": 2, "robots_moved": 3,
                "resume_s": 2.425, "poses_lost": 0, "false_tracking": 0, "join_moved": 1, "leave_moved": 1}
    result = {"command": "fieldloc bench-service --failover", "machine": MACHINE, "single": run, "multi": multi,
              "failover": failover}
    (tmp_path / "s.json").write_text(json.dumps(result))
    document, _ = build([tmp_path / "s.json"])
    assert ("Failover (`--failover`): 3 `serve --cluster` instances behind a router, 6 robots at 1.5 Hz; the "
            "instance SIGKILLed held 2 robots, 3 robots moved, its robots were TRACKING again on the others after "
            "2.42 s; 0 scans lost, 0 poses published as TRACKING more than 1 m or 5 deg off; robots moved by a 4th "
            "instance joining: 1, by it leaving again: 1") in document
    del result["failover"]
    (tmp_path / "s.json").write_text(json.dumps(result))
    assert "Failover" not in build([tmp_path / "s.json"])[0]
