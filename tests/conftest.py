import os
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("FIELDLOC_DATA", ROOT.parent / "shared" / "data"))
KITTI = DATA / "kitti00-keyframes"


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
