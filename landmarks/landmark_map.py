"""The landmark map: id -> position (map frame, m) and an optional position sigma (m), from YAML or CSV.

YAML: `landmarks: {ID: {position: [x, y, z], sigma: s}}` (z defaults to 0, sigma to 0). CSV: a header with
`id, x, y` and optionally `z, sigma`. Duplicate ids, missing or non-finite coordinates and negative sigmas are
LANDMARK_MAP_INVALID errors naming the file and the landmark; the whole file is refused.
"""

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError


@dataclass
class LandmarkMap:
    ids: tuple[str, ...]
    positions: np.ndarray  # (K, 3) float64, map frame
    sigmas: np.ndarray  # (K,) position standard deviation, m

    def __post_init__(self):
        self._rows = {ident: k for k, ident in enumerate(self.ids)}

    def index(self, landmark_id: str) -> int | None:
        """Row of `landmark_id`, or None when the map has no such landmark."""
        return self._rows.get(str(landmark_id))

    def __len__(self) -> int:
        return len(self.ids)


def make_landmark_map(entries: list[tuple[str, list[float], float]], name: str) -> LandmarkMap:
    """A validated map from (id, [x, y] or [x, y, z], sigma) entries; `name` is used in error messages."""
    ids, positions, sigmas = [], [], []
    for ident, position, sigma in entries:
        ident = str(ident)
        if ident in ids:
            raise FieldlocError(Code.LANDMARK_MAP_INVALID, f"{name}: duplicate landmark id {ident!r}")
        try:
            p = np.array([float(v) for v in position], dtype=np.float64)
            sigma = float(sigma)
        except (TypeError, ValueError):
            raise FieldlocError(Code.LANDMARK_MAP_INVALID, f"{name}: landmark {ident!r}: position must be numbers, "
                                                           f"got {position!r}") from None
        if p.shape not in ((2,), (3,)) or not np.isfinite(p).all():
            raise FieldlocError(Code.LANDMARK_MAP_INVALID, f"{name}: landmark {ident!r}: position must be 2 or 3 "
                                                           f"finite numbers, got {position!r}")
        if not sigma >= 0:
            raise FieldlocError(Code.LANDMARK_MAP_INVALID,
                                f"{name}: landmark {ident!r}: sigma must be >= 0, got {sigma}")
        ids.append(ident)
        positions.append(np.append(p, 0.0) if p.shape == (2,) else p)
        sigmas.append(sigma)
    if not ids:
        raise FieldlocError(Code.LANDMARK_MAP_INVALID, f"{name}: no landmarks")
    return LandmarkMap(tuple(ids), np.array(positions), np.array(sigmas))


def _yaml_entries(path: Path) -> list:
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise FieldlocError(Code.LANDMARK_MAP_INVALID, f"{path}: cannot parse YAML ({e})") from None
    if not isinstance(data, dict) or not isinstance(data.get("landmarks"), dict):
        raise FieldlocError(Code.LANDMARK_MAP_INVALID, f"{path}: expected a mapping 'landmarks: {{id: {{position: "
                                                       "[x, y, z], sigma: s}}}}'")
    entries = []
    for ident, entry in data["landmarks"].items():
        if not isinstance(entry, dict) or "position" not in entry or set(entry) - {"position", "sigma"}:
            raise FieldlocError(Code.LANDMARK_MAP_INVALID, f"{path}: landmark {ident!r}: expected position and "
                                                           "optional sigma")
        entries.append((ident, entry["position"], entry.get("sigma", 0.0)))
    return entries


def _csv_entries(path: Path) -> list:
    rows = list(csv.DictReader(path.read_text().splitlines()))
    entries = []
    for line, row in enumerate(rows, start=2):
        if None in row or not {"id", "x", "y"} <= set(row) or set(row) - {"id", "x", "y", "z", "sigma"}:
            raise FieldlocError(Code.LANDMARK_MAP_INVALID, f"{path}:{line}: columns are id, x, y[, z][, sigma]")
        if row["id"] in {e[0] for e in entries}:
            raise FieldlocError(Code.LANDMARK_MAP_INVALID, f"{path}:{line}: duplicate landmark id {row['id']!r}")
        position = [row["x"], row["y"]] + ([row["z"]] if row.get("z") else [])
        entries.append((row["id"], position, row.get("sigma") or 0.0))
    return entries


def load_landmark_map(path: str | Path) -> LandmarkMap:
    """Read a landmark map from .yaml/.yml or .csv."""
    path = Path(path)
    if not path.is_file():
        raise FieldlocError(Code.LANDMARK_MAP_INVALID, f"{path}: no such file")
    if path.suffix.lower() in (".yaml", ".yml"):
        entries = _yaml_entries(path)
    elif path.suffix.lower() == ".csv":
        entries = _csv_entries(path)
    else:
        raise FieldlocError(Code.LANDMARK_MAP_INVALID, f"{path}: unknown format (use .yaml or .csv)")
    return make_landmark_map(entries, str(path))
