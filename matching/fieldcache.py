"""A map's likelihood field, cached beside the map file (or in FIELDLOC_CACHE when that folder is read-only)."""

import hashlib
import logging
import os
import time
from pathlib import Path

from .codes import Code
from .config import FieldConfig
from .errors import FieldlocError
from .field import LikelihoodField
from .maps import load_map

log = logging.getLogger("fieldloc")


def cache_dir() -> Path:
    """FIELDLOC_CACHE, default ~/.cache/fieldloc: where generated maps and read-only maps' fields go."""
    return Path(os.environ.get("FIELDLOC_CACHE", Path.home() / ".cache" / "fieldloc"))


def field_key(map_path: str | Path, config: FieldConfig) -> str:
    """Hash of the map file's bytes and the field parameters: a cache is valid only for the same both."""
    h = hashlib.sha256(Path(map_path).read_bytes())
    h.update(config.model_dump_json().encode())
    return h.hexdigest()


def cache_path(map_path: str | Path) -> Path:
    """Where the field of a map is cached by default: beside the map file."""
    map_path = Path(map_path)
    return map_path.with_name(map_path.name + ".field.npz")


def generated_map_file(kind: str, *inputs: object) -> Path:
    """Where a map that a command generates goes: FIELDLOC_CACHE, named by a hash of its inputs and parameters."""
    key = hashlib.sha256("|".join(str(v) for v in inputs).encode()).hexdigest()[:16]
    return cache_dir() / f"{kind}-map-{key}.pcd"


def field_cache_file(map_path: str | Path, key: str) -> Path:
    """Beside the map when its folder is writable, else in cache_dir() under a name keyed by the hash."""
    path = cache_path(map_path)
    if os.access(path.parent, os.W_OK):
        return path
    return cache_dir() / f"{Path(map_path).name}.{key[:16]}.field.npz"


def load_field(map_path: str | Path, config: FieldConfig, rebuild: bool = False) -> tuple[LikelihoodField, dict]:
    """The field of a map file: the cache when it holds this map and config, else built and cached.

    Returns the field and {"cache": path, "cached": bool, "seconds": float, "map_points": int | None}.
    """
    map_path = Path(map_path)
    if not map_path.is_file():
        raise FieldlocError(Code.MAP_UNREADABLE, f"{map_path}: no such map file")
    key = field_key(map_path, config)
    path = field_cache_file(map_path, key)
    t0 = time.perf_counter()
    if path.is_file() and not rebuild:
        try:
            field = LikelihoodField.load(path)
            if field.key == key:
                return field, {"cache": path, "cached": True, "seconds": time.perf_counter() - t0, "map_points": None}
            log.warning("%s: field cache is of another map or config; rebuilding", path)
        except FieldlocError as e:
            log.warning("%s; rebuilding", e)
    points = load_map(map_path)
    t0 = time.perf_counter()
    field = LikelihoodField.build(points, config, key)
    seconds = time.perf_counter() - t0
    field.save(path)
    return field, {"cache": path, "cached": False, "seconds": seconds, "map_points": len(points)}
