"""`fieldloc demo`: the service in-process on an embedded peer, and simulated robots as separate Zenoh sessions that
publish scans at a fixed rate and print the poses they get back: on a synthetic street, or a KITTI-like folder."""

import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

from fieldloc.matching.cloud import read_points
from fieldloc.matching.field import LikelihoodField
from fieldloc.matching.fieldcache import load_field
from fieldloc.matching.maps import merge_scans
from fieldloc.matching.se3 import pose_error
from fieldloc.service.config import Config
from fieldloc.service.datasets.kitti import even_scans_map, open_dataset
from fieldloc.service.server import Server, map_info
from fieldloc.service.transport.client import Client
from fieldloc.service.transport.replay import Answer, Recorder, replay_robots, summarize
from fieldloc.service.transport.session import free_port, open_session, zenoh_config


def _synthetic(config: Config, n_scans: int, echo: Callable):
    from fieldloc.service.datasets.synthetic import simulate_dataset

    t0 = time.perf_counter()
    scans, poses = simulate_dataset(n_scans, seed=0)
    echo(f"simulated {len(scans)} scans of a 64-beam lidar along a synthetic street in {time.perf_counter() - t0:.1f} s")
    map_points = merge_scans(zip(scans[0::2], poses[0::2]), config.map.voxel, config.preprocess.min_range,
                             config.preprocess.max_range)
    t0 = time.perf_counter()
    field = LikelihoodField.build(map_points, config.field)
    echo(f"map of the even scans: {len(map_points)} points; field built in {time.perf_counter() - t0:.1f} s, "
         f"{field.nbytes / 1e6:.1f} MB")
    return field, map_points, [(i, scans[i], 0.1 * i, poses[i]) for i in range(1, len(scans), 2)]


def _dataset(config: Config, root: Path, echo: Callable):
    ds = open_dataset(root)
    map_path = even_scans_map(ds, config)
    field, info = load_field(map_path, config.field)
    echo(f"map {map_path} ({'cached' if info['cached'] else 'built'}); field "
         f"{'loaded' if info['cached'] else 'built'} in {info['seconds']:.1f} s, {field.nbytes / 1e6:.1f} MB")
    queries = [(i, ds.scan(i), ds.stamp(i), ds.poses[i]) for i in range(1, len(ds), 2)]
    return field, read_points(map_path), queries


def _answer_line(a: Answer) -> str:
    """One answer's line of the demo's table: robot, scan, error (m, deg), latency, step time and state."""
    state = a.status["state"]
    if a.error is not None:
        return f"{a.robot:<8} {a.index:>5} {'-':>7} {'-':>8} {'-':>8} {'-':>8} {state} {a.error['code']}"
    e = pose_error(a.T_gt, a.pose.T_map_base)
    return (f"{a.robot:<8} {a.index:>5} {e[0]:>7.3f} {e[1]:>8.2f} {a.latency_ms:>8.1f} "
            f"{a.status['step_ms']:>8.1f} {state}")


def _summary(recorders: list, summaries: dict, echo: Callable) -> dict:
    """The demo's summary over every robot's answers (ATE, counts, latency), printed and returned."""
    answers = [a for r in recorders for a in r.answers.values() if a.pose is not None]
    e = np.array([pose_error(a.T_gt, a.pose.T_map_base) for a in answers]).reshape(-1, 2)
    latency = [a.latency_ms for a in answers]
    sent = sum(s["scans_sent"] for s in summaries.values())
    summary = {"scans": len(e), "sent": sent, "dropped": sum(s["dropped"] for s in summaries.values()),
               "rejected": sum(s["rejected"] for s in summaries.values()),
               "unanswered": sum(s["unanswered"] for s in summaries.values()),
               "ate_rmse_m": float(np.sqrt(np.mean(e[:, 0] ** 2))) if len(e) else None,
               "max_err_m": float(e[:, 0].max()) if len(e) else None,
               "latency_p50_ms": float(np.percentile(latency, 50)) if latency else None,
               "latency_p99_ms": float(np.percentile(latency, 99)) if latency else None}
    if not len(e):
        echo(f"summary: 0 of {sent} scans answered with a pose")
        return summary
    echo(f"summary: {summary['scans']} scans, ATE RMSE {summary['ate_rmse_m']:.3f} m, max {summary['max_err_m']:.3f} m; "
         f"{sent} sent, {summary['dropped']} dropped, {summary['rejected']} rejected, {summary['unanswered']} "
         f"unanswered; latency p50 {summary['latency_p50_ms']:.1f} ms, p99 {summary['latency_p99_ms']:.1f} ms")
    return summary


def run_demo(config: Config, dataset: Path | None, n_scans: int, echo: Callable, robots: int = 1,
             rate: float = 10.0, recording=None) -> dict:
    """Start the service, let `robots` robots replay the odd scans against the map of the even ones (from the
    first one's ground truth) at `rate` Hz, print every answer and a summary. With a view Recording, the service's
    debug keys are on (every scan) and a `fieldloc view` subscriber draws the run into it."""
    if recording is not None:
        config = config.model_copy(update={"service": config.service.model_copy(
            update={"debug": True, "debug_rate": max(config.service.debug_rate, 2 * rate)})})
    field, map_points, queries = _synthetic(config, n_scans, echo) if dataset is None else _dataset(config, dataset, echo)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    names = [f"robot{k}" for k in range(robots)]
    lock = threading.Lock()

    def show(a: Answer) -> None:
        with lock:
            echo(_answer_line(a))

    with open_session(zenoh_config("peer", listen=[endpoint])) as session, \
            Server(session, field, config, map_info(map_points, field), map_points):
        echo(f"service: embedded peer on {endpoint}; {robots} robot(s) at {rate:g} Hz, each its own Zenoh session")
        clients = [Client(endpoint, robot=name, prefix=config.service.prefix) for name in names]
        view = None
        try:
            if recording is not None:
                from fieldloc.service.view.live import ServiceView

                view = ServiceView(endpoint, recording, config.service.prefix)
                stop = threading.Event()
                drawing = threading.Thread(target=view.run, args=(stop,), daemon=True)
                drawing.start()
            recorders = [Recorder(c, show) for c in clients]
            clients[0].wait_for_service()
            echo(f"{'robot':<8} {'scan':>5} {'err m':>7} {'err deg':>8} {'lat ms':>8} {'step ms':>8} state")
            results = replay_robots(clients, names, [queries] * len(names), rate, recorders, queries[0][3])
            summaries = {n: summarize(*result) for n, result in results.items()}
        finally:
            if view is not None:
                time.sleep(0.5)  # the last answers reach the view
                stop.set()
                drawing.join()
                view.close()
            for c in clients:
                c.close()
    return _summary(recorders, summaries, echo)
