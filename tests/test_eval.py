"""`fieldloc eval`: spec checking, a failing run beside a good one, resume, scoring as bench does."""

import json
import shutil

import numpy as np
import pytest

from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.se3 import pose_error, pose_from_xyzrpy
from fieldloc.service.evaluation.evaluate import REPORT_KEYS, run_eval
from fieldloc.service.evaluation.spec import load_spec
from fieldloc.service.offline.metrics import evo_scores

from conftest import KITTI, fieldloc

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory, kitti12):
    """kitti12 with scan 3 unscored."""
    root = tmp_path_factory.mktemp("kitti12u") / "data"
    shutil.copytree(kitti12, root)
    (root / "unscored.txt").write_text("3\n")
    return root


def test_score_matches_bench_errors():
    rng = np.random.default_rng(1)
    truth = [pose_from_xyzrpy(2.0 * k, 0.3 * k, 0, 0, 0, 0.01 * k) for k in range(80)]
    est = [T @ pose_from_xyzrpy(*rng.normal(0, 0.05, 3), *rng.normal(0, 0.002, 3)) for T in truth]
    m, errors = evo_scores(truth, est)
    e = np.array([pose_error(a, b) for a, b in zip(truth, est)])
    assert m["ape_trans_rmse_m"] == pytest.approx(np.sqrt(np.mean(e[:, 0] ** 2)), rel=1e-9)
    assert m["ape_rot_mean_deg"] == pytest.approx(e[:, 1].mean(), rel=1e-6)
    assert np.allclose(errors, e[:, 0])
    assert m["rpe_trans_pct"] is not None and 0 < m["rpe_trans_pct"] < 1  # 160 m of path, pairs 100 m apart
    assert m["diverged"] is False


def _spec(path, text):
    path.write_text(text)
    return path


def test_spec_refused_naming_line_and_key(small_dataset, tmp_path, monkeypatch):
    good = f"runs:\n  - name: a\n    dataset: {small_dataset}\n"
    with pytest.raises(FieldlocError) as e:
        load_spec(_spec(tmp_path / "s1.yaml", good + "    localise: {every: 2}\n"))
    assert e.value.code == "SPEC_INVALID" and "s1.yaml:4: runs[0].localise: unknown key" in str(e.value)
    with pytest.raises(FieldlocError) as e:
        load_spec(_spec(tmp_path / "s2.yaml", good + "    config:\n      matcher: {query_voxl: 1.0}\n"))
    assert "s2.yaml:5: runs[0].config.matcher.query_voxl: unknown key" in str(e.value)
    with pytest.raises(FieldlocError) as e:
        load_spec(_spec(tmp_path / "s3.yaml", good + "    map: {file: nowhere.pcd}\n"))
    assert "s3.yaml:4: runs[0].map.file:" in str(e.value) and "no such map file" in str(e.value)
    # relative paths resolve against the spec's folder, ${FIELDLOC_DATA} is expanded
    monkeypatch.setenv("FIELDLOC_DATA", str(KITTI.parent))
    runs = load_spec(_spec(tmp_path / "s4.yaml", "runs:\n  - name: k\n    dataset: ${FIELDLOC_DATA}/kitti00-keyframes\n"))
    assert runs[0].dataset == str(KITTI.resolve()) and (runs[0].every, runs[0].offset) == (2, 1)
    # the CLI refuses before anything runs: one line, exit 2, no output folder
    spec = _spec(tmp_path / "s5.yaml", good + f"  - name: b\n    dataset: {tmp_path / 'missing'}\n")
    r = fieldloc("eval", spec, "--out", tmp_path / "out")
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0
    assert "s5.yaml:5: runs[1].dataset:" in r.stderr and "no such dataset" in r.stderr
    assert not (tmp_path / "out").exists()


def test_eval_failed_run_and_resume(small_dataset, tmp_path):
    bad_map = tmp_path / "broken.pcd"
    bad_map.write_text("not a point cloud\n")
    spec = _spec(tmp_path / "spec.yaml", f"""runs:
  - name: good
    dataset: {small_dataset}
    map: {{every: 2, offset: 0}}
    localize: {{every: 2, offset: 1}}
  - name: bad
    dataset: {small_dataset}
    map: {{file: broken.pcd}}
""")
    out = tmp_path / "out"
    r = fieldloc("eval", spec, "--out", out, "--workers", "2")
    assert r.returncode == 0, r.stderr
    report = json.loads((out / "report.json").read_text())
    good, bad = report["runs"]
    assert set(good) == {"name", "status", "error", *REPORT_KEYS}
    assert good["status"] == "ok" and good["error"] is None and good["ape_trans_rmse_m"] < 0.3
    assert good["diverged"] is False and good["rpe_trans_pct"] is None  # 60 m of path: no pair 100 m apart
    assert good["median_ms"] > 0 and good["p95_ms"] >= good["median_ms"]
    assert bad["status"] == "failed" and "broken.pcd" in bad["error"] and bad["ape_trans_rmse_m"] is None
    folder = out / "good"
    for name in ("trajectory.txt", "metrics.json", "config.yaml", "trajectory.png", "error.png", "time.png"):
        assert (folder / name).is_file(), name
    assert len((folder / "trajectory.txt").read_text().splitlines()) == 6
    metrics = json.loads((folder / "metrics.json").read_text())
    assert metrics["scored"] == 5  # scan 3 is in unscored.txt
    md = (out / "report.md").read_text()
    assert "| good | ok |" in md and "| bad | failed |" in md and "](good/trajectory.png)" in md
    # resume: the finished run is skipped (its files untouched), the failed one runs again
    stamp = (folder / "metrics.json").stat().st_mtime_ns
    report2 = run_eval(load_spec(spec), out, workers=1, progress=False)
    assert (folder / "metrics.json").stat().st_mtime_ns == stamp
    assert {k: report2["runs"][0][k] for k in good} == good and report2["runs"][1]["status"] == "failed"
    assert report2["runs"][0]["success_rate"] == metrics["success_rate"] == 1.0  # all 5 within 0.25 m, 1 deg


def test_dask_cluster_agrees_with_local_pool(small_dataset, tmp_path):
    """The same two runs on a real distributed.LocalCluster (two worker processes) and in the local pool."""
    from distributed import LocalCluster

    spec = _spec(tmp_path / "spec.yaml", f"""runs:
  - name: every2
    dataset: {small_dataset}
    localize: {{every: 2, offset: 1}}
  - name: every4
    dataset: {small_dataset}
    localize: {{every: 4, offset: 1}}
    config: {{matcher: {{query_voxel: 1.2}}}}
""")
    runs = load_spec(spec)
    local = run_eval(runs, tmp_path / "local", workers=1, progress=False)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        dask = run_eval(runs, tmp_path / "dask", scheduler=cluster.scheduler_address, progress=False)
    for a, b in zip(local["runs"], dask["runs"]):
        assert a["status"] == b["status"] == "ok", (a, b)
        for key in ("ape_trans_rmse_m", "ape_rot_mean_deg", "success_rate", "scans_over_1m"):
            assert b[key] == pytest.approx(a[key], rel=1e-6, abs=1e-9), key
        traj_a = np.loadtxt(tmp_path / "local" / a["name"] / "trajectory.txt")
        traj_b = np.loadtxt(tmp_path / "dask" / b["name"] / "trajectory.txt")
        assert np.allclose(traj_a, traj_b, atol=1e-6)
    assert json.loads((tmp_path / "dask" / "report.json").read_text())["runs"][1]["name"] == "every4"


def test_unreachable_scheduler_refused_before_running(small_dataset, tmp_path):
    spec = _spec(tmp_path / "spec.yaml", f"runs:\n  - name: a\n    dataset: {small_dataset}\n")
    r = fieldloc("eval", spec, "--out", tmp_path / "out", "--scheduler", "tcp://127.0.0.1:9")
    assert r.returncode == 2 and "SCHEDULER_UNREACHABLE" in r.stderr and "tcp://127.0.0.1:9" in r.stderr
    assert not (tmp_path / "out").exists()


def test_eval_of_a_bag_agrees_with_its_folder(kitti12, tmp_path):
    """The 12 real scans written into an MCAP bag with the folder's poses.txt as its ground truth (TUM matching
    is test_bags'): the spec's topic and groundtruth keys, the folder's trajectory; `fieldloc localize` on it."""
    from rosbags.rosbag2 import StoragePlugin
    from test_bags import stream, write_bag

    from fieldloc.service.datasets.kitti import open_dataset

    folder = open_dataset(kitti12)
    stamps = 1.0e9 + np.array([folder.stamp(i) for i in range(len(folder))])
    bag = write_bag(tmp_path / "seq.mcap.d", {"/velodyne_points": stream([folder.scan(i) for i in range(len(folder))],
                                                                        stamps)},
                    storage=StoragePlugin.MCAP, other_topic=True)
    shutil.copy(kitti12 / "poses.txt", tmp_path / "gt.txt")
    spec = _spec(tmp_path / "spec.yaml", f"""runs:
  - name: folder
    dataset: {kitti12}
  - name: bag
    dataset: {bag}
    topic: /velodyne_points
    groundtruth: gt.txt
""")
    report = run_eval(load_spec(spec), tmp_path / "out", progress=False)
    a, b = report["runs"]
    assert a["status"] == b["status"] == "ok", b["error"]
    assert b["ape_trans_rmse_m"] == pytest.approx(a["ape_trans_rmse_m"], rel=1e-6) and a["ape_trans_rmse_m"] < 0.3
    with pytest.raises(FieldlocError, match=r"spec.yaml:4: runs\[0\].topic: applies to bag datasets only"):
        load_spec(_spec(tmp_path / "spec.yaml", f"runs:\n  - name: a\n    dataset: {kitti12}\n    topic: /x\n"))
    metrics = json.loads((tmp_path / "out" / "bag" / "metrics.json").read_text())
    r = fieldloc("localize", bag, "--map", metrics["map"], "-o", tmp_path / "t.txt")
    assert r.returncode == 2 and "INITIAL_POSE_MISSING" in r.stderr  # no ground truth given, no --initial-pose
    r = fieldloc("localize", bag, "--topic", "/chatter", "--map", metrics["map"], "-o", tmp_path / "t.txt")
    assert r.returncode == 2 and "BAG_TOPIC" in r.stderr and "/chatter" in r.stderr
    r = fieldloc("localize", bag, "--topic", "/velodyne_points", "--groundtruth", tmp_path / "gt.txt", "--map",
                 metrics["map"], "--every", "2", "--offset", "1", "-o", tmp_path / "t.txt")
    assert r.returncode == 0, r.stderr
    assert np.allclose(np.loadtxt(tmp_path / "t.txt"), np.loadtxt(tmp_path / "out" / "bag" / "trajectory.txt"))
