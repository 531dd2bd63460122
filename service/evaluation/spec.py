"""The `fieldloc eval` spec: a YAML list of runs, checked whole (unknown keys, missing files, invalid config
overrides) before anything runs; every error names the spec's line and the key."""

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from pydantic import ValidationError

from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.se3 import parse_initial_pose
from fieldloc.service.config import Config
from fieldloc.service.datasets.bags import is_bag
from fieldloc.service.datasets.kitti import is_dataset

RUN_KEYS = {"name", "dataset", "topic", "groundtruth", "map", "config", "localize", "initial_pose"}
MAP_KEYS = {"file", "every", "offset"}
LOCALIZE_KEYS = {"every", "offset"}
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


@dataclass
class RunSpec:
    """One run, paths resolved: `map_file` when the spec names a map, else the map is built from the dataset's
    scans map_offset, map_offset + map_every, ...; localised scans offset, offset + every, ..."""

    name: str
    dataset: str
    map_file: str | None
    map_every: int
    map_offset: int
    config: dict
    every: int
    offset: int
    initial_pose: list[float] | None  # x y z roll pitch yaw (m, deg)
    topic: str | None = None  # a bag's PointCloud2 topic
    groundtruth: str | None = None  # a bag's TUM or KITTI ground truth


def data_root() -> str:
    """FIELDLOC_DATA, default ../shared/data relative to the current folder."""
    return os.environ.get("FIELDLOC_DATA", str(Path.cwd() / ".." / "shared" / "data"))


class _Node:
    """A YAML value with the line (1-based) of every key below it, by dotted path."""

    def __init__(self, path: Path, root: yaml.Node):
        self.path = path
        self.lines: dict[str, int] = {}
        self.value = self._convert(root, "")

    def _convert(self, node: yaml.Node, where: str):
        if isinstance(node, yaml.MappingNode):
            out = {}
            for k, v in node.value:
                key = str(yaml.safe_load(yaml.serialize(k)))
                child = f"{where}.{key}" if where else key
                self.lines[child] = k.start_mark.line + 1
                out[key] = self._convert(v, child)
            return out
        if isinstance(node, yaml.SequenceNode):
            out = []
            for n, item in enumerate(node.value):
                child = f"{where}[{n}]"
                self.lines[child] = item.start_mark.line + 1
                out.append(self._convert(item, child))
            return out
        return yaml.safe_load(yaml.serialize(node))

    def error(self, where: str, what: str) -> FieldlocError:
        line = self.lines.get(where)
        probe = where
        while line is None and probe:
            probe = re.sub(r"(\.[^.\[]*|\[\d+\])$", "", probe)
            line = self.lines.get(probe)
        return FieldlocError(Code.SPEC_INVALID, f"{self.path}:{line or 1}: {where or 'spec'}: {what}")


def _expand(text: str, base: Path) -> str:
    text = text.replace("${FIELDLOC_DATA}", data_root()).replace("$FIELDLOC_DATA", data_root())
    p = Path(os.path.expanduser(text))
    return str((p if p.is_absolute() else base / p).resolve())


def _int(doc: _Node, value, where: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise doc.error(where, f"expected an integer >= {minimum}, got {value!r}")
    return value


def _keys(doc: _Node, value, where: str, allowed: set[str]) -> dict:
    if not isinstance(value, dict):
        raise doc.error(where, "expected a mapping")
    for key in value:
        if key not in allowed:
            raise doc.error(f"{where}.{key}" if where else key, f"unknown key (allowed: {', '.join(sorted(allowed))})")
    return value


def load_spec(path: str | Path) -> list[RunSpec]:
    """Parse and check an eval spec: `runs:` a list of runs (see the README). Raises SPEC_INVALID naming
    file:line: key on an unknown key, a missing file or folder, a bad value or an invalid config override."""
    path = Path(path)
    try:
        root = yaml.compose(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise FieldlocError(Code.SPEC_INVALID, f"{path}: cannot read YAML ({e})") from None
    if root is None:
        raise FieldlocError(Code.SPEC_INVALID, f"{path}: empty spec")
    doc = _Node(path, root)
    top = _keys(doc, doc.value, "", {"runs"})
    runs = top.get("runs")
    if not isinstance(runs, list) or not runs:
        raise doc.error("runs", "expected a non-empty list of runs")
    base = path.resolve().parent
    out, names = [], set()
    for n, run in enumerate(runs):
        out.append(_run_spec(doc, run, f"runs[{n}]", base, names))
    return out


def _run_spec(doc: _Node, run, w: str, base: Path, names: set[str]) -> RunSpec:
    """One run of the spec, at `w` (runs[n]), checked; its name is added to `names`, the names before it."""
    _keys(doc, run, w, RUN_KEYS)
    for key in ("name", "dataset"):
        if key not in run:
            raise doc.error(w, f"missing key {key!r}")
    name = str(run["name"])
    if not _NAME.match(name):
        raise doc.error(f"{w}.name", f"{name!r}: use letters, digits, '.', '_', '-' (it names a folder)")
    if name in names:
        raise doc.error(f"{w}.name", f"{name!r}: a run of that name comes earlier")
    names.add(name)
    dataset, topic, groundtruth = _dataset(doc, run, w, base)
    m = _keys(doc, run.get("map", {}), f"{w}.map", MAP_KEYS)
    map_file = None
    if "file" in m:
        if "every" in m or "offset" in m:
            raise doc.error(f"{w}.map", "give either file or every/offset (build from the dataset), not both")
        map_file = _expand(str(m["file"]), base)
        if not Path(map_file).is_file():
            raise doc.error(f"{w}.map.file", f"{map_file}: no such map file")
    overrides, cfg = _config(doc, run, w)
    loc = _keys(doc, run.get("localize", {}), f"{w}.localize", LOCALIZE_KEYS)
    return RunSpec(name, dataset, map_file,
                   _int(doc, m.get("every", cfg.map.every), f"{w}.map.every", 1),
                   _int(doc, m.get("offset", cfg.map.offset), f"{w}.map.offset", 0),
                   overrides,
                   _int(doc, loc.get("every", 2), f"{w}.localize.every", 1),
                   _int(doc, loc.get("offset", 1), f"{w}.localize.offset", 0), _initial_pose(doc, run, w), topic,
                   groundtruth)


def _dataset(doc: _Node, run: dict, w: str, base: Path) -> tuple[str, str | None, str | None]:
    """(dataset, topic, groundtruth) of a run, paths resolved; topic and groundtruth only for a bag."""
    dataset = _expand(str(run["dataset"]), base)
    bag = is_bag(Path(dataset))
    if not is_dataset(Path(dataset)):
        raise doc.error(f"{w}.dataset", f"{dataset}: no such dataset (a folder with scans/ or velodyne/, "
                                        "a .bag, .mcap, .db3 or rosbag2 folder)")
    topic, groundtruth = run.get("topic"), run.get("groundtruth")
    if (topic is not None or groundtruth is not None) and not bag:
        raise doc.error(f"{w}.topic" if topic is not None else f"{w}.groundtruth",
                        "applies to bag datasets only (a folder's ground truth is its poses.txt)")
    if topic is not None and not (isinstance(topic, str) and topic):
        raise doc.error(f"{w}.topic", f"expected a topic name, got {topic!r}")
    if groundtruth is not None:
        groundtruth = _expand(str(groundtruth), base)
        if not Path(groundtruth).is_file():
            raise doc.error(f"{w}.groundtruth", f"{groundtruth}: no such file")
    return dataset, topic, groundtruth


def _config(doc: _Node, run: dict, w: str) -> tuple[dict, Config]:
    """(the run's config overrides, the config they make), checked, its landmark map's file included."""
    overrides = run.get("config", {}) or {}
    if not isinstance(overrides, dict):
        raise doc.error(f"{w}.config", "expected a mapping of config overrides")
    try:
        cfg = Config.model_validate(overrides)
    except ValidationError as e:
        err = e.errors()[0]
        key = ".".join(str(p) for p in err["loc"])
        what = "unknown key" if err["type"] == "extra_forbidden" else err["msg"]
        raise doc.error(f"{w}.config.{key}", what) from None
    if cfg.landmarks.map and not Path(cfg.landmarks.map).is_file():
        raise doc.error(f"{w}.config.landmarks.map", f"{cfg.landmarks.map}: no such file")
    return overrides, cfg


def _initial_pose(doc: _Node, run: dict, w: str) -> list[float] | None:
    """The run's initial_pose as its six values (x y z m, roll pitch yaw deg; "x y z roll pitch yaw" or a list),
    finite, or None."""
    pose = run.get("initial_pose")
    if pose is None:
        return None
    try:
        finite = np.all(np.isfinite(parse_initial_pose(pose)))
    except FieldlocError:
        finite = False
    if not finite:
        raise doc.error(f"{w}.initial_pose", "expected 'x y z roll pitch yaw' (m, deg)")
    return [float(v) for v in (pose.split() if isinstance(pose, str) else pose)]
