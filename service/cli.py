"""The `fieldloc` command line: map, field, localize, bench, demo."""

import json
import logging
import sys
from importlib.metadata import version
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from tqdm import tqdm

from fieldloc.matching.atomic import atomic_write_text
from fieldloc.matching.cloud import write_pcd
from fieldloc.matching.config import load_config
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.fieldcache import load_field
from fieldloc.matching.localizer import Localizer
from fieldloc.matching.se3 import pose_error, pose_from_xyzrpy

from .dataset import dataset_map, open_dataset, write_kitti_poses

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False, help="fieldloc: 3D lidar localisation against a prior map.")
map_app = typer.Typer(no_args_is_help=True, help="Build point-cloud maps.")
field_app = typer.Typer(no_args_is_help=True, help="Build likelihood fields.")
app.add_typer(map_app, name="map")
app.add_typer(field_app, name="field")

ConfigOption = typer.Option(None, "--config", help="YAML file overriding configs/default.yaml.")


def _version(value: bool) -> None:
    if value:
        typer.echo(f"fieldloc {version('fieldloc')}")
        raise typer.Exit()


@app.callback()
def _root(_: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version.")):
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")


def parse_initial_pose(text: str) -> np.ndarray:
    """T from "x y z roll pitch yaw" (metres, degrees; R = Rz(yaw) Ry(pitch) Rx(roll))."""
    try:
        x, y, z, roll, pitch, yaw = (float(v) for v in text.split())
    except ValueError:
        raise FieldlocError("INITIAL_POSE_INVALID", f"--initial-pose {text!r}: expected 'x y z roll pitch yaw'") from None
    return pose_from_xyzrpy(x, y, z, *np.radians([roll, pitch, yaw]))


@map_app.command("build")
def map_build(dataset: Path, output: Path = typer.Option(..., "-o", "--output", help="Map file to write (.pcd)."),
              every: Optional[int] = typer.Option(None, help="Use every N-th scan (default: config map.every)."),
              offset: Optional[int] = typer.Option(None, help="First scan (default: config map.offset)."),
              voxel: Optional[float] = typer.Option(None, help="Voxel size in m (default: config map.voxel)."),
              config: Optional[Path] = ConfigOption):
    """Merge scans of a KITTI-like DATASET with their poses into a map.

    Example: fieldloc map build ../shared/data/kitti00-keyframes --every 2 --offset 0 --voxel 0.2 -o map.pcd
    """
    cfg = load_config(config)
    ds = open_dataset(dataset)
    every = cfg.map.every if every is None else every
    offset = cfg.map.offset if offset is None else offset
    points = dataset_map(ds, range(offset, len(ds), every), cfg.map.voxel if voxel is None else voxel,
                         cfg.preprocess.min_range, cfg.preprocess.max_range)
    write_pcd(output, points)
    typer.echo(f"{output}: {len(points)} points")


@field_app.command("build")
def field_build(map_file: Path, config: Optional[Path] = ConfigOption,
                rebuild: bool = typer.Option(False, help="Build even when a valid cache exists.")):
    """Build the likelihood field of MAP_FILE and cache it beside the map.

    Example: fieldloc field build map.pcd
    """
    field, info = load_field(map_file, load_config(config).field, rebuild=rebuild)
    what = "loaded" if info["cached"] else "built"
    typer.echo(f"{info['cache']}: {what} in {info['seconds']:.2f} s, {field.nbytes / 1e6:.1f} MB, "
               f"{len(field.levels)} levels")


@app.command()
def localize(dataset: Path, map_file: Path = typer.Option(..., "--map", help="Prior map (.pcd/.ply/.laz)."),
             output: Path = typer.Option(..., "-o", "--output", help="KITTI poses file to write."),
             every: int = typer.Option(1, help="Localise every N-th scan."), offset: int = typer.Option(0),
             initial_pose: Optional[str] = typer.Option(None, help='"x y z roll pitch yaw" (m, deg) of the first scan.'),
             config: Optional[Path] = ConfigOption):
    """Localise the scans of DATASET against a map; writes one KITTI pose line per localised scan.

    Example: fieldloc localize ../shared/data/kitti00-keyframes --map map.pcd --every 2 --offset 1 -o traj.txt
    """
    cfg = load_config(config)
    ds = open_dataset(dataset)
    selected = list(range(offset, len(ds), every))
    if not selected:
        raise FieldlocError("DATASET_EMPTY", f"{ds.root}: no scans selected (offset {offset}, every {every})")
    if initial_pose is not None:
        T0 = parse_initial_pose(initial_pose)
    elif ds.poses is not None:
        T0 = ds.poses[selected[0]]
    else:
        raise FieldlocError("INITIAL_POSE_MISSING", f"{ds.root}: no poses.txt; give --initial-pose")
    field, _ = load_field(map_file, cfg.field)
    localizer = Localizer(field, cfg)
    localizer.reset(T0)
    poses, errors = [], []
    for i in tqdm(selected, desc="localising"):
        est = localizer.step(ds.scan(i), name=str(ds.scan_files[i]))
        poses.append(est.T_map_lidar)
        if ds.poses is not None and i not in ds.unscored:
            errors.append(pose_error(ds.poses[i], est.T_map_lidar))
    write_kitti_poses(output, poses)
    msg = f"{output}: {len(poses)} poses"
    if errors:
        e = np.array(errors)
        msg += f"; against poses.txt: ATE RMSE {np.sqrt(np.mean(e[:, 0] ** 2)):.3f} m, max {e[:, 0].max():.3f} m"
    typer.echo(msg)


@app.command()
def bench(dataset: Path, hard: bool = typer.Option(False, "--hard", help="4x the x, y and yaw perturbation."),
          limit: Optional[int] = typer.Option(None, help="Only the first N query scans."),
          seed: int = typer.Option(0, help="Seed of the perturbation draws."),
          peers: Optional[str] = typer.Option(None, help="Comma-separated peers (default: all installed)."),
          no_peer_p2: bool = typer.Option(False, "--no-peer-p2", help="Run P2 for fieldloc only."),
          json_out: Optional[Path] = typer.Option(None, "--json", help="Write the results as JSON."),
          config: Optional[Path] = ConfigOption):
    """The standard protocol (P1, P2; --hard) with fieldloc beside the peers.

    Example: fieldloc bench ../shared/data/kitti00-keyframes --json bench.json
    """
    from .bench import format_table, run_bench

    names = [p for p in peers.split(",") if p] if peers is not None else None
    result = run_bench(dataset, load_config(config), hard, limit, seed, names, not no_peer_p2)
    typer.echo(format_table(result))
    if json_out:
        atomic_write_text(json_out, json.dumps(result, indent=2) + "\n")


@app.command()
def demo(dataset: Optional[Path] = typer.Option(None, help="A KITTI-like folder instead of the synthetic street."),
         scans: int = typer.Option(40, help="Synthetic scans to simulate."), config: Optional[Path] = ConfigOption):
    """Build a map, localise scans against it and print per-scan errors: synthetic street, or --dataset DIR.

    Example: fieldloc demo    |    fieldloc demo --dataset ../shared/data/kitti00-keyframes
    """
    from .demo import run_demo

    run_demo(load_config(config), dataset, scans, typer.echo)


def main() -> None:
    """Console entry point: FieldlocError becomes one line on stderr and exit status 2."""
    try:
        app()
    except FieldlocError as e:
        print(f"fieldloc: error: {e}", file=sys.stderr)
        sys.exit(2)
