"""One field for all tracker processes: the field file mapped read-only gives the loaded field's arrays and
distances; a corrupt or missing file is FIELD_CACHE_INVALID, in the loader and at a tracker process's start; the
service's two tracker processes share the field's pages (read from their /proc/PID/smaps), and the service removes
the file it wrote, also when its start fails; the service's own process keeps only its mapping of the file (its
loaded copy is let go); a cache folder it cannot write to is CACHE_UNWRITABLE."""

import gc
import os
import re
import weakref
from pathlib import Path

import numpy as np
import pytest
from test_service import service, street  # noqa: F401 (a fixture)

from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.field import LikelihoodField
from fieldloc.service.config import Config
from fieldloc.service.server import launch as server_module
from fieldloc.service.transport import trackers
from fieldloc.service.transport.session import free_port, open_session, zenoh_config
from fieldloc.service.transport.trackers import SharedField, TrackerProcess

from conftest import plane_points


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """A small field of three planes and its file."""
    field = LikelihoodField.build(plane_points(), Config().field, key="planes")
    path = tmp_path_factory.mktemp("field") / "planes.field.npz"
    field.save(path)
    return field, path


def test_mapped_field_reads_as_the_loaded_one(saved):
    field, path = saved
    mapped = LikelihoodField.load(path, mmap=True)
    assert mapped.key == "planes" and mapped.shapes == field.shapes and len(mapped.levels) == len(field.levels)
    points = np.random.default_rng(1).uniform(-1, 11, (500, 3))
    for a, b in zip(field.levels, mapped.levels):
        for x, y in ((a.origin, b.origin), (a.block_index, b.block_index), (a.blocks, b.blocks)):
            assert y.dtype == x.dtype and np.array_equal(x, y) and not y.flags.writeable
        (da, ga), (db, gb) = a.distance(points), b.distance(points)
        assert np.array_equal(da, db) and np.array_equal(ga, gb)


def _corrupt(path: Path, out: Path, how: str) -> Path:
    data = bytearray(path.read_bytes())
    if how == "truncated":
        data = data[:len(data) // 2]
    elif how == "flipped":  # one byte inside the last level's blocks: only the CRC sees it
        data[len(data) // 2] ^= 0xFF
    out.write_bytes(bytes(data))
    return out


@pytest.mark.parametrize("how", ["truncated", "flipped", "missing"])
def test_a_corrupt_or_missing_file_is_field_cache_invalid(saved, tmp_path, how):
    path = tmp_path / "bad.field.npz" if how == "missing" else _corrupt(saved[1], tmp_path / "bad.field.npz", how)
    with pytest.raises(FieldlocError) as e:
        LikelihoodField.load(path, mmap=True)
    assert e.value.code == "FIELD_CACHE_INVALID" and str(path) in e.value.message


@pytest.mark.slow
def test_a_tracker_process_refuses_a_corrupt_file(saved, tmp_path):
    path = _corrupt(saved[1], tmp_path / "bad.field.npz", "flipped")
    lane = TrackerProcess(0, path, Config(), None)
    try:
        with pytest.raises(FieldlocError) as e:
            lane.ready(timeout=120)
        assert e.value.code == "FIELD_CACHE_INVALID" and "tracker process 0" in e.value.message
        assert "CRC" in e.value.message and str(path) in e.value.message
        assert not lane._proc.is_alive()
    finally:
        lane.close()


def _mapping(pid: int, path: Path) -> dict:
    """Sum of the kB figures of process pid's mappings of `path`, and their permissions."""
    total, perms = {}, set()
    for block in re.split(r"\n(?=[0-9a-f]+-[0-9a-f]+ )", Path(f"/proc/{pid}/smaps").read_text()):
        head = block.split("\n", 1)[0].split()
        if head[-1] == str(path):
            perms.add(head[1])
            for k, v in re.findall(r"^(\w+):\s+(\d+) kB", block, re.M):
                total[k] = total.get(k, 0) + int(v)
    return total | {"perms": perms}


@pytest.mark.slow
def test_tracker_processes_share_the_field_pages(street, tmp_path, monkeypatch):  # noqa: F811
    monkeypatch.setenv("FIELDLOC_CACHE", str(tmp_path))
    config = Config.model_validate({"service": {"processes": 2}})
    with service(street, config, warm_up=True) as (_, server):
        path = server.shared.path
        assert path.parent == tmp_path and path.stat().st_size >= street.field.nbytes
        field_kb = street.field.nbytes / 1024
        for lane in server.lanes:
            m = _mapping(lane.pid, path)
            assert m["perms"] == {"r--s"}, m  # read-only, shared with the file
            # every page mapped (the CRC check reads them all) and none the process's own: the page cache's, shared
            # by this service and both children, so each is charged about a third of it
            assert m["Rss"] >= 0.9 * field_kb and m["Private_Clean"] == m["Private_Dirty"] == 0, m
            assert m["Shared_Clean"] == m["Rss"] and m["Pss"] < 0.4 * m["Rss"], m
    assert not path.exists() and list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_the_service_process_keeps_only_its_mapping_of_the_field(street, tmp_path, monkeypatch):  # noqa: F811
    """`fieldloc serve`'s start (server.start_server): the field it loads is freed once the server runs (nothing
    refers to it) while the service's own process maps the shared file's pages read-only."""
    monkeypatch.setenv("FIELDLOC_CACHE", str(tmp_path))
    private = []

    def load_field(map_file, config):
        field, info = real_load_field(map_file, config)
        private.extend(weakref.ref(g.blocks) for g in field.levels)
        return field, info

    real_load_field = server_module.load_field
    monkeypatch.setattr(server_module, "load_field", load_field)
    config = Config.model_validate({"service": {"processes": 2}})
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(zenoh_config("peer", listen=[endpoint])) as session, \
            server_module.start_server(session, street.root / "map.pcd", config, lambda _: None) as server:
        gc.collect()
        assert private and all(ref() is None for ref in private)
        field_kb = server.shared.field.nbytes / 1024
        m = _mapping(os.getpid(), server.shared.path)
        assert m["perms"] == {"r--s"} and m["Rss"] >= 0.9 * field_kb and m["Private_Dirty"] == 0, m


@pytest.mark.slow
def test_a_failed_start_stops_the_processes_and_removes_the_file(street, tmp_path, monkeypatch):  # noqa: F811
    monkeypatch.setenv("FIELDLOC_CACHE", str(tmp_path))
    started = []
    real_ready = TrackerProcess.ready

    def second_fails(lane, timeout=600.0):
        started.append(lane)
        if lane.index == 1:
            raise FieldlocError("TRACKER_DIED", "tracker process 1 did not start (test)")
        return real_ready(lane, timeout)

    monkeypatch.setattr(trackers.TrackerProcess, "ready", second_fails)
    config = Config.model_validate({"service": {"processes": 2}})
    with pytest.raises(FieldlocError, match="tracker process 1"):
        with service(street, config):
            pass
    assert [lane.index for lane in started] == [0, 1] and not any(lane._proc.is_alive() for lane in started)
    assert list(tmp_path.iterdir()) == []


def test_a_cache_folder_that_cannot_be_made_is_cache_unwritable(saved, tmp_path, monkeypatch):
    (tmp_path / "file").write_text("")
    monkeypatch.setenv("FIELDLOC_CACHE", str(tmp_path / "file" / "cache"))  # under a file: no folder can be made
    with pytest.raises(FieldlocError) as e:
        SharedField(saved[0])
    assert e.value.code == "CACHE_UNWRITABLE" and "FIELDLOC_CACHE" in e.value.message


@pytest.mark.slow
def test_the_file_of_a_killed_service_is_removed_by_the_next(saved, tmp_path, monkeypatch):
    """A SIGKILLed service cannot remove its shared file; the next SharedField removes every one whose service's pid
    is gone, and keeps a live service's (and any other file)."""
    monkeypatch.setenv("FIELDLOC_CACHE", str(tmp_path))
    import subprocess
    import sys

    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    orphan = tmp_path / f"fieldloc-shared-{gone.stdout.strip()}-abc.field.npz"
    alive = tmp_path / f"fieldloc-shared-{os.getpid()}-def.field.npz"
    other = tmp_path / "map.pcd.field.npz"
    for p in (orphan, alive, other):
        p.write_bytes(b"x")
    shared = SharedField(saved[0])
    try:
        assert not orphan.exists() and alive.exists() and other.exists()
        assert shared.path.name.startswith(f"fieldloc-shared-{os.getpid()}-")
    finally:
        shared.close()
    assert not shared.path.exists()
