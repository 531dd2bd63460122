"""docs/service.md's error tables, generated from the code registry (fieldloc.matching.codes) so that a code's
meaning is written once. Rebuild with `python -m fieldloc.service.bench.error_tables docs/service.md`."""

import sys
from pathlib import Path

from fieldloc.matching.atomic import atomic_write_text
from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError

# table name -> (its second column's heading, its codes in the docs' order)
TABLES: dict[str, tuple[str, tuple[Code, ...]]] = {
    "input": ("input", (Code.DECODE_FAILED, Code.SCAN_FIELDS, Code.SCAN_SIZE, Code.SCAN_NONFINITE, Code.SCAN_EMPTY,
                        Code.SCAN_TOO_LARGE, Code.SCAN_TIMES, Code.STAMP_BACKWARDS, Code.NO_INITIAL_POSE,
                        Code.POSE_INVALID, Code.POSE_FRAME, Code.LANDMARKS_INVALID, Code.LANDMARKS_UNUSED,
                        Code.INTERNAL_ERROR, Code.TRACKER_DIED, Code.PAYLOAD_TOO_LARGE, Code.RATE_LIMITED)),
    "cluster": ("when", (Code.CLUSTER_UNREACHABLE, Code.CLUSTER_MAP_MISMATCH, Code.CLUSTER_NAME_INVALID,
                         Code.ROBOT_TWO_OWNERS)),
}
END = "<!-- codes: end -->"


def begin_marker(name: str) -> str:
    """The comment that opens table `name` in the docs."""
    return f"<!-- codes: {name} (generated from fieldloc.matching.codes) -->"


def error_table(heading: str, codes: tuple[Code, ...]) -> str:
    """A markdown table of `codes` and their meanings, the second column headed `heading`."""
    rows = [f"| code | {heading} |", "| --- | --- |"] + [f"| `{code}` | {code.meaning} |" for code in codes]
    return "\n".join(rows)


def replace_error_tables(text: str, name: str = "docs/service.md") -> str:
    """`text` with every table of TABLES, between its begin marker and END, regenerated from the registry."""
    for table, (heading, codes) in TABLES.items():
        begin = begin_marker(table)
        start = text.find(begin)
        end = text.find(END, start)
        if start < 0 or end < 0:
            raise FieldlocError(Code.REPORT_INVALID, f"{name}: no '{begin}' ... '{END}' block to replace")
        text = text[:start] + begin + "\n" + error_table(heading, codes) + "\n" + text[end:]
    return text


if __name__ == "__main__":
    path = Path(sys.argv[1] if len(sys.argv) > 1 else "docs/service.md")
    atomic_write_text(path, replace_error_tables(path.read_text(), str(path)))
