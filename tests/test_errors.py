import ast
import re

import numpy as np
import pytest

from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.states import State
from fieldloc.service.bench.error_tables import replace_error_tables
from fieldloc.service.transport.contract import Input

from conftest import ROOT

SOURCES = [p for folder in ("matching", "landmarks", "service") for p in sorted((ROOT / folder).rglob("*.py"))]
# files that name codes without raising them: the registry and the docs' tables
NOT_RAISING = {ROOT / "matching" / "codes.py", ROOT / "service" / "bench" / "error_tables.py"}
CODE_LIKE = re.compile(r"[A-Z][A-Z0-9]*(?:_[A-Z0-9]+)+")
LOG_LINE = re.compile(r"([A-Z][A-Z0-9]*(?:_[A-Z0-9]+)+): ")  # "ROBOT_TWO_OWNERS: robot %s: ..."
# upper-case strings in the sources that are not error codes: environment variables, sysconf and os-release names
NOT_CODES = {"FIELDLOC_CACHE", "FIELDLOC_DATA", "MALLOC_TRIM_THRESHOLD_", "NUMBA_THREADING_LAYER_PRIORITY",
             "PRETTY_NAME", "SC_PAGE_SIZE", "SC_PHYS_PAGES"} | set(State)


def _str(node) -> str | None:
    return node.value if isinstance(node, ast.Constant) and isinstance(node.value, str) else None


def _codes_in(tree: ast.AST) -> dict[str, int]:
    """Every code a source names -> a line: `Code.X`, FieldlocError's first argument, a "code" value in a dict,
    and any code-like string (passed to reject() or decode_json(), compared with e.code, opening a log line)."""
    found = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "Code" \
                and node.attr.isupper():
            found[node.attr] = node.lineno
        elif isinstance(node, ast.Call) and getattr(node.func, "id", None) == "FieldlocError" and node.args \
                and _str(node.args[0]) is not None:
            found[_str(node.args[0])] = node.lineno
        elif isinstance(node, ast.Dict):
            for k, v in zip(node.keys, node.values):
                if k is not None and _str(k) == "code" and _str(v) is not None:
                    found[_str(v)] = node.lineno
        elif (text := _str(node)) is not None:
            match = CODE_LIKE.fullmatch(text) or LOG_LINE.match(text)
            if match and (match.group(1) if match.re is LOG_LINE else text) not in NOT_CODES:
                found[match.group(1) if match.re is LOG_LINE else text] = node.lineno
    return found


def _raised() -> dict[str, str]:
    """code -> the first place (file:line) that raises, reports or logs it."""
    places = {}
    for path in SOURCES:
        if path in NOT_RAISING:
            continue
        for code, line in _codes_in(ast.parse(path.read_text(), str(path))).items():
            places.setdefault(code, f"{path.relative_to(ROOT)}:{line}")
    return places


def test_every_code_the_sources_raise_is_registered():
    unregistered = {code: where for code, where in _raised().items() if code not in Code.__members__}
    assert not unregistered, f"add these to fieldloc.matching.codes with their meaning: {unregistered}"


def test_every_registered_code_is_raised_somewhere():
    dead = set(Code.__members__) - set(_raised())
    assert not dead, f"registered codes nothing raises (remove them): {sorted(dead)}"


def test_the_scan_finds_each_way_a_code_is_written():
    tree = ast.parse('FieldlocError("A_B", "m")\nCode.C_D\nx = {"code": "E_F", "message": ""}\n'
                     'reject(kind, "G_H", "m")\nlog.warning("I_J: robot %s", r)\nos.environ.get("FIELDLOC_DATA")\n'
                     'FieldlocError("SHORT", "m")\nstate = "TRACKING"\n')
    assert set(_codes_in(tree)) == {"A_B", "C_D", "E_F", "G_H", "I_J", "SHORT"}


def test_a_code_equals_its_name_and_has_one_line_of_meaning():
    assert len(Code) >= 90
    for code in Code:
        assert code == code.name and code.meaning.strip() and "\n" not in code.meaning, code.name
    assert f"{Code.MAP_EMPTY}" == "MAP_EMPTY"


def test_an_unregistered_code_is_refused_by_name():
    with pytest.raises(ValueError, match="'MAP_GONE' is not in the registry"):
        FieldlocError("MAP_GONE", "x")
    e = FieldlocError("MAP_EMPTY", "map.pcd: no points")
    assert e.code is Code.MAP_EMPTY and str(e) == "MAP_EMPTY: map.pcd: no points"


def test_hand_checked_meanings_of_codes_raised_by_the_code():
    from fieldloc.landmarks.observations import parse_landmark_message
    from fieldloc.matching.cloud import read_points
    from fieldloc.matching.preprocess import clean_and_crop
    from fieldloc.service.transport.codecs import check_robot_id

    with pytest.raises(FieldlocError) as e:
        check_robot_id("map")
    assert e.value.code == Code.ROBOT_ID_INVALID and "`map`" in e.value.code.meaning
    with pytest.raises(FieldlocError) as e:
        clean_and_crop(np.full((5, 3), np.nan), 1.0, 50.0)
    assert e.value.code == Code.SCAN_EMPTY and e.value.code.meaning == "no points, or none left after the range crop"
    with pytest.raises(FieldlocError) as e:
        read_points("map.xyz")
    assert e.value.code == Code.CLOUD_FORMAT and "unknown format" in e.value.code.meaning
    with pytest.raises(FieldlocError) as e:
        parse_landmark_message({"stamp": 1.0}, "r1/landmarks")
    assert e.value.code == Code.LANDMARKS_INVALID and "documented shape" in e.value.code.meaning
    assert "`service.max_scan_rate`" in Code.RATE_LIMITED.meaning


def test_docs_error_tables_are_the_registry():
    doc = (ROOT / "docs" / "service.md").read_text()
    assert replace_error_tables(doc) == doc, "regenerate: python -m fieldloc.service.bench.error_tables docs/service.md"
    assert "| `TRACKER_DIED` | the tracker process holding this robot died" in doc


def test_a_docs_file_without_the_tables_is_refused():
    with pytest.raises(FieldlocError, match="REPORT_INVALID: x.md: no '<!-- codes: input"):
        replace_error_tables("no tables", "x.md")


ENUM_MODULES = NOT_RAISING | {ROOT / "matching" / "states.py", ROOT / "service" / "transport" / "contract.py"}
KINDS = set(Input)


def _bare(tree: ast.AST, kinds: bool = True) -> list[tuple[int, str]]:
    """Codes and states written as string literals and, with `kinds`, input kinds compared with, listed in a
    comparison or used as a key's topic (key(prefix, robot, "scan")); f-string pieces are text, not values."""
    pieces = {id(v) for node in ast.walk(tree) if isinstance(node, ast.JoinedStr) for v in node.values}
    found = []
    for node in ast.walk(tree):
        if _str(node) is not None and id(node) not in pieces and (node.value in set(Code) or node.value in set(State)):
            found.append((node.lineno, node.value))
        elif isinstance(node, ast.Compare) and kinds:
            for side in [node.left, *node.comparators]:
                items = side.elts if isinstance(side, (ast.Tuple, ast.List, ast.Set)) else [side]
                found += [(i.lineno, i.value) for i in items if _str(i) in KINDS]
        elif kinds and isinstance(node, ast.Call) and getattr(node.func, "id", None) == "key" and len(node.args) == 3 \
                and _str(node.args[2]) in KINDS:
            found.append((node.lineno, node.args[2].value))
    return found


def _handles_inputs(path) -> bool:
    """The modules where "scan", "landmarks", ... are input kinds (elsewhere they also name other things)."""
    rel = path.relative_to(ROOT).as_posix()
    return rel.startswith(("service/transport/", "service/server/")) or rel == "service/bench/fuzz.py"


def test_no_code_state_or_input_kind_is_a_bare_string_outside_its_enum():
    bare = [f"{p.relative_to(ROOT)}:{line} {value!r}" for p in SOURCES if p not in ENUM_MODULES
            for line, value in _bare(ast.parse(p.read_text()), _handles_inputs(p))]
    assert not bare, bare


def test_the_bare_string_scan_sees_each_form():
    found = _bare(ast.parse('x = "TRACKING"\nif kind == "scan": pass\nif k in ("resume", "x"): pass\n'
                            'key(p, r, "initialpose")\nf"{a} TRACKING"\ny = "scan"\n'))
    assert [v for _, v in found] == ["TRACKING", "scan", "resume", "initialpose"]
