"""The benchmark peers recover a known small offset on a synthetic scene; missing libraries are skipped."""

import sys

import numpy as np
import pytest

from fieldloc.matching.errors import FieldlocError
from fieldloc.service.bench.peers import PEER_NAMES, make_peers


def _rot(axis: int, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def _pose(rx: float, ry: float, rz: float, t: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _rot(2, rz) @ _rot(1, ry) @ _rot(0, rx)
    T[:3, 3] = t
    return T


def _scene(rng: np.random.Generator, density: float) -> np.ndarray:
    """Random points on a ground plane, three walls and a box (map frame), about `density` points/m^2."""
    u = lambda lo, hi, n: rng.uniform(lo, hi, n)  # noqa: E731
    parts = []

    def rect(n_area: float, make):
        n = int(n_area * density)
        parts.append(make(n))

    rect(30 * 30, lambda n: np.c_[u(-15, 15, n), u(-15, 15, n), np.zeros(n)])  # ground
    rect(30 * 4, lambda n: np.c_[np.full(n, 12.0), u(-15, 15, n), u(0, 4, n)])  # wall x = 12
    rect(30 * 4, lambda n: np.c_[u(-15, 15, n), np.full(n, 10.0), u(0, 4, n)])  # wall y = 10
    rect(30 * 4, lambda n: np.c_[np.full(n, -12.0), u(-15, 15, n), u(0, 4, n)])  # wall x = -12
    # box 2 x 3 x 2 m at x 2..4, y -5..-2: four sides and the top
    rect(3 * 2, lambda n: np.c_[np.full(n, 2.0), u(-5, -2, n), u(0, 2, n)])
    rect(3 * 2, lambda n: np.c_[np.full(n, 4.0), u(-5, -2, n), u(0, 2, n)])
    rect(2 * 2, lambda n: np.c_[u(2, 4, n), np.full(n, -5.0), u(0, 2, n)])
    rect(2 * 2, lambda n: np.c_[u(2, 4, n), np.full(n, -2.0), u(0, 2, n)])
    rect(2 * 3, lambda n: np.c_[u(2, 4, n), u(-5, -2, n), np.full(n, 2.0)])
    points = np.concatenate(parts)
    return points + rng.normal(0.0, 0.005, points.shape)


@pytest.fixture(scope="module")
def problem():
    rng = np.random.default_rng(0)
    map_points = _scene(rng, density=25.0).astype(np.float32)  # ~0.2 m spacing, like the benchmark map
    T_map_lidar = _pose(0.0, 0.0, np.deg2rad(10.0), (1.0, 2.0, 1.8))
    scene = _scene(rng, density=25.0)  # an independent sampling of the same surfaces
    points_lidar = (scene - T_map_lidar[:3, 3]) @ T_map_lidar[:3, :3]  # = inv(T_map_lidar) @ p_map
    D = _pose(np.deg2rad(1.0), np.deg2rad(-1.0), np.deg2rad(2.0), (0.3, -0.2, 0.1))
    return map_points, points_lidar.astype(np.float32), T_map_lidar, T_map_lidar @ D


def _errors(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    dT = np.linalg.inv(T_gt) @ T_est
    angle = np.degrees(np.arccos(np.clip((np.trace(dT[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)))
    return float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3])), float(angle)


_PEERS, _SKIPPED = make_peers()


@pytest.mark.parametrize("name", PEER_NAMES)
def test_peer_recovers_offset(problem, name):
    if name in _SKIPPED:
        pytest.skip(_SKIPPED[name])
    map_points, points_lidar, T_gt, T_init = problem
    (peer,) = [p for p in _PEERS if p.name == name]
    assert _errors(T_init, T_gt)[0] > 0.3
    peer.prepare_map(map_points)
    query = peer.preprocess(points_lidar)
    T_est = peer.register(query, T_init)
    assert T_est.shape == (4, 4) and T_est.dtype == np.float64
    dt, dr = _errors(T_est, T_gt)
    assert dt < 0.02, f"{name}: translation error {dt:.4f} m"
    assert dr < 0.2, f"{name}: rotation error {dr:.4f} deg"


def test_register_before_prepare_map_raises():
    peers, _ = make_peers(["open3d_icp"])
    query = peers[0].preprocess(np.zeros((10, 3), np.float32))
    with pytest.raises(RuntimeError):
        peers[0].register(query, np.eye(4))


def test_missing_module_is_skipped(monkeypatch):
    monkeypatch.setitem(sys.modules, "small_gicp", None)  # makes `import small_gicp` raise ImportError
    peers, skipped = make_peers(["open3d_icp", "small_gicp", "small_vgicp"])
    assert [p.name for p in peers] == ["open3d_icp"]
    assert set(skipped) == {"small_gicp", "small_vgicp"}
    assert "not installed" in skipped["small_gicp"]


def test_missing_open3d_is_skipped(monkeypatch):
    monkeypatch.setitem(sys.modules, "fieldloc.matching.o3d", None)
    peers, skipped = make_peers(["open3d_icp", "open3d_gicp"])
    assert peers == [] and set(skipped) == {"open3d_icp", "open3d_gicp"}
    assert skipped["open3d_icp"].startswith("open3d not installed")


def test_default_is_all_available_and_unknown_name_rejected():
    peers, skipped = make_peers()
    assert sorted([p.name for p in peers] + list(skipped)) == sorted(PEER_NAMES)
    with pytest.raises(FieldlocError, match="unknown peer"):
        make_peers(["no_such_peer"])
