"""The robot side's commands: `fieldloc replay` (a dataset published as a robot would), `fieldloc view` (a running
service in Rerun), `fieldloc demo` (the service with simulated robots) and `fieldloc simulate` (a simulated lidar
drive written as a dataset)."""

import json
from pathlib import Path
from typing import Optional

import typer
from tqdm import tqdm

from fieldloc.matching.atomic import atomic_write_text
from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.service.cli.common import (
    ConfigOption,
    GroundtruthOption,
    GrpcPortOption,
    SaveOption,
    TopicOption,
    WebPortOption,
    ZenohConfigOption,
    hold_view,
    open_view,
    selection,
    stop_event,
)
from fieldloc.service.config import load_config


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
    from fieldloc.service.transport.replay import Recorder, format_summary, summarize
    from fieldloc.service.transport.replay import replay as run_replay

    cfg = load_config(config)
    ds, selected, T0 = selection(dataset, every, offset, initial_pose, topic, groundtruth)
    with Client(connect, robot=robot, prefix=cfg.service.prefix, zenoh_config_file=zenoh_config_file) as client:
        client.wait_for_service(wait)
        recorder = Recorder(client)
        before = recorder.start(client, robot, T0)
        scans = ((i, ds.scan(i), ds.stamp(i), None if ds.poses is None else ds.poses[i]) for i in selected)
        run_replay(client, robot, tqdm(scans, total=len(selected), desc=f"replaying as {robot}"), rate, recorder)
        recorder.settle({robot: before})
        result = summarize(list(recorder.answers.values()), before, recorder.statuses[robot], ds.unscored)
    typer.echo(format_summary(robot, result))
    if json_out:
        atomic_write_text(json_out, json.dumps(result, indent=2) + "\n")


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
    from fieldloc.service.view.live import ServiceView
    from fieldloc.service.view.recording import Recording, check_port

    if web and save is not None:
        raise FieldlocError(Code.VIEW_OPTIONS, "--web serves the view, --save records it: give one of them")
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
    stop = stop_event()
    typer.echo(f"view of {', '.join(connect)}: " + (f"recording to {save}" if save else f"open {recording.url}")
               + ("" if seconds else "; Ctrl-C stops"))
    try:
        live.run(stop, seconds)
    finally:
        live.close()
        recording.close()
    c = live.counts
    typer.echo(f"view: {c['poses']} poses, {c['scans']} scans, {c['statuses']} statuses, {c['sightings']} sightings")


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

    recording = open_view(view, save, "demo", web_port, grpc_port)
    run_demo(load_config(config), dataset, scans, typer.echo, robots, rate, recording)
    hold_view(recording)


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
