"""`fieldloc bench-service`: `fieldloc serve` in its own process, robots as Zenoh clients in this one. `single`: the
odd scans of kitti00-keyframes as one robot at 10 Hz against the map of the even ones; `multi`: 4 robots at 10 Hz,
each replaying all scans in order (SPEC.md; `seconds` longer drives them back again). Latency is send to pose
received, on this machine's monotonic clock."""

import itertools
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
from tqdm import tqdm

from fieldloc.matching.config import Config, config_to_yaml
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.fieldcache import load_field
from fieldloc.service.bench.failover import run_failover
from fieldloc.service.datasets.kitti import even_scans_map, open_dataset
from fieldloc.service.transport.client import Client
from fieldloc.service.transport.replay import Recorder, replay_robots, summarize
from fieldloc.service.transport.session import free_port

SINGLE_KEYS = ("scans_sent", "answered", "unanswered", "rejected", "overhead_median_ms", "latency_p50_ms",
               "latency_p99_ms", "ate_rmse_m", "dropped", "lost_in_transport", "max_err_m", "step_median_ms",
               "overhead_unqueued_median_ms")


def default_dataset() -> Path:
    """$FIELDLOC_DATA/kitti00-keyframes, FIELDLOC_DATA defaulting to ../shared/data."""
    return Path(os.environ.get("FIELDLOC_DATA", "../shared/data")) / "kitti00-keyframes"


class ServiceProcess:
    """`fieldloc serve` as a child process on a free local port; stopped with SIGTERM, its log kept in a file."""

    def __init__(self, map_file: Path, config_file: Path | None, prefix: str):
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.log = tempfile.NamedTemporaryFile("w+", prefix="fieldloc-serve-", suffix=".log", delete=False)
        args = ["serve", "--map", str(map_file), "--listen", self.endpoint]
        if config_file is not None:
            args += ["--config", str(config_file)]
        self.proc = subprocess.Popen([sys.executable, "-c", "from fieldloc.service.cli import main; main()", *args],
                                     stdout=self.log, stderr=subprocess.STDOUT)
        end = time.monotonic() + 120.0
        while True:  # a Zenoh client cannot open before the service listens
            try:
                with Client(self.endpoint, prefix=prefix) as client:
                    client.wait_for_service(timeout=10.0)
                return
            except FieldlocError:
                if self.proc.poll() is not None or time.monotonic() > end:
                    self.stop()
                    raise FieldlocError("SERVICE_UNREACHABLE", f"fieldloc serve did not come up on {self.endpoint}; "
                                                               f"its log: {self.log.name}") from None
                time.sleep(0.5)

    def stop(self) -> int:
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()


def tracker_memory(pid: int) -> tuple[list[float], list[float]]:
    """Resident (Rss) and proportional (Pss: a shared page divided among the processes mapping it) memory, MB, of
    each tracker process of the service with this pid (its spawned children other than multiprocessing's resource
    tracker), from /proc."""
    rss, pss = [], []
    for child in Path(f"/proc/{pid}/task/{pid}/children").read_text().split():
        if b"spawn_main" not in Path(f"/proc/{child}/cmdline").read_bytes():
            continue
        kb = dict(re.findall(r"^(Rss|Pss):\s+(\d+) kB", Path(f"/proc/{child}/smaps_rollup").read_text(), re.M))
        rss.append(int(kb["Rss"]) * 1024 / 1e6)
        pss.append(int(kb["Pss"]) * 1024 / 1e6)
    return rss, pss


def _run_robots(client_factory: Callable[[str], Client], names: list[str], streams: list[list], rate: float,
                T0: np.ndarray, stagger: bool) -> dict[str, tuple[list, dict, dict]]:
    """Each robot its own Zenoh session and thread, replaying its stream of scans at `rate` Hz (phases staggered
    over one period when `stagger`); returns robot -> (answers, status before, status after)."""
    clients = [client_factory(n) for n in names]
    try:
        return replay_robots(clients, names, streams, rate, [Recorder(c) for c in clients], T0, stagger)
    finally:
        for c in clients:
            c.close()


def back_and_forth(n: int, count: int) -> list[int]:
    """`count` scan indices walking 0..n-1 and back again (0, 1, .., n-1, n-2, .., 0, 1, ..): a continuous path of
    any length from one recording, driven in reverse on the way back."""
    period = max(1, 2 * (n - 1))
    return [k % period if k % period < n else period - k % period for k in range(count)]


def endless(ds, points: list, k: int, rate: float) -> Iterator[tuple[int, np.ndarray, float, np.ndarray]]:
    """Robot k's scans without end, in order and back (as back_and_forth), stamps 1000 (k + 1) + j / rate s."""
    period = max(1, 2 * (len(ds) - 1))
    for j in itertools.count():
        i = j % period if j % period < len(ds) else period - j % period
        yield i, points[i], 1000.0 * (k + 1) + j / rate, ds.poses[i]


class ViewerProcess:
    """`fieldloc view --connect ENDPOINT --save OUT.rrd` attached to the service for the benchmark's runs."""

    def __init__(self, endpoint: str, out: Path, prefix_config: Path | None):
        args = ["view", "--connect", endpoint, "--save", str(out)]
        if prefix_config is not None:
            args += ["--config", str(prefix_config)]
        self.out = out
        self.proc = subprocess.Popen([sys.executable, "-c", "from fieldloc.service.cli import main; main()", *args],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        if "recording to" not in line:
            self.proc.kill()
            raise FieldlocError("VIEWER_FAILED", f"fieldloc view did not start: {line}{self.proc.stderr.read()}")

    def stop(self) -> dict:
        """Stop it; what it drew ({"poses", "scans", "statuses", "sightings"}), its CPU seconds and the recording's
        size."""
        import psutil

        cpu = psutil.Process(self.proc.pid).cpu_times()
        self.proc.send_signal(signal.SIGINT)
        out, err = self.proc.communicate(timeout=60)
        if self.proc.returncode != 0:
            raise FieldlocError("VIEWER_FAILED", f"fieldloc view exited with {self.proc.returncode}: {err}")
        words = out.strip().splitlines()[-1].removeprefix("view: ").split(", ")
        drawn = {w.split()[1]: int(w.split()[0]) for w in words}
        return {**drawn, "cpu_s": cpu.user + cpu.system, "recording": str(self.out),
                "recording_bytes": self.out.stat().st_size}


def run_bench_service(dataset: Path, config: Config, config_file: Path | None = None, robots: int = 4,
                      rate: float = 10.0, seconds: float | None = None, progress: bool = True,
                      echo: Callable = print, viewer: Path | None = None, failover: bool = False,
                      instances: int = 3, failover_robots: int = 6, failover_seconds: float = 10.0,
                      failover_rate: float = 10.0) -> dict:
    """Both runs; returns the benchmark JSON (SPEC shape, plus a few extra keys). With `viewer` (an .rrd path) a
    `fieldloc view` records the service throughout (its debug keys on) and the JSON gains `viewer`. With
    `failover`, then `instances` instances of a cluster and `failover_robots` robots at `failover_rate` Hz, on
    for `failover_seconds` after the kill (bench/failover.py), and the JSON gains `failover`."""
    if viewer is not None and not config.service.debug:  # the view's keys on, everything else as configured
        config = config.model_copy(update={"service": config.service.model_copy(update={"debug": True})})
        debug = tempfile.NamedTemporaryFile("w", prefix="fieldloc-view-", suffix=".yaml", delete=False)
        debug.write(config_to_yaml(config))
        debug.close()
        config_file = Path(debug.name)
    ds = open_dataset(dataset)
    if ds.poses is None:
        raise FieldlocError("POSES_MISSING", f"{ds.root}: bench-service needs poses.txt (ground truth)")
    map_file = even_scans_map(ds, config)
    load_field(map_file, config.field)  # build and cache now, so the service only loads it
    points = [ds.scan(i) for i in tqdm(range(len(ds)), desc="reading scans", disable=not progress)]
    prefix = config.service.prefix
    service = ServiceProcess(map_file, config_file, prefix)
    echo(f"service: fieldloc serve (pid {service.proc.pid}) on {service.endpoint}, log {service.log.name}")
    view = None
    try:
        if viewer is not None:
            view = ViewerProcess(service.endpoint, viewer, config_file)
            echo(f"viewer: fieldloc view (pid {view.proc.pid}) recording to {viewer}")
        factory = lambda name: Client(service.endpoint, robot=name, prefix=prefix)  # noqa: E731
        odd = [(i, points[i], ds.stamp(i), ds.poses[i]) for i in range(1, len(ds), 2)]
        echo(f"single: {len(odd)} odd scans, one robot at {rate:g} Hz")
        answers, before, after = _run_robots(factory, ["single"], [odd], rate, ds.poses[1], False)["single"]
        s = summarize(answers, before, after, ds.unscored)
        single = {k: s.get(k) for k in SINGLE_KEYS}

        names = [f"multi{k}" for k in range(robots)]
        order = back_and_forth(len(ds), len(ds) if seconds is None else int(round(seconds * rate)))
        echo(f"multi: {robots} robots at {rate:g} Hz for {len(order) / rate:g} s, each {len(order)} scans "
             f"(the {len(ds)} in order and back)")
        streams = [[(i, points[i], 1000.0 * (k + 1) + j / rate, ds.poses[i]) for j, i in enumerate(order)]
                   for k in range(robots)]
        runs = _run_robots(factory, names, streams, rate, ds.poses[0], True)
        parts = [summarize(*runs[n]) for n in names]
        latency = [a.latency_ms for n in names for a in runs[n][0] if a.pose is not None]
        sent = sum(p["scans_sent"] for p in parts)
        dropped = sum(p["dropped"] for p in parts)
        multi = {"robots": robots, "rate_hz": rate, "seconds": len(order) / rate, "scans_sent": sent, "dropped": dropped,
                 "drop_rate": dropped / sent if sent else None, "unanswered": sum(p["unanswered"] for p in parts),
                 "latency_p50_ms": float(np.percentile(latency, 50)) if latency else None,
                 "latency_p99_ms": float(np.percentile(latency, 99)) if latency else None,
                 "answered": sum(p["answered"] for p in parts), "rejected": sum(p["rejected"] for p in parts),
                 "lost_in_transport": sum(p["lost_in_transport"] for p in parts),
                 "step_median_ms": float(np.median([p["step_median_ms"] for p in parts if p["step_median_ms"]])),
                 "per_robot_dropped": [p["dropped"] for p in parts]}
        rss, pss = tracker_memory(service.proc.pid)  # after both runs: every process's field pages touched
    finally:
        drawn = view.stop() if view is not None else None
        code = service.stop()
    if code != 0:
        echo(f"warning: fieldloc serve exited with {code}; its log: {service.log.name}")
    else:
        os.unlink(service.log.name)
    result = {"single": single, "multi": multi, "memory_mb": rss, "memory_pss_mb": pss, "service_exit_code": code}
    if failover:
        streams = [endless(ds, points, k, failover_rate) for k in range(failover_robots)]
        result["failover"] = run_failover(map_file, streams, ds.poses[0], prefix, config_file, instances,
                                          failover_rate, echo, failover_seconds)
    return result if drawn is None else result | {"viewer": drawn}


def format_table(result: dict) -> str:
    """The benchmark as a plain-text table."""
    s, m = result["single"], result["multi"]
    f = lambda v, spec: "-" if v is None else format(v, spec)  # noqa: E731
    return "\n".join([
        f"{'run':<16} {'sent':>6} {'answered':>8} {'unans':>6} {'rejected':>8} {'dropped':>8} {'p50 ms':>7} "
        f"{'p99 ms':>7} {'overhead':>8} {'step ms':>7} {'ATE m':>6}",
        f"{'single 1x%gHz' % m['rate_hz']:<16} {s['scans_sent']:>6} {s['answered']:>8} {s['unanswered']:>6} {s['rejected']:>8} "
        f"{s['dropped']:>8} {f(s['latency_p50_ms'], '7.1f')} {f(s['latency_p99_ms'], '7.1f')} "
        f"{f(s['overhead_median_ms'], '8.1f')} {f(s['step_median_ms'], '7.1f')} {f(s['ate_rmse_m'], '6.3f')}",
        f"{'multi %dx%gHz' % (m['robots'], m['rate_hz']):<16} {m['scans_sent']:>6} "
        f"{m['answered']:>8} {m['unanswered']:>6} {m['rejected']:>8} "
        f"{m['dropped']:>8} {f(m['latency_p50_ms'], '7.1f')} {f(m['latency_p99_ms'], '7.1f')} {'-':>8} "
        f"{f(m['step_median_ms'], '7.1f')} {'-':>6}",
        f"multi drop rate {m['drop_rate']:.1%}; single overhead = latency - service step (median); without the wait "
        f"in the robot's slot: {f(s['overhead_unqueued_median_ms'], '.1f')} ms",
        f"tracker processes resident (Rss) {', '.join(f'{v:.0f}' for v in result['memory_mb'])} MB, proportional "
        f"(Pss) {', '.join(f'{v:.0f}' for v in result['memory_pss_mb'])} MB"]
        + ([format_failover(result["failover"])] if "failover" in result else []))


def format_failover(r: dict) -> str:
    """The failover run as one line."""
    resume = "not all" if r["resume_s"] is None else f"{r['resume_s']:.2f} s"
    return (f"failover {r['instances']} instances, {r['robots']} robots at {r['rate_hz']:g} Hz: one SIGKILLed with "
            f"{r['killed_robots']} robots, {r['robots_moved']} moved, TRACKING again on the others after {resume}, "
            f"{r['poses_lost']} scans lost, {r['false_tracking']} false TRACKING; a 4th instance joining moved "
            f"{r['join_moved']}, leaving {r['leave_moved']}")
