"""`fieldloc localize` (a dataset's scans tracked against a map, offline) and `fieldloc relocalize` (scans found
in the map with no prior)."""

from pathlib import Path
from typing import Optional

import typer

from fieldloc.landmarks.observations import load_observations
from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.fieldcache import load_field
from fieldloc.matching.se3 import parse_initial_pose, pose_error
from fieldloc.service.cli.common import (
    ConfigOption,
    GroundtruthOption,
    GrpcPortOption,
    SaveOption,
    TopicOption,
    WebPortOption,
)
from fieldloc.service.cli.common import hold_view as _hold_view  # the names these bodies have always called
from fieldloc.service.cli.common import open_view as _open_view
from fieldloc.service.cli.common import selection as _selection
from fieldloc.service.config import load_config
from fieldloc.service.datasets.kitti import open_dataset, write_kitti_poses


def localize(dataset: Path, map_file: Path = typer.Option(..., "--map", help="Prior map (.pcd/.ply/.laz)."),
             output: Path = typer.Option(..., "-o", "--output", help="KITTI poses file to write."),
             every: int = typer.Option(1, help="Localise every N-th scan."), offset: int = typer.Option(0),
             initial_pose: Optional[str] = typer.Option(None, help='"x y z roll pitch yaw" (m, deg) of the first scan.'),
             landmarks: Optional[Path] = typer.Option(None, help="Landmark sightings (CSV) to fuse; needs "
                                                                 "fusion.enabled and landmarks.map in the config."),
             topic: Optional[str] = TopicOption, groundtruth: Optional[Path] = GroundtruthOption,
             view: bool = typer.Option(False, "--view", help="Show the run in Rerun's web viewer (the view extra)."),
             save: Optional[Path] = SaveOption, web_port: int = WebPortOption, grpc_port: int = GrpcPortOption,
             config: Optional[Path] = ConfigOption):
    """Localise the scans of DATASET against a map; writes one KITTI pose line per localised scan. With
    fusion.enabled in the config the GTSAM smoother tracks (odometry, matches and --landmarks sightings). --view
    shows the map, the poses, their covariance and the aligned scans in Rerun's web viewer; --save OUT.rrd records
    them.

    Example: fieldloc localize ../shared/data/kitti00-keyframes --map map.pcd --every 2 --offset 1 -o traj.txt --view
    """
    from fieldloc.matching.maps import load_map
    from fieldloc.service.offline.metrics import ate_rmse
    from fieldloc.service.offline.pipeline import (
        Landmarks,
        Progress,
        View,
        dataset_scans,
        offline_tracker,
        run,
        trajectory,
    )

    cfg = load_config(config)
    ds, selected, T0 = _selection(dataset, every, offset, initial_pose, topic, groundtruth)
    messages = load_observations(landmarks) if landmarks is not None else []
    recording = _open_view(view, save, "localize", web_port, grpc_port)
    field, _ = load_field(map_file, cfg.field)
    points_map = load_map(map_file)
    tracker = offline_tracker(field, points_map, cfg)
    if messages and not tracker.fuses_landmarks:
        raise FieldlocError(Code.LANDMARKS_UNUSED, f"{landmarks}: sightings need fusion.enabled in the config")
    feed = Landmarks(messages)
    observers = [feed, Progress(len(selected), "localising")]
    if recording is not None:
        recording.log_map(points_map)
        if cfg.fusion.enabled and cfg.landmarks.map:
            from fieldloc.landmarks.landmark_map import load_landmark_map

            lm = load_landmark_map(cfg.landmarks.map)
            recording.log_landmark_map(list(lm.ids), lm.positions)
        observers.append(View(recording, "robot", feed))
    tracker.reset(T0)
    steps = run(tracker, dataset_scans(ds, selected), observers)
    poses = trajectory(steps, T0)
    write_kitti_poses(output, poses)
    errors = [] if ds.poses is None else [pose_error(ds.poses[s.scan.index], T)[0] for s, T in zip(steps, poses)
                                          if s.scan.index not in ds.unscored]
    msg = f"{output}: {len(poses)} poses"
    if errors:
        msg += f"; against the ground truth: ATE RMSE {ate_rmse(errors):.3f} m, max {max(errors):.3f} m"
    typer.echo(msg)
    _hold_view(recording)


def relocalize(dataset: Path, map_file: Path = typer.Option(..., "--map", help="Prior map (.pcd/.ply/.laz)."),
               scan: list[int] = typer.Option(..., "--scan", help="Index of a scan to localise (repeatable)."),
               near: Optional[str] = typer.Option(None, "--near", help='"x y z roll pitch yaw" (m, deg): search '
                                                                       "only within --radius of this pose."),
               radius: Optional[float] = typer.Option(None, "--radius", help="Metres around --near (needs it)."),
               config: Optional[Path] = ConfigOption):
    """Find scan K of DATASET in the map with no prior: branch and bound over x, y and yaw on the map's ground,
    the best distinct places refined by the matcher; prints the candidates (with their error when the dataset has
    poses) and whether the best is accepted (exit status 0 either way). Several --scan: each, then a summary
    (success within 0.5 m and 2 deg, median and p95 seconds).

    Example: fieldloc relocalize ../shared/data/kitti00-keyframes --map map.pcd --scan 11
    """
    from fieldloc.matching.maps import load_map
    from fieldloc.service.offline.relocalize import relocalize_scans

    cfg = load_config(config)
    if (near is None) != (radius is None) or (radius is not None and not radius > 0):
        raise FieldlocError(Code.NEAR_INVALID, "--near and --radius go together, the radius > 0 m")
    prior = (parse_initial_pose(near, "--near"), radius) if near is not None else None
    ds = open_dataset(dataset)
    for k in scan:
        if not 0 <= k < len(ds):
            raise FieldlocError(Code.SCAN_INDEX, f"{ds.root}: --scan {k} is out of range (0..{len(ds) - 1})")
    field, _ = load_field(map_file, cfg.field)
    relocalize_scans(ds, scan, field, load_map(map_file), cfg, prior, typer.echo)
