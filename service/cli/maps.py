"""`fieldloc map build` and `fieldloc field build`: a point-cloud map from a dataset, a map's likelihood field."""

from pathlib import Path
from typing import Optional

import typer

from fieldloc.matching.cloud import write_pcd
from fieldloc.matching.fieldcache import load_field
from fieldloc.service.cli.common import ConfigOption, GroundtruthOption, TopicOption
from fieldloc.service.config import load_config
from fieldloc.service.datasets.kitti import dataset_map, open_dataset


def map_build(dataset: Path, output: Path = typer.Option(..., "-o", "--output", help="Map file to write (.pcd)."),
              every: Optional[int] = typer.Option(None, help="Use every N-th scan (default: config map.every)."),
              offset: Optional[int] = typer.Option(None, help="First scan (default: config map.offset)."),
              voxel: Optional[float] = typer.Option(None, help="Voxel size in m (default: config map.voxel)."),
              topic: Optional[str] = TopicOption, groundtruth: Optional[Path] = GroundtruthOption,
              config: Optional[Path] = ConfigOption):
    """Merge scans of a KITTI-like DATASET with their poses into a map.

    Example: fieldloc map build ../shared/data/kitti00-keyframes --every 2 --offset 0 --voxel 0.2 -o map.pcd
    """
    cfg = load_config(config)
    ds = open_dataset(dataset, topic, groundtruth)
    every = cfg.map.every if every is None else every
    offset = cfg.map.offset if offset is None else offset
    points = dataset_map(ds, range(offset, len(ds), every), cfg.map.voxel if voxel is None else voxel,
                         cfg.preprocess.min_range, cfg.preprocess.max_range)
    write_pcd(output, points)
    typer.echo(f"{output}: {len(points)} points")


def field_build(map_file: Path, config: Optional[Path] = ConfigOption,
                rebuild: bool = typer.Option(False, help="Build even when a valid cache exists.")):
    """Build the likelihood field of MAP_FILE and cache it beside the map.

    Example: fieldloc field build map.pcd
    """
    field, info = load_field(map_file, load_config(config).field, rebuild=rebuild)
    what = "loaded" if info["cached"] else "built"
    typer.echo(f"{info['cache']}: {what} in {info['seconds']:.2f} s, {field.nbytes / 1e6:.1f} MB, "
               f"{len(field.levels)} levels")
