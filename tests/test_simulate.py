"""`fieldloc simulate`: a synthetic drive written as a KITTI-like folder that open_dataset reads, with exact poses."""

import sys

import numpy as np
import pytest

from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.o3d import o3d
from fieldloc.service.datasets import synthetic as sy
from fieldloc.service.datasets.kitti import open_dataset
from fieldloc.service.datasets.simulate import simulate, simulated_arguments

from conftest import fieldloc


def _main(monkeypatch, capsys, *args) -> tuple[int, str]:
    """The console entry point in this process (a fresh one costs seconds of imports): (exit status, stderr)."""
    from fieldloc.service.cli import main

    monkeypatch.setattr(sys, "argv", ["fieldloc", *map(str, args)])
    with pytest.raises(SystemExit) as e:
        main()
    return e.value.code, capsys.readouterr().err


def _distances_to_world(ds, seed: int = 0, yaw_deg: float = 0.0) -> np.ndarray:
    """Distance of every scan point, moved into the world by its pose, to the world mesh."""
    world = sy.street_world(seed, (len(ds) - 1) * 2.0, np.radians(yaw_deg))
    scene = sy.raycasting_scene(world)
    points = [ds.scan(i).astype(np.float64) @ ds.poses[i][:3, :3].T + ds.poses[i][:3, 3] for i in range(len(ds))]
    q = o3d.core.Tensor(np.concatenate(points).astype(np.float32))
    return scene.compute_distance(q).numpy()


@pytest.fixture(scope="module")
def exact(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim") / "exact"
    r = fieldloc("simulate", root, "--scans", "6", "--spacing", "2", "--noise", "0")
    assert r.returncode == 0, r.stderr
    return root, r


@pytest.mark.slow
def test_folder_opens_and_poses_are_exact(exact):
    root, r = exact
    assert sorted(p.name for p in root.iterdir()) == ["poses.txt", "scans", "simulate.json", "times.txt"]
    assert simulated_arguments(root) == {"scans": 6, "spacing": 2.0, "speed": 10.0, "noise": 0.0, "seed": 0, "yaw": 0.0}
    assert "6 scans" in r.stdout
    ds = open_dataset(root)
    assert len(ds) == 6 and [f.name for f in ds.scan_files] == [f"{i:06d}.laz" for i in range(6)]
    assert ds.unscored == set()
    assert np.allclose(ds.times, 0.2 * np.arange(6), rtol=0, atol=1e-15)  # 2 m at 10 m/s
    expected = sy.street_path(6, 2.0, seed=0)
    for T, T_exp in zip(ds.poses, expected):
        assert np.array_equal(T, T_exp)  # written at full precision
    assert all(len(ds.scan(i)) > 30_000 for i in range(len(ds)))
    d = _distances_to_world(ds)
    assert d.max() < 3e-4, d.max()  # the LAZ scale's 0.05 mm an axis plus float32 ray casting


def test_noise_spacing_speed_and_yaw(tmp_path):
    root = tmp_path / "yawed"
    simulate(root, scans=3, spacing=2.0, speed=4.0, yaw=30.0, seed=1)  # what the command calls
    ds = open_dataset(root)
    assert np.allclose(ds.times, [0.0, 0.5, 1.0], rtol=0, atol=1e-15)
    Rz = np.eye(4)
    Rz[:2, :2] = [[np.cos(np.pi / 6), -np.sin(np.pi / 6)], [np.sin(np.pi / 6), np.cos(np.pi / 6)]]
    for T, T0 in zip(ds.poses, sy.street_path(3, 2.0, seed=1)):
        assert np.allclose(T, Rz @ T0, atol=1e-12)
    assert np.allclose(ds.poses[0][:3, 0], [np.cos(np.pi / 6), np.sin(np.pi / 6), 0.0])  # heading 30 deg
    d = _distances_to_world(ds, seed=1, yaw_deg=30.0)
    # 0.02 m range noise: the points are off the surface by about the noise, never by much more
    assert 0.005 < np.median(d) < 0.02 and np.quantile(d, 0.999) < 0.08 and d.max() < 0.15, (np.median(d), d.max())


def test_path_long_enough_climbs_and_is_pitched_with_the_road():
    poses = sy.street_path(100, 2.0)
    t = np.array([T[:3, 3] for T in poses])
    # 2 m of horizontal arc length; the chords in the bends and the lidar's 1.73 m lever turning with the road's
    # pitch through the vertical curves change that by less than 2 cm
    assert np.allclose(np.linalg.norm(np.diff(t, axis=0), axis=1), 2.0, atol=0.02)
    street = sy.Street(0)
    s = 5.0 + 2.0 * np.arange(100)
    pitch = -np.degrees(np.arcsin(np.array([T[2, 0] for T in poses])))
    grade = np.degrees(np.arctan(street.slope(s)))
    assert np.allclose(-pitch, grade, atol=1e-9) and np.abs(grade).max() > np.degrees(np.arctan(0.03)) - 1e-9
    # 1.73 m above the road along the lidar's z
    x, y, _ = street.at(s)
    road = np.c_[x, y, street.z(s)]
    assert np.allclose(t - road, np.array([T[:3, 2] for T in poses]) * sy.LIDAR_HEIGHT, atol=1e-12)
    assert t[:, 2].max() - t[:, 2].min() > 1.0  # a slope of a few percent over 40-70 m


@pytest.mark.parametrize("kwargs, named", [
    ({"scans": 1}, "--scans 1"),
    ({"spacing": 0.0}, "--spacing 0.0"),
    ({"spacing": -2.0}, "--spacing -2.0"),
    ({"speed": 0.0}, "--speed 0.0"),
    ({"noise": -0.1}, "--noise -0.1"),
    ({"spacing": float("nan")}, "--spacing nan"),
    ({"speed": float("inf")}, "--speed inf"),
    ({"noise": float("nan")}, "--noise nan"),
    ({"yaw": float("-inf")}, "--yaw -inf"),
    ({"seed": -1}, "--seed -1"),
])
def test_bad_arguments(tmp_path, kwargs, named):
    with pytest.raises(FieldlocError) as e:
        simulate(tmp_path / "out", **kwargs)
    assert e.value.code == "SIMULATE_INVALID" and e.value.message.startswith(named), e.value.message
    assert list(tmp_path.iterdir()) == []  # nothing written, no temporary folder left


def test_bad_arguments_through_the_cli(tmp_path, monkeypatch, capsys):
    for args, named in ((["--spacing", "nan"], "--spacing nan"), (["--scans", "1"], "--scans 1"),
                        (["--speed", "-1"], "--speed -1.0")):
        status, err = _main(monkeypatch, capsys, "simulate", tmp_path / "out", *args)
        assert status == 2 and err.count("\n") == 1, err  # one line
        assert err.startswith("fieldloc: error: SIMULATE_INVALID: " + named), err
    assert list(tmp_path.iterdir()) == []


def test_existing_folder(tmp_path, monkeypatch, capsys):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("x")
    status, err = _main(monkeypatch, capsys, "simulate", tmp_path / "full", "--scans", "2")
    assert status == 2 and err.count("\n") == 1 and "SIMULATE_INVALID: DIR " in err, err
    assert [p.name for p in (tmp_path / "full").iterdir()] == ["keep.txt"]
    (tmp_path / "file").write_text("x")
    with pytest.raises(FieldlocError, match="SIMULATE_INVALID: DIR .*file"):
        simulate(tmp_path / "file", scans=2)
    (tmp_path / "empty").mkdir()
    simulate(tmp_path / "empty", scans=2, noise=0.0)
    assert len(open_dataset(tmp_path / "empty")) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "file", "full"]  # the temporary folder renamed


def test_an_interrupted_run_leaves_nothing(tmp_path, monkeypatch):
    import fieldloc.service.datasets.simulate as sim

    def fail(path, points):
        raise KeyboardInterrupt

    monkeypatch.setattr(sim, "write_laz", fail)
    with pytest.raises(KeyboardInterrupt):
        sim.simulate(tmp_path / "out", scans=2)
    assert list(tmp_path.iterdir()) == []
