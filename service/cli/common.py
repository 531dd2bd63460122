"""What the commands share: their common options, the initial pose and scan selection of a dataset, the view a
command opens, the stop at SIGINT/SIGTERM and a bench's JSON."""

import json
import signal
import threading
from pathlib import Path

import typer

from fieldloc.matching.atomic import atomic_write_text
from fieldloc.service.datasets.kitti import open_dataset
from fieldloc.service.offline.selection import initial_pose as selected_initial_pose
from fieldloc.service.offline.selection import select_scans

ConfigOption = typer.Option(None, "--config", help="YAML file overriding configs/default.yaml.")
TopicOption = typer.Option(None, "--topic", help="A bag's PointCloud2 topic (default: its only one).")
GroundtruthOption = typer.Option(None, "--groundtruth", help="A bag's ground truth: TUM or KITTI poses file.")
SaveOption = typer.Option(None, "--save", help="Write the view to this Rerun recording (.rrd) instead of serving it.")
WebPortOption = typer.Option(9090, "--web-port", help="Port of the web viewer on 127.0.0.1.")
GrpcPortOption = typer.Option(9876, "--grpc-port", help="Port of the recording's gRPC server on 127.0.0.1.")
ListenOption = typer.Option([], "--listen", help="Zenoh endpoint to listen on (repeatable), e.g. tcp/0.0.0.0:7447.")
ConnectOption = typer.Option([], "--connect", help="Zenoh endpoint to connect to (repeatable).")
ZenohConfigOption = typer.Option(None, "--zenoh-config", help="Zenoh JSON5 config (see configs/zenoh/).")


def write_bench_json(path: Path | None, result: dict) -> None:
    """A bench's results as JSON (when --json is given), headed by the command that made them and the machine."""
    if path:
        from fieldloc.service.bench.report import provenance

        atomic_write_text(path, json.dumps(provenance() | result, indent=2) + "\n")


def stop_event() -> threading.Event:
    """An event set at SIGINT (Ctrl-C) or SIGTERM: a long-running command's signal to finish cleanly."""
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    return stop


def open_view(view: bool, save: Path | None, name: str, web_port: int, grpc_port: int):
    """A Recording (the `view` extra) when --view or --save asks for one, else None."""
    if not view and save is None:
        return None
    from fieldloc.service.view.recording import open_recording

    return open_recording(name, save, web_port, grpc_port, typer.echo)


def hold_view(recording) -> None:
    """Keep a served view up until Ctrl-C (or SIGTERM); a saved one is closed at once."""
    if recording is None:
        return
    if recording.url is not None:
        stop = stop_event()
        typer.echo(f"view: serving {recording.url} until Ctrl-C")
        while not stop.wait(0.2):
            pass
    recording.close()


def selection(dataset: Path, every: int, offset: int, initial_pose: str | None, topic: str | None = None,
              groundtruth: Path | None = None):
    """(dataset, the selected scan indices, the initial pose): --initial-pose, else the first selected scan's
    ground truth."""
    ds = open_dataset(dataset, topic, groundtruth)
    selected = select_scans(ds, every, offset)
    return ds, selected, selected_initial_pose(ds, selected, initial_pose)
