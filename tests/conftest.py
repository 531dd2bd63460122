import os
import shutil
import subprocess
from multiprocessing.process import BaseProcess
from pathlib import Path

import numpy as np
import pytest
import zenoh

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("FIELDLOC_DATA", ROOT.parent / "shared" / "data"))
KITTI = DATA / "kitti00-keyframes"
_running: list[pytest.Item] = []  # the test being set up, run or torn down (module fixtures included)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(item, nextitem):
    _running.append(item)
    try:
        return (yield)
    finally:
        _running.pop()


def _slow_only(start, what: str):
    """`start` (zenoh.open, a process's start) for tests marked slow only, so that `pytest -m "not slow"` (the quick
    loop) stays quick and the tiers honest."""
    def guarded(*args, **kwargs):
        item = _running[-1] if _running else None
        if item is not None and item.get_closest_marker("slow") is None:
            pytest.fail(f"{item.nodeid} {what}: mark it @pytest.mark.slow (or its module `pytestmark = "
                        "pytest.mark.slow`)", pytrace=False)
        return start(*args, **kwargs)
    return guarded


def pytest_configure(config):
    zenoh.open = _slow_only(zenoh.open, "opens a Zenoh session")
    subprocess.Popen.__init__ = _slow_only(subprocess.Popen.__init__, "starts a process")
    BaseProcess.start = _slow_only(BaseProcess.start, "starts a process")


@pytest.fixture(autouse=True)
def _cache(tmp_path_factory, monkeypatch):
    """Generated maps and read-only maps' fields go to a per-session folder, never the user's cache."""
    monkeypatch.setenv("FIELDLOC_CACHE", str(tmp_path_factory.getbasetemp() / "cache"))


def plane_points(n: int = 2000, seed: int = 0) -> np.ndarray:
    """Points on three orthogonal planes (x=0, y=0, z=0) within [0, 10] m: a well-posed map."""
    rng = np.random.default_rng(seed)
    uv = rng.uniform(0, 10, (n, 2))
    zeros = np.zeros(n)
    return np.concatenate([np.c_[zeros, uv], np.c_[uv[:, 0], zeros, uv[:, 1]], np.c_[uv, zeros]])


def fieldloc(*args, cwd=ROOT, without=()):
    """Run the CLI as a user would (a fresh process); returns the CompletedProcess. `without`: modules it cannot
    import, as if their extra were not installed."""
    from fieldloc.service.bench.children import child_env, command

    argv = command(*args)
    if without:  # the same module run, after the modules are blocked (an import of a None entry fails)
        argv[1:3] = ["-c", f"import runpy, sys; sys.modules.update(dict.fromkeys({list(without)!r})); "
                           "runpy.run_module('fieldloc.service.cli', run_name='__main__')"]
    return subprocess.run(argv, capture_output=True, text=True, cwd=cwd, env=child_env())


@pytest.fixture(scope="session")
def kitti12(tmp_path_factory):
    """12 real KITTI scans (30..41) with their poses and stamps, copied into a temporary folder."""
    root = tmp_path_factory.mktemp("kitti12")
    (root / "scans").mkdir()
    lines = (KITTI / "poses.txt").read_text().splitlines()[30:42]
    times = (KITTI / "times.txt").read_text().splitlines()[30:42]
    for k, i in enumerate(range(30, 42)):
        shutil.copy(KITTI / "scans" / f"{i:06d}.laz", root / "scans" / f"{k:06d}.laz")
    (root / "poses.txt").write_text("\n".join(lines) + "\n")
    (root / "times.txt").write_text("\n".join(times) + "\n")
    return root


@pytest.fixture(scope="session")
def sim_street(tmp_path_factory):
    """`fieldloc simulate` of 40 scans 2 m apart (exact poses), the map of its even scans, its field and ground:
    (dataset, map points, field, ground)."""
    from fieldloc.matching.field import LikelihoodField
    from fieldloc.matching.ground import GroundMap
    from fieldloc.service.config import Config
    from fieldloc.service.datasets.kitti import dataset_map, open_dataset
    from fieldloc.service.datasets.simulate import simulate

    root = tmp_path_factory.mktemp("sim_street") / "sim"
    simulate(root, scans=40, spacing=2.0)
    ds = open_dataset(root)
    points = dataset_map(ds, range(0, len(ds), 2), 0.2, 1.5, 80.0, progress=False)
    config = Config()
    return ds, points, LikelihoodField.build(points, config.field), GroundMap.from_points(points, config.ground)
