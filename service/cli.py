"""The `fieldloc` command line: every command, each a thin layer over service's parts (transport, datasets, bench,
evaluation) and the demo; errors become one line and exit status 2."""

import json
import logging
import sys
from importlib.metadata import version
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from tqdm import tqdm

from fieldloc.landmarks.observations import load_observations
from fieldloc.matching.atomic import atomic_write_text
from fieldloc.matching.cloud import write_pcd
from fieldloc.matching.config import config_to_yaml, load_config
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.fieldcache import load_field
from fieldloc.matching.se3 import pose_error
from fieldloc.service.datasets.kitti import dataset_map, open_dataset, write_kitti_poses
from fieldloc.service.evaluation.selection import initial_pose as selected_initial_pose
from fieldloc.service.evaluation.selection import parse_initial_pose, select_scans

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="fieldloc: 3D lidar localisation against a prior map.\n\nFirst: fieldloc demo (a simulated "
                       "robot localised through the Zenoh service, every pose printed); then `fieldloc COMMAND "
                       "--help` for any command below, each with an example.")
map_app = typer.Typer(no_args_is_help=True, help="Build point-cloud maps.")
field_app = typer.Typer(no_args_is_help=True, help="Build likelihood fields.")
app.add_typer(map_app, name="map")
app.add_typer(field_app, name="field")
calibrate_app = typer.Typer(no_args_is_help=True, help="Fit model parameters from data.")
app.add_typer(calibrate_app, name="calibrate")

ConfigOption = typer.Option(None, "--config", help="YAML file overriding configs/default.yaml.")
TopicOption = typer.Option(None, "--topic", help="A bag's PointCloud2 topic (default: its only one).")
GroundtruthOption = typer.Option(None, "--groundtruth", help="A bag's ground truth: TUM or KITTI poses file.")
SaveOption = typer.Option(None, "--save", help="Write the view to this Rerun recording (.rrd) instead of serving it.")
WebPortOption = typer.Option(9090, "--web-port", help="Port of the web viewer on 127.0.0.1.")
GrpcPortOption = typer.Option(9876, "--grpc-port", help="Port of the recording's gRPC server on 127.0.0.1.")


def _version(value: bool) -> None:
    if value:
        typer.echo(f"fieldloc {version('fieldloc')}")
        raise typer.Exit()


@app.callback()
def _root(_: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version.")):
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")


def _write_bench_json(path: Path | None, result: dict) -> None:
    """A bench's results as JSON (when --json is given), headed by the command that made them and the machine."""
    if path:
        from fieldloc.service.bench.report import provenance

        atomic_write_text(path, json.dumps(provenance() | result, indent=2) + "\n")


def _open_view(view: bool, save: Path | None, name: str, web_port: int, grpc_port: int):
    """A Recording (the `view` extra) when --view or --save asks for one, else None."""
    if not view and save is None:
        return None
    from fieldloc.service.view.recording import open_recording

    return open_recording(name, save, web_port, grpc_port, typer.echo)


def _hold_view(recording) -> None:
    """Keep a served view up until Ctrl-C (or SIGTERM); a saved one is closed at once."""
    if recording is None:
        return
    if recording.url is not None:
        import signal
        import threading

        stop = threading.Event()
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, lambda *_: stop.set())
        typer.echo(f"view: serving {recording.url} until Ctrl-C")
        while not stop.wait(0.2):
            pass
    recording.close()


def _selection(dataset: Path, every: int, offset: int, initial_pose: str | None, topic: str | None = None,
               groundtruth: Path | None = None):
    """(dataset, the selected scan indices, the initial pose): --initial-pose, else the first selected scan's
    ground truth."""
    ds = open_dataset(dataset, topic, groundtruth)
    selected = select_scans(ds, every, offset)
    return ds, selected, selected_initial_pose(ds, selected, initial_pose)


@map_app.command("build")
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
    from fieldloc.service.evaluation.metrics import ate_rmse
    from fieldloc.service.evaluation.pipeline import (Landmarks, Progress, View, dataset_scans, offline_tracker, run,
                                                      trajectory)

    cfg = load_config(config)
    ds, selected, T0 = _selection(dataset, every, offset, initial_pose, topic, groundtruth)
    messages = load_observations(landmarks) if landmarks is not None else []
    recording = _open_view(view, save, "localize", web_port, grpc_port)
    field, _ = load_field(map_file, cfg.field)
    points_map = load_map(map_file)
    tracker = offline_tracker(field, points_map, cfg)
    if messages and not tracker.fuses_landmarks:
        raise FieldlocError("LANDMARKS_UNUSED", f"{landmarks}: sightings need fusion.enabled in the config")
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


@app.command()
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
    from fieldloc.matching.ground import GroundMap
    from fieldloc.matching.maps import load_map
    from fieldloc.matching.matcher import ScanMatcher
    from fieldloc.matching.se3 import xyzrpy
    from fieldloc.matching.search import bound_grids, global_search
    from fieldloc.service.evaluation.metrics import GLOBAL_SUCCESS_DEG, GLOBAL_SUCCESS_M, within

    cfg = load_config(config)
    if (near is None) != (radius is None) or (radius is not None and not radius > 0):
        raise FieldlocError("NEAR_INVALID", "--near and --radius go together, the radius > 0 m")
    prior = (parse_initial_pose(near, "--near"), radius) if near is not None else None
    ds = open_dataset(dataset)
    for k in scan:
        if not 0 <= k < len(ds):
            raise FieldlocError("SCAN_INDEX", f"{ds.root}: --scan {k} is out of range (0..{len(ds) - 1})")
    field, _ = load_field(map_file, cfg.field)
    ground = GroundMap.from_points(load_map(map_file), cfg.ground)
    bounds, matcher = bound_grids(field, ground, cfg), ScanMatcher(field, cfg.matcher, cfg.model)
    seconds, successes = [], []
    for k in scan:
        result = global_search(field, ground, ds.scan(k), matcher, cfg, prior, bounds, name=ds.name(k))
        truth = ds.poses[k] if ds.poses is not None else None
        typer.echo(f"scan {k}\nrank         x         y        z    roll   pitch     yaw   score  coarse"
                   + ("   err_m  err_deg" if truth is not None else ""))
        for rank, c in enumerate(result.candidates, 1):
            x, y, z, roll, pitch, yaw = xyzrpy(c.T_map_lidar)
            line = (f"{rank:4d} {x:9.2f} {y:9.2f} {z:8.2f} {np.degrees(roll):7.2f} {np.degrees(pitch):7.2f} "
                    f"{np.degrees(yaw):7.2f} {c.score:7.3f} {c.coarse_score:7.3f}")
            if truth is not None:
                meters, degrees = pose_error(truth, c.T_map_lidar)
                line += f" {meters:7.2f} {degrees:8.2f}"
            typer.echo(line)
        typer.echo(f"{'accepted' if result.accepted else 'not accepted'}: {result.reason} ({result.seconds:.2f} s, "
                   f"{result.nodes} nodes)")
        seconds.append(result.seconds)
        if truth is not None and result.candidates:
            successes.append(result.accepted and within(truth, result.candidates[0].T_map_lidar, GLOBAL_SUCCESS_M,
                                                        GLOBAL_SUCCESS_DEG))
    if len(scan) > 1:
        typer.echo(f"{len(scan)} scans: median {np.median(seconds):.2f} s, p95 {np.percentile(seconds, 95):.2f} s"
                   + (f"; accepted within 0.5 m and 2 deg: {sum(successes)} of {len(scan)}" if ds.poses is not None
                      else ""))


@app.command()
def bench(dataset: Path, hard: bool = typer.Option(False, "--hard", help="4x the x, y and yaw perturbation."),
          limit: Optional[int] = typer.Option(None, help="Only the first N query scans."),
          seed: int = typer.Option(0, help="Seed of the perturbation draws."),
          peers: Optional[str] = typer.Option(None, help="Comma-separated peers (default: all installed)."),
          no_peer_p2: bool = typer.Option(False, "--no-peer-p2", help="Run P2 for fieldloc only."),
          json_out: Optional[Path] = typer.Option(None, "--json", help="Write the results as JSON."),
          threads: int = typer.Option(2, "--threads", min=1, help="Registration threads of every method."),
          variant: list[str] = typer.Option([], "--variant", metavar="NAME=CONFIG", help="Also run fieldloc with "
                                            "this config (over the defaults), reported under `variants`; repeatable."),
          config: Optional[Path] = ConfigOption):
    """The standard protocol (P1, P2; --hard) with fieldloc beside the peers.

    Example: fieldloc bench ../shared/data/kitti00-keyframes --json bench.json
    """
    from fieldloc.service.bench.matching import format_table, run_bench

    names = [p for p in peers.split(",") if p] if peers is not None else None
    variants = {}
    for v in variant:
        name, sep, path = v.partition("=")
        if not sep or not name or not path:
            raise FieldlocError("VARIANT_INVALID", f"--variant {v!r}: expected NAME=CONFIG.yaml")
        variants[name] = load_config(path)
    result = run_bench(dataset, load_config(config), hard, limit, seed, names, not no_peer_p2, threads=threads,
                       variants=variants)
    typer.echo(format_table(result))
    _write_bench_json(json_out, result)


@app.command("bench-landmarks")
def bench_landmarks(log_dir: Path = typer.Argument(..., metavar="DIR", help="An MRCLAM log (folder, zips inside)."),
                    robot: int = typer.Option(1, help="Robot scored; parameters are fitted on the others."),
                    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the results as JSON."),
                    plot: Optional[Path] = typer.Option(None, "--plot", help="Draw the trajectories to this PNG."),
                    config: Optional[Path] = ConfigOption):
    """Dead reckoning vs the fused estimate on an MRCLAM log, by the data README's protocol.

    Example: fieldloc bench-landmarks ../shared/data/mrclam-ds1 --json landmarks.json --plot landmarks.png
    """
    from fieldloc.service.bench.landmarks import format_landmarks_table, run_bench_landmarks

    result = run_bench_landmarks(log_dir, robot, load_config(config), plot, typer.echo)
    typer.echo(format_landmarks_table(result))
    _write_bench_json(json_out, result)


@calibrate_app.command("motion")
def calibrate_motion(log_dir: Path = typer.Argument(..., metavar="DIR", help="An MRCLAM log (folder, zips inside)."),
                     output: Path = typer.Option(..., "-o", "--output", help="Config file to write (YAML)."),
                     exclude: Optional[int] = typer.Option(None, help="Leave this robot out of the fit."),
                     config: Optional[Path] = ConfigOption):
    """Fit the motion models (command scales, odometry alpha1-4 and floor, velocity alpha1-6) and the sighting
    noise by maximum likelihood from velocity commands, sightings and ground truth; write them into a config.

    Example: fieldloc calibrate motion ../shared/data/mrclam-ds1 --exclude 1 -o configs/mrclam-loo1.yaml
    """
    from fieldloc.service.evaluation.calibrate import calibrate_mrclam

    fitted = calibrate_mrclam(log_dir, exclude, load_config(config))
    atomic_write_text(output, config_to_yaml(fitted))
    m = fitted.motion
    typer.echo(f"{output}: velocity_scale {np.round(m.velocity_scale, 4).tolist()}, odometry_alpha "
               f"{np.round(m.odometry_alpha, 4).tolist()}, velocity_alpha {np.round(m.velocity_alpha, 5).tolist()}")


@calibrate_app.command("sensor")
def calibrate_sensor(dataset: Path = typer.Argument(..., help="A KITTI-like folder with poses.txt."),
                     map_file: Path = typer.Option(..., "--map", help="The map (.pcd/.ply/.laz) the scans are scored "
                                                                     "against; its field is cached."),
                     output: Path = typer.Option(..., "-o", "--output", help="Config file to write (YAML, only the "
                                                                            "fitted parameters)."),
                     by_angle: bool = typer.Option(False, "--by-angle", help="Also fit per angle of incidence "
                                                                             "(0-15-30-45-60-75-90 deg bins)."),
                     plot: Optional[Path] = typer.Option(None, "--plot", help="Folder for PNGs: residual histogram "
                                                                             "against the fitted density, per bin."),
                     learn: str = typer.Option("1-99", help="Learn on the odd scans of this range."),
                     evaluate: str = typer.Option("101-199", help="Score on the odd scans of this range."),
                     beams: int = typer.Option(2000, min=1, help="Beams drawn from each scan."),
                     min_samples: int = typer.Option(1000, min=1, help="An angle bin with fewer samples is merged "
                                                                       "with its neighbour."),
                     json_out: Optional[Path] = typer.Option(None, "--json", help="Write the fits and figures."),
                     config: Optional[Path] = ConfigOption):
    """Fit the beam model's six intrinsic parameters (EM, Probabilistic Robotics Table 6.2) and the endpoint model's
    z_hit, z_rand and finest sigma_hit from scans with known poses; score them on other scans; write a config.

    Example: fieldloc calibrate sensor ../shared/data/kitti00-keyframes --map map.pcd --by-angle -o sensor.yaml
    """
    import yaml

    from fieldloc.service.bench.plots import plot_sensor_fit
    from fieldloc.service.evaluation.calibrate import calibrate_sensor as fit_sensor

    cfg = load_config(config)
    if not map_file.is_file():
        raise FieldlocError("MAP_UNREADABLE", f"{map_file}: no such map file")
    overrides, report, (plots, train) = fit_sensor(dataset, map_file, cfg, by_angle, learn, evaluate, beams,
                                                   min_samples, say=lambda m: typer.echo(m, err=True))
    for name in ("beam", "endpoint"):
        ll = report[name]["log_likelihood"]
        fit = {k: round(v, 4) for k, v in report[name]["learned"].items() if k not in ("iterations", "log_likelihood")}
        typer.echo(f"{name} model: learned {fit}; mean log-likelihood per beam on {evaluate}: "
                   + ", ".join(f"{k} {v:.4f}" for k, v in ll.items()))
    if plot is not None:
        plot.mkdir(parents=True, exist_ok=True)
        g = report["grid"]
        for kind, label, mask, f in plots:
            name = f"{kind}_{label.replace(' deg', 'deg').replace(' ', '_')}.png"
            plot_sensor_fit(plot / name, kind, label, train.r[mask], train.z_star[mask], train.d[mask], f,
                            g["max_range_m"], g["truncation_m"], g["z_max_m"])
        typer.echo(f"{plot}: {len(plots)} plots")
    if json_out is not None:
        atomic_write_text(json_out, json.dumps(report, indent=1))
    atomic_write_text(output, "# fitted by: fieldloc " + " ".join(sys.argv[1:]) + "\n"
                      + yaml.safe_dump(overrides, sort_keys=False))
    typer.echo(f"{output}: beam, model and the finest field level's sigma_hit")


@app.command()
def demo(dataset: Optional[Path] = typer.Option(None, help="A KITTI-like folder instead of the synthetic street."),
         scans: int = typer.Option(40, help="Synthetic scans to simulate."),
         robots: int = typer.Option(1, min=1, help="Simulated robots, each its own Zenoh session."),
         rate: float = typer.Option(10.0, min=0.1, help="Scans per second per robot."),
         view: bool = typer.Option(False, "--view", help="Show it in Rerun's web viewer (the view extra) as "
                                                         "`fieldloc view` shows a service."),
         save: Optional[Path] = SaveOption, web_port: int = WebPortOption, grpc_port: int = GrpcPortOption,
         config: Optional[Path] = ConfigOption):
    """Start the service on an embedded Zenoh peer, let simulated robots publish scans to it and print every pose
    they get back (error, latency, state): synthetic street, or --dataset DIR. --view shows it in Rerun's web
    viewer (until Ctrl-C); --save OUT.rrd records the view instead.

    Example: fieldloc demo    |    fieldloc demo --dataset ../shared/data/kitti00-keyframes --robots 2    |    fieldloc demo --scans 20 --view
    """
    from fieldloc.service.demo import run_demo

    recording = _open_view(view, save, "demo", web_port, grpc_port)
    run_demo(load_config(config), dataset, scans, typer.echo, robots, rate, recording)
    _hold_view(recording)


@app.command()
def simulate(directory: Path = typer.Argument(..., metavar="DIR", help="Folder to create (new, or empty)."),
             scans: int = typer.Option(100, "--scans", help="Scans to simulate (at least 2)."),
             spacing: float = typer.Option(2.0, "--spacing", help="Metres of street between scans."),
             speed: float = typer.Option(10.0, "--speed", help="Driving speed in m/s (times.txt = i * spacing / speed)."),
             noise: float = typer.Option(0.02, "--noise", help="Gaussian range noise sigma in m (0: exact ranges)."),
             seed: int = typer.Option(0, "--seed", help="Seed of the street layout, the world and the noise."),
             yaw: float = typer.Option(0.0, "--yaw", help="Rotate the world and the path about z by DEG degrees.")):
    """Drive a simulated 64-beam lidar through a synthetic street (bends, a slope, kerbs, facades at angles,
    poles, parked cars, trees) and write a KITTI-like folder: scans/*.laz, exact poses.txt (T_world_lidar) and
    times.txt; every dataset command reads it.

    Example: fieldloc simulate sim100 --scans 100 --spacing 2 --yaw 30 && fieldloc bench sim100
    """
    from fieldloc.service.datasets.simulate import simulate as run_simulate

    result = run_simulate(directory, scans, spacing, speed, noise, seed, yaw,
                          progress=lambda it: tqdm(it, desc="simulating", unit="scan"))
    typer.echo(f"{result['dir']}: {result['scans']} scans ({result['points_min']}-{result['points_max']} points, "
               f"mean {result['points_mean']:.0f}) along {result['path_m']:.1f} m of street "
               f"({result['climb_m']:.2f} m of climb), {result['duration_s']:g} s at {speed:g} m/s")


ListenOption = typer.Option([], "--listen", help="Zenoh endpoint to listen on (repeatable), e.g. tcp/0.0.0.0:7447.")
ConnectOption = typer.Option([], "--connect", help="Zenoh endpoint to connect to (repeatable).")
ZenohConfigOption = typer.Option(None, "--zenoh-config", help="Zenoh JSON5 config (see configs/zenoh/).")


@app.command()
def serve(map_file: Path = typer.Option(..., "--map", help="Prior map (.pcd/.ply/.laz); its field is cached."),
          mode: Optional[str] = typer.Option(None, help="Zenoh mode: peer (default), router (a site's router) or client."),
          listen: list[str] = ListenOption, connect: list[str] = ConnectOption,
          zenoh_config_file: Optional[Path] = ZenohConfigOption,
          cluster: Optional[str] = typer.Option(None, "--cluster", metavar="NAME", help="Be one instance of cluster "
                                                "NAME behind the site's routers (--connect; default mode client): "
                                                "the live instances split the robots, and take over a dead one's."),
          config: Optional[Path] = ConfigOption):
    """Serve localisation to any number of robots over Zenoh until SIGINT/SIGTERM (default: a peer on
    tcp/127.0.0.1:7447, multicast scouting off). With --cluster NAME, many instances serve one site's robots
    together (docs/service.md).

    Example: fieldloc serve --map map.pcd --mode router --listen tcp/0.0.0.0:7447
    Example: fieldloc serve --map map.pcd --cluster site --connect tcp/router:7447
    """
    from fieldloc.service.transport.server import serve as run_serve
    from fieldloc.service.transport.session import zenoh_config

    if cluster is not None and mode is None and zenoh_config_file is None:
        mode = "client"  # through the site's routers; an instance does not listen itself
    zconfig = zenoh_config(mode, listen, connect, zenoh_config_file)
    run_serve(map_file, load_config(config), zconfig, typer.echo, cluster)


@app.command()
def router(listen: list[str] = ListenOption, connect: list[str] = ConnectOption,
           zenoh_config_file: Optional[Path] = ZenohConfigOption):
    """A plain Zenoh router (no map, no service) until SIGINT/SIGTERM, e.g. the site router of docker/compose.yaml
    (default: configs/zenoh/router.json5, tcp/0.0.0.0:7447, multicast scouting off).

    Example: fieldloc router --listen tcp/0.0.0.0:7447
    """
    import signal
    import threading

    from fieldloc.service.transport.session import endpoints, open_session, zenoh_config

    zconfig = zenoh_config("router", listen, connect, zenoh_config_file)
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    with open_session(zconfig):
        typer.echo(f"fieldloc router listening on {', '.join(endpoints(zconfig, 'listen')) or 'nothing'}"
                   + (f"; connecting to {', '.join(endpoints(zconfig, 'connect'))}" if endpoints(zconfig, "connect")
                      else ""))
        while not stop.wait(0.2):
            pass
    typer.echo("stopped")


@app.command()
def certs(directory: Path = typer.Argument(..., metavar="DIR", help="Folder to create (new, or empty)."),
          robots: str = typer.Option(..., "--robots", help="Robot ids, comma-separated: r1,r2."),
          host: list[str] = typer.Option(["localhost", "127.0.0.1"], "--host",
                                         help="A name or address clients dial the service by (repeatable)."),
          days: int = typer.Option(365, "--days", min=1, help="Days the certificates are valid.")):
    """Make a development CA and a certificate for the service, each robot and a viewer (common names `service`,
    the robot ids, `viewer`): DIR/ca.pem, DIR/ca.key (keep it off the robots) and DIR/<name>/{ca.pem, cert.pem,
    key.pem}, each folder to copy to its machine as certs/ (configs/zenoh/*-tls.json5, *-mtls.json5 read it there).
    Needs the `cryptography` package (the security extra).

    Example: fieldloc certs site-certs --robots r1,r2
    """
    from fieldloc.service.transport.certs import make_certs, robot_ids

    names = make_certs(directory, robot_ids(robots), host, days)
    typer.echo(f"{directory}: CA ca.pem, ca.key; certificates for {', '.join(names)} (valid {days} days)")


@app.command()
def acl(robots: str = typer.Option(..., "--robots", help="Robot ids, comma-separated: r1,r2."),
        output: Optional[Path] = typer.Option(None, "-o", "--output", help="File to write (default: print it)."),
        zenoh_config_file: Optional[Path] = typer.Option(None, "--zenoh-config", help="The router config to add it "
                                                         "to (default: configs/zenoh/router-mtls.json5)."),
        config: Optional[Path] = ConfigOption):
    """Write a router's Zenoh config with the access control (default deny) for these robots: robot r may put only
    its scan, landmarks and initialpose, receive only its pose and status, query map/info, its state and
    relocalize; `service` may do anything under the prefix; `viewer` may receive every robot's pose, status,
    debug/scan and landmarks and query map/*. Subjects are certificate common names or usernames.

    Example: fieldloc acl --robots r1,r2 -o acl.json5 && fieldloc router --zenoh-config acl.json5
    """
    from fieldloc.service.transport.acl import acl_config
    from fieldloc.service.transport.certs import robot_ids

    text = acl_config(robot_ids(robots), zenoh_config_file, load_config(config).service.prefix)
    if output:
        atomic_write_text(output, text)
        typer.echo(f"{output}: access control for {robots} and service, viewer")
    else:
        typer.echo(text, nl=False)


@app.command()
def replay(dataset: Path, connect: list[str] = typer.Option(["tcp/127.0.0.1:7447"], "--connect",
                                                           help="The service's (or site router's) endpoint."),
           robot: str = typer.Option("robot0", help="Robot id to publish as."),
           rate: float = typer.Option(10.0, min=0.1, help="Scans per second."),
           every: int = typer.Option(1, min=1, help="Replay every N-th scan."), offset: int = typer.Option(0, min=0),
           initial_pose: Optional[str] = typer.Option(None, help='"x y z roll pitch yaw" (m, deg); default: the '
                                                                 "first replayed scan's ground truth."),
           zenoh_config_file: Optional[Path] = ZenohConfigOption,
           json_out: Optional[Path] = typer.Option(None, "--json", help="Write the summary as JSON."),
           wait: float = typer.Option(10.0, "--wait", min=0.1, help="Seconds to wait for the service to answer."),
           topic: Optional[str] = TopicOption, groundtruth: Optional[Path] = GroundtruthOption,
           config: Optional[Path] = ConfigOption):
    """Publish a dataset's scans to a running service as a robot would; report the poses against the ground truth.

    Example: fieldloc replay ../shared/data/kitti00-keyframes --connect tcp/127.0.0.1:7447 --robot r1 --offset 1 --every 2
    """
    from fieldloc.service.transport.client import Client
    from fieldloc.service.transport.replay import Recorder, summarize
    from fieldloc.service.transport.replay import replay as run_replay

    cfg = load_config(config)
    ds, selected, T0 = _selection(dataset, every, offset, initial_pose, topic, groundtruth)
    with Client(connect, robot=robot, prefix=cfg.service.prefix, zenoh_config_file=zenoh_config_file) as client:
        client.wait_for_service(wait)
        recorder = Recorder(client)
        before = recorder.start(client, robot, T0)
        scans = ((i, ds.scan(i), ds.stamp(i), None if ds.poses is None else ds.poses[i]) for i in selected)
        run_replay(client, robot, tqdm(scans, total=len(selected), desc=f"replaying as {robot}"), rate, recorder)
        recorder.settle({robot: before})
        result = summarize(list(recorder.answers.values()), before, recorder.statuses[robot], ds.unscored)
    fmt = lambda v, f: "-" if v is None else format(v, f)  # noqa: E731
    typer.echo(f"{robot}: {result['scans_sent']} sent, {result['poses']} poses, {result['rejected']} rejected "
               f"{result['errors'] or ''}, {result['dropped']} dropped, {result['unanswered']} unanswered; latency "
               f"p50 {fmt(result['latency_p50_ms'], '.1f')} ms, p99 {fmt(result['latency_p99_ms'], '.1f')} ms"
               + (f"; ATE RMSE {result['ate_rmse_m']:.3f} m, max {result['max_err_m']:.3f} m over "
                  f"{result['scored']} scored scans" if "ate_rmse_m" in result else ""))
    if json_out:
        atomic_write_text(json_out, json.dumps(result, indent=2) + "\n")


@app.command("view")
def view_(connect: list[str] = typer.Option(["tcp/127.0.0.1:7447"], "--connect", help="The service's (or site "
                                                                                     "router's) endpoint."),
          web: bool = typer.Option(False, "--web", help="Serve Rerun's web viewer on 127.0.0.1 (the default "
                                                        "without --save) and print its URL."),
          save: Optional[Path] = SaveOption, web_port: int = WebPortOption, grpc_port: int = GrpcPortOption,
          wait: float = typer.Option(5.0, "--wait", min=0.1, help="Seconds to wait for the service to answer."),
          seconds: Optional[float] = typer.Option(None, "--seconds", min=0.1, help="Stop after this long (default: "
                                                                                   "at Ctrl-C)."),
          zenoh_config_file: Optional[Path] = ZenohConfigOption, config: Optional[Path] = ConfigOption):
    """Show a running service in Rerun (the view extra): the map coloured by height, every robot's pose trail,
    current pose and covariance ellipsoid coloured by its state, its latest aligned scan, its status counters as
    time series, landmarks and sightings. The map and scans need the service's debug keys (config service.debug).

    Example: fieldloc view --connect tcp/127.0.0.1:7447 --web
    """
    import signal
    import threading

    from fieldloc.service.view.live import ServiceView
    from fieldloc.service.view.recording import Recording, check_port

    if web and save is not None:
        raise FieldlocError("VIEW_OPTIONS", "--web serves the view, --save records it: give one of them")
    cfg = load_config(config)
    recording = Recording("view")
    if save is None:  # the ports first: a clash is said before waiting for the service
        check_port(web_port, "--web-port")
        check_port(grpc_port, "--grpc-port")
    live = ServiceView(connect, recording, cfg.service.prefix, wait, zenoh_config_file)  # logs are buffered ...
    if save is not None:  # ... until the recording has somewhere to go
        recording.save(save)
    else:
        recording.serve(web_port, grpc_port)
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    typer.echo(f"view of {', '.join(connect)}: " + (f"recording to {save}" if save else f"open {recording.url}")
               + ("" if seconds else "; Ctrl-C stops"))
    try:
        live.run(stop, seconds)
    finally:
        live.close()
        recording.close()
    c = live.counts
    typer.echo(f"view: {c['poses']} poses, {c['scans']} scans, {c['statuses']} statuses, {c['sightings']} sightings")


@app.command("bench-global")
def bench_global(dataset: Path = typer.Argument(..., metavar="DATASET", help="A KITTI-like folder with poses.txt."),
                 json_out: Optional[Path] = typer.Option(None, "--json", help="Write the results as JSON."),
                 limit: Optional[int] = typer.Option(None, min=1, help="Only the first N starts of (a)."),
                 config: Optional[Path] = ConfigOption):
    """Global localisation and kidnap recovery, the map from the even scans: (a) every 5th odd scan with no prior,
    branch and bound on that scan and MCL from there on; (b) tracking the odd scans with three kidnaps of about
    100 m: scans to recover and wrong poses published as TRACKING.

    Example: fieldloc bench-global ../shared/data/kitti00-keyframes --json bench-global.json
    """
    from fieldloc.service.bench.relocalization import format_table, run_bench_global

    result = run_bench_global(dataset, load_config(config), limit=limit)
    typer.echo(format_table(result))
    _write_bench_json(json_out, result)


@app.command("bench-reliability")
def bench_reliability(json_out: Optional[Path] = typer.Option(None, "--json", help="Write the results as JSON."),
                      soak_minutes: float = typer.Option(10.0, min=0.1, help="Length of the soak run."),
                      fuzz_inputs: int = typer.Option(100_000, min=10, help="Fuzzed inputs fed to the decoders."),
                      live_inputs: int = typer.Option(2_000, min=10, help="... and, one at a time, to a live service."),
                      part: Optional[list[str]] = typer.Option(None, "--part", help="Run only these parts (repeat): "
                                                               "auth, fuzz, restart, starvation, router_restart, soak."),
                      dataset: Optional[Path] = typer.Option(None, help="The starvation run's data. Default: "
                                                             "$FIELDLOC_DATA/kitti00-keyframes."),
                      config: Optional[Path] = ConfigOption):
    """The service's security and reliability against real `fieldloc serve` processes on 127.0.0.1: auth (every
    access rule both ways), fuzz (decoders and a live service), restart (SIGKILL while 2 robots stream), starvation
    (one core kept busy), router_restart and soak (6 robots at 10 Hz). Needs the test extra (hypothesis).

    Example: fieldloc bench-reliability --soak-minutes 1 --json bench-reliability.json
    """
    from fieldloc.service.bench.reliability import PARTS, format_table, run_bench_reliability
    from fieldloc.service.bench.service import default_dataset

    part = part or list(PARTS)
    unknown = sorted(set(part) - set(PARTS))
    if unknown:
        raise FieldlocError("BENCH_INVALID", f"--part {unknown[0]}: expected one of {', '.join(PARTS)}")
    result = run_bench_reliability(dataset or default_dataset(), load_config(config), config, fuzz_inputs,
                                   live_inputs, soak_minutes, part, echo=typer.echo)
    typer.echo(format_table(result))
    _write_bench_json(json_out, result)


@app.command("bench-service")
def bench_service(dataset: Optional[Path] = typer.Option(None, help="Default: $FIELDLOC_DATA/kitti00-keyframes."),
                  robots: int = typer.Option(4, min=1, help="Robots of the multi run."),
                  rate: float = typer.Option(10.0, min=0.1, help="Scans per second per robot."),
                  seconds: Optional[float] = typer.Option(None, min=1.0, help="Length of the multi run (default: "
                                                          "every scan once, 20 s for the keyframes; longer runs "
                                                          "drive back)."),
                  json_out: Optional[Path] = typer.Option(None, "--json", help="Write the results as JSON."),
                  viewer: Optional[Path] = typer.Option(None, "--viewer", metavar="OUT.rrd", help="Attach `fieldloc "
                                                        "view --save OUT.rrd` throughout (the service's debug keys "
                                                        "on): the view's cost to the service."),
                  stream: str = typer.Option("keyframes", "--stream", metavar="keyframes|simulated",
                                             help="The multi run's stream: the key frames (two to four sweeps of "
                                                  "motion a scan) or a simulated 10 Hz stream (fieldloc simulate "
                                                  "--spacing 1 --speed 10, made once into FIELDLOC_CACHE)."),
                  capacity: bool = typer.Option(False, "--capacity", help="Also find the most robots each stream "
                                                "holds at --rate (<= 5% dropped, p99 <= 150 ms), from 1 up."),
                  failover: bool = typer.Option(False, "--failover", help="Then a router and --instances `serve "
                                                "--cluster` instances, 6 robots streaming the simulated 10 Hz "
                                                "stream: a 4th instance joins and leaves, one instance is SIGKILLed "
                                                "(JSON `failover`)."),
                  instances: int = typer.Option(3, "--instances", min=2, help="Instances of the failover run."),
                  failover_seconds: float = typer.Option(10.0, "--failover-seconds", min=3.0, help="Seconds the "
                                                         "failover run's robots stream on after the kill."),
                  failover_rate: float = typer.Option(10.0, "--failover-rate", min=0.1, help="Scans per second per "
                                                      "robot of the failover run."),
                  config: Optional[Path] = ConfigOption):
    """The service benchmark: `fieldloc serve` in its own process; one robot replaying the odd scans at 10 Hz
    (answers, overhead, accuracy), then 4 robots at 10 Hz over all scans (drops, latency). --viewer OUT.rrd runs
    it with a viewer attached. --failover adds the cluster's failover run.

    Example: fieldloc bench-service --json bench-service.json
    Example: fieldloc bench-service --stream simulated --robots 8 --capacity --json bench-service.json
    """
    from fieldloc.service.bench.service import default_dataset, format_table, run_bench_service

    result = run_bench_service(dataset or default_dataset(), load_config(config), config, robots, rate, seconds,
                               echo=typer.echo, viewer=viewer, stream=stream, capacity=capacity, failover=failover,
                               instances=instances, failover_seconds=failover_seconds, failover_rate=failover_rate)
    typer.echo(format_table(result))
    _write_bench_json(json_out, result)


@app.command()
def report(files: list[Path] = typer.Argument(..., metavar="JSON...", help="bench, bench-landmarks and bench-service "
                                                                          "JSON files (--json)."),
           output: Path = typer.Option(..., "-o", "--output", help="Markdown file to write (docs/benchmarks.md)."),
           readme: Optional[Path] = typer.Option(None, "--readme", help="Also rewrite this README's results block.")):
    """Write the benchmark document from bench JSON files: one section per dataset (the commands, the machine, every
    method's figures), the landmark and service benchmarks; with --readme, the README's results table too.

    Example: fieldloc report docs/results/*.json -o docs/benchmarks.md --readme README.md
    """
    from fieldloc.service.bench.report import build, replace_readme_block

    if readme and not readme.is_file():
        raise FieldlocError("REPORT_INVALID", f"--readme {readme}: no such file")
    document, block = build(files)
    readme_text = replace_readme_block(readme.read_text(), block, str(readme)) if readme else None
    atomic_write_text(output, document)
    if readme:
        atomic_write_text(readme, readme_text)
    typer.echo(f"{output}: {len(files)} bench files" + (f"; {readme}: results table" if readme else ""))


@app.command("eval")
def eval_(spec: Path = typer.Argument(..., metavar="SPEC.yaml", help="The runs to execute (see the README)."),
          out: Optional[Path] = typer.Option(None, "--out", help="Results folder (default: eval-results/<spec name>)."),
          workers: int = typer.Option(1, "--workers", min=1, help="Processes of the local pool."),
          scheduler: Optional[str] = typer.Option(None, "--scheduler", metavar="tcp://HOST:8786",
                                                  help="Run on this Dask scheduler's workers instead."),
          record: bool = typer.Option(False, "--record", help="Write each run's Rerun recording, OUT/<run>/run.rrd "
                                                              "(the view extra).")):
    """Execute the runs of SPEC.yaml in a process pool (or on a Dask cluster), score each with evo (APE, RPE per
    100 m) as bench scores P2, write OUT/<run>/ and OUT/report.json, OUT/report.md; finished runs are skipped on a
    re-run. --record adds OUT/<run>/run.rrd beside the plots (open it with `rerun run.rrd`).

    Example: fieldloc eval configs/eval/kitti00-shared.yaml --out eval-results/kitti00 --workers 2
    """
    from fieldloc.service.evaluation.evaluate import run_eval
    from fieldloc.service.evaluation.spec import load_spec

    if record:
        from fieldloc.service.view.recording import rerun_sdk

        rerun_sdk()  # VIEW_NOT_INSTALLED now, not in every run
    runs = load_spec(spec)
    out = out or Path("eval-results") / spec.stem
    report = run_eval(runs, out, workers, scheduler, record=record)
    fmt = lambda v, f: "-" if v is None else format(v, f)  # noqa: E731
    for r in report["runs"]:
        typer.echo(f"{r['name']}: {r['status']}" + (f" ({r['error']})" if r["error"] else
                   f"; APE {fmt(r['ape_trans_rmse_m'], '.3f')} m, {fmt(r['ape_rot_mean_deg'], '.3f')} deg, RPE "
                   f"{fmt(r['rpe_trans_pct'], '.2f')} %, diverged {r['diverged']}, success "
                   f"{fmt(r['success_rate'], '.1%')}, median {fmt(r['median_ms'], '.1f')} ms, p95 "
                   f"{fmt(r['p95_ms'], '.1f')} ms"))
    typer.echo(f"{out / 'report.json'}, {out / 'report.md'}")


def main() -> None:
    """Console entry point: FieldlocError becomes one line on stderr and exit status 2."""
    try:
        app()
    except FieldlocError as e:
        print(f"fieldloc: error: {e}", file=sys.stderr)
        sys.exit(2)
