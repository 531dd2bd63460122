"""The command line's bad input: every error path reachable without real work ends in one line on stderr, `fieldloc:
error: CODE: message`, and exit status 2, its code in the registry; a command whose optional extra is missing says
which extra to install in that one line."""

import re

import pytest

from fieldloc.matching import errors
from fieldloc.service.cli import main

from conftest import KITTI, fieldloc

LINE = re.compile(r"fieldloc: error: ([A-Z][A-Z0-9_]+): \S")


@pytest.fixture
def files(tmp_path):
    """A config with an unknown key, a spec that is no mapping, a folder that is not empty."""
    (tmp_path / "bad.yaml").write_text("bogus: 1\n")
    (tmp_path / "spec.yaml").write_text("not a spec\n")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("")
    return tmp_path


def cases(t):
    """(arguments, the code they end in): bad files, bad option values, missing data, bad poses and robot ids."""
    none = t / "none.pcd"
    return [
        (["map", "build", t / "nothing", "-o", t / "m.pcd"], "DATASET_INVALID"),
        (["map", "build", KITTI, "-o", t / "m.pcd", "--config", t / "bad.yaml"], "CONFIG_INVALID"),
        (["field", "build", none], "MAP_UNREADABLE"),
        (["localize", KITTI, "--map", none, "-o", t / "t.txt", "--initial-pose", "1 2"], "INITIAL_POSE_INVALID"),
        (["localize", KITTI, "--map", none, "-o", t / "t.txt", "--offset", "100000"], "DATASET_EMPTY"),
        (["localize", KITTI, "--map", none, "-o", t / "t.txt"], "MAP_UNREADABLE"),
        (["relocalize", KITTI, "--map", none, "--scan", "1", "--near", "0 0 0 0 0 0"], "NEAR_INVALID"),
        (["relocalize", KITTI, "--map", none, "--scan", "99999"], "SCAN_INDEX"),
        (["bench", KITTI, "--variant", "bad"], "VARIANT_INVALID"),
        (["bench-global", t / "nothing"], "DATASET_INVALID"),
        (["bench-landmarks", t / "nothing"], "DATASET_INVALID"),
        (["bench-reliability", "--part", "nope"], "BENCH_INVALID"),
        (["bench-service", "--stream", "nope"], "BENCH_INVALID"),
        (["report", t / "x.json", "-o", t / "out.md", "--readme", t / "missing.md"], "REPORT_INVALID"),
        (["calibrate", "motion", t / "nothing", "-o", t / "m.yaml"], "DATASET_INVALID"),
        (["calibrate", "sensor", KITTI, "--map", none, "-o", t / "s.yaml"], "MAP_UNREADABLE"),
        (["eval", t / "spec.yaml"], "SPEC_INVALID"),
        (["simulate", t / "sim", "--scans", "1"], "SIMULATE_INVALID"),
        (["serve", "--map", none], "MAP_UNREADABLE"),
        (["certs", t / "full", "--robots", "r1"], "CERTS_DIR_NOT_EMPTY"),
        (["certs", t / "new", "--robots", "service"], "ROBOT_ID_INVALID"),
        (["acl", "--robots", "a b"], "ROBOT_ID_INVALID"),
        (["replay", KITTI, "--robot", "map"], "ROBOT_ID_INVALID"),
        (["view", "--web", "--save", t / "x.rrd"], "VIEW_OPTIONS"),
    ]


def run(args, monkeypatch, capsys) -> tuple[int, str]:
    """`fieldloc ARGS` in this process (as the console script runs it): (exit status, stderr)."""
    monkeypatch.setattr("sys.argv", ["fieldloc", *map(str, args)])
    with pytest.raises(SystemExit) as e:
        main()
    return e.value.code, capsys.readouterr().err


@pytest.mark.slow  # some paths open a Zenoh session (serve, replay)
def test_every_error_path_is_one_line_with_a_registered_code(files, monkeypatch, capsys):
    registry = getattr(errors, "CODES", None)  # the error-code registry, where it exists
    seen = set()
    for args, code in cases(files):
        status, err = run(args, monkeypatch, capsys)
        lines = err.strip().splitlines()
        assert status == 2 and len(lines) == 1, (args, status, err)
        match = LINE.match(lines[0])
        assert match and match.group(1) == code, (args, err)
        seen.add(code)
    if registry is not None:
        assert seen <= set(registry), sorted(seen - set(registry))


@pytest.mark.slow  # fieldloc processes
@pytest.mark.parametrize("args, module, code, extra", [
    (["bench-reliability"], "hypothesis", "HYPOTHESIS_MISSING", "test"),
    (["certs", "{tmp}/certs", "--robots", "r1"], "cryptography", "CRYPTOGRAPHY_MISSING", "security"),
    (["view"], "rerun", "VIEW_NOT_INSTALLED", "view"),
])
def test_a_missing_extra_is_one_line_naming_it(args, module, code, extra, tmp_path):
    r = fieldloc(*(a.format(tmp=tmp_path) for a in args), without=[module])
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert lines[0].startswith(f"fieldloc: error: {code}: ") and f"pip install 'fieldloc[{extra}]'" in lines[0]
