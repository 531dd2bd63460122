"""`fieldloc bench-service`: `fieldloc serve` in its own process, robots as Zenoh clients in this one. `single`: the
odd scans of kitti00-keyframes as one robot at 10 Hz against the map of the even ones; `multi`: 4 robots at 10 Hz,
each replaying all scans in order (SPEC.md; `seconds` longer drives them back again), of the key frames (the stress
stream: two to four sweeps of motion a scan) or of the simulated 10 Hz stream; `capacity`: the most robots each
stream holds. Latency is send to pose received, on this machine's monotonic clock."""

import hashlib
import itertools
import json
import os
import re
import signal
import tempfile
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
from tqdm import tqdm

from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.fieldcache import cache_dir, load_field
from fieldloc.service.bench.children import Child
from fieldloc.service.bench.failover import run_failover
from fieldloc.service.config import Config, config_to_yaml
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


class ServiceProcess(Child):
    """`fieldloc serve` as a child process listening on a free local port (or `endpoint`; with `listen` False it
    listens on nothing, `extra` says where it connects), run in `cwd` with `extra` arguments; up when a Client
    (`probe()`, default a plain Zenoh client of `endpoint`) finds it; stopped with SIGTERM (or `kill()`ed), its log
    kept in a file."""

    def __init__(self, map_file: Path, config_file: Path | None, prefix: str, endpoint: str | None = None,
                 cwd: Path | None = None, extra: list[str] = (), probe: Callable[[], Client] | None = None,
                 listen: bool = True):
        self.endpoint = endpoint or f"tcp/127.0.0.1:{free_port()}"
        self.probe = probe or (lambda: Client(self.endpoint, prefix=prefix))
        args = ["serve", "--map", str(map_file), *(["--listen", self.endpoint] if listen else []), *extra]
        super().__init__(args + (["--config", str(config_file)] if config_file is not None else []), cwd,
                         "fieldloc-serve")

    def start(self) -> None:
        """Start it (again, after a kill, on the same endpoint) and wait until it answers."""
        super().start()
        if not self.wait_until(self._answers, timeout=120.0, interval=0.5):
            self.stop()
            raise FieldlocError(Code.SERVICE_UNREACHABLE, f"fieldloc serve did not come up on {self.endpoint}; "
                                                       f"its log: {self.log.name}")

    def _answers(self) -> bool:
        try:  # a Zenoh client cannot open before the service listens
            with self.probe() as client:
                client.wait_for_service(timeout=10.0)
            return True
        except FieldlocError:
            return False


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


class ViewerProcess(Child):
    """`fieldloc view --connect ENDPOINT --save OUT.rrd` attached to the service for the benchmark's runs."""

    def __init__(self, endpoint: str, out: Path, prefix_config: Path | None):
        args = ["view", "--connect", endpoint, "--save", str(out)]
        super().__init__(args + (["--config", str(prefix_config)] if prefix_config is not None else []),
                         name="fieldloc-view")
        self.out = out
        if not self.wait_until(lambda: "recording to" in self.output(), timeout=60.0):
            self.kill()
            raise FieldlocError(Code.VIEWER_FAILED, f"fieldloc view did not start: {self.output()}")

    def stop(self) -> dict:
        """Stop it; what it drew ({"poses", "scans", "statuses", "sightings"}), its CPU seconds and the recording's
        size."""
        import psutil

        cpu = psutil.Process(self.proc.pid).cpu_times()
        self.proc.send_signal(signal.SIGINT)
        if self.proc.wait(timeout=60) != 0:
            raise FieldlocError(Code.VIEWER_FAILED, f"fieldloc view exited with {self.proc.returncode}: {self.output()}")
        last = [line for line in self.output().splitlines() if line.startswith("view: ")][-1]
        drawn = {w.split()[1]: int(w.split()[0]) for w in last.removeprefix("view: ").split(", ")}
        return {**drawn, "cpu_s": cpu.user + cpu.system, "recording": str(self.out),
                "recording_bytes": self.out.stat().st_size}


STREAMS = ("keyframes", "simulated")
# the simulated stream: `fieldloc simulate` at a real 10 Hz sweep spacing (1 m apart at 10 m/s), 20 s of it
SIMULATED = {"spacing": 1.0, "speed": 10.0, "noise": 0.02, "seed": 0, "yaw": 0.0}
CAPACITY_DROP_RATE, CAPACITY_P99_MS = 0.05, 150.0  # what a robot count must hold to count as held


def simulated_stream(scans: int, progress: bool = True) -> Path:
    """The simulated 10 Hz stream of `scans` scans (SIMULATED's arguments), made once into FIELDLOC_CACHE under a
    name keyed by its arguments (`simulate` renames the folder into place when complete)."""
    from fieldloc.service.datasets.simulate import simulate

    arguments = {"scans": scans, **SIMULATED}
    key = hashlib.sha256(json.dumps(arguments, sort_keys=True).encode()).hexdigest()[:16]
    root = cache_dir() / f"simulated-{key}"
    if not root.is_dir():
        simulate(root, **arguments, progress=lambda it: tqdm(it, desc="simulating the 10 Hz stream", unit="scan",
                                                               disable=not progress))
    return root


class Stream:
    """A stream's dataset and (with `serve`) its service: `fieldloc serve` on the map of the dataset's even scans
    (`map_file`), every scan read; `multi` runs robots over it."""

    def __init__(self, name: str, dataset: Path, config: Config, config_file: Path | None, progress: bool,
                 echo: Callable, serve: bool = True):
        self.name, self.prefix = name, config.service.prefix
        self.ds = open_dataset(dataset)
        if self.ds.poses is None:
            raise FieldlocError(Code.POSES_MISSING, f"{self.ds.root}: bench-service needs poses.txt (ground truth)")
        self.map_file = map_file = even_scans_map(self.ds, config)
        load_field(map_file, config.field)  # build and cache now, so the service only loads it
        self.points = [self.ds.scan(i) for i in tqdm(range(len(self.ds)), desc=f"reading {name} scans",
                                                     disable=not progress)]
        self.service = ServiceProcess(map_file, config_file, self.prefix) if serve else None
        if serve:
            echo(f"service ({name}): fieldloc serve (pid {self.service.proc.pid}) on {self.service.endpoint}, "
                 f"log {self.service.log.name}")

    def client(self, name: str) -> Client:
        return Client(self.service.endpoint, robot=name, prefix=self.prefix)

    def multi(self, robots: int, rate: float, seconds: float | None, echo: Callable) -> dict:
        """`robots` robots at `rate` Hz, each replaying the stream's scans in order (and back, for `seconds`
        longer than the stream), phases staggered; the SPEC's `multi` figures. Robot k is `robot{k}` in every run
        (a new run resets its track with an initial pose)."""
        ds, points = self.ds, self.points
        names = [f"robot{k}" for k in range(robots)]
        order = back_and_forth(len(ds), len(ds) if seconds is None else int(round(seconds * rate)))
        echo(f"{self.name}: {robots} robots at {rate:g} Hz for {len(order) / rate:g} s, each {len(order)} scans "
             f"(the {len(ds)} in order and back)")
        streams = [[(i, points[i], 1000.0 * (k + 1) + j / rate, ds.poses[i]) for j, i in enumerate(order)]
                   for k in range(robots)]
        runs = _run_robots(self.client, names, streams, rate, ds.poses[0], True)
        parts = [summarize(*runs[n]) for n in names]
        latency = [a.latency_ms for n in names for a in runs[n][0] if a.pose is not None]
        sent = sum(p["scans_sent"] for p in parts)
        dropped = sum(p["dropped"] for p in parts)
        steps = [p["step_median_ms"] for p in parts if p["step_median_ms"]]
        return {"stream": self.name, "robots": robots, "rate_hz": rate, "seconds": len(order) / rate,
                "scans_sent": sent, "dropped": dropped, "drop_rate": dropped / sent if sent else None,
                "unanswered": sum(p["unanswered"] for p in parts),
                "latency_p50_ms": float(np.percentile(latency, 50)) if latency else None,
                "latency_p99_ms": float(np.percentile(latency, 99)) if latency else None,
                "answered": sum(p["answered"] for p in parts), "rejected": sum(p["rejected"] for p in parts),
                "lost_in_transport": sum(p["lost_in_transport"] for p in parts),
                "step_median_ms": float(np.median(steps)) if steps else None,
                "per_robot_dropped": [p["dropped"] for p in parts]}

    def stop(self, echo: Callable) -> int:
        if self.service is None:
            return 0
        code = self.service.stop()
        if code != 0:
            echo(f"warning: fieldloc serve ({self.name}) exited with {code}; its log: {self.service.log.name}")
        else:
            os.unlink(self.service.log.name)
        return code


def holds(run: dict) -> bool:
    """Whether a multi run held its robots: <= 5% of the scans dropped and latency p99 <= 150 ms."""
    return (run["drop_rate"] is not None and run["drop_rate"] <= CAPACITY_DROP_RATE
            and run["latency_p99_ms"] is not None and run["latency_p99_ms"] <= CAPACITY_P99_MS)


def capacity_search(run: Callable[[int], dict], limit: int) -> tuple[int, list[dict]]:
    """The largest robot count that `run(n)` holds (`holds`), searched upwards from 1 and stopping at the first
    count that fails (or at `limit`); returns it (0 when one robot fails) and every run's figures."""
    runs = []
    for n in range(1, limit + 1):
        runs.append(run(n))
        if not holds(runs[-1]):
            return n - 1, runs
    return limit, runs


def _with_debug(config: Config) -> tuple[Config, Path]:
    """The config with the service's debug keys on (the view's), everything else as configured, and the temporary
    file it is written to for the child processes."""
    config = config.model_copy(update={"service": config.service.model_copy(update={"debug": True})})
    debug = tempfile.NamedTemporaryFile("w", prefix="fieldloc-view-", suffix=".yaml", delete=False)
    debug.write(config_to_yaml(config))
    debug.close()
    return config, Path(debug.name)


def run_bench_service(dataset: Path, config: Config, config_file: Path | None = None, robots: int = 4,
                      rate: float = 10.0, seconds: float | None = None, progress: bool = True,
                      echo: Callable = print, viewer: Path | None = None, stream: str = "keyframes",
                      capacity: bool = False, failover: bool = False, instances: int = 3, failover_robots: int = 6,
                      failover_seconds: float = 10.0, failover_rate: float = 10.0) -> dict:
    """The runs; returns the benchmark JSON (SPEC shape, plus a few extra keys). `single` always replays the odd key
    frames; `multi` streams `stream` ("keyframes": `dataset`, or "simulated": the 10 Hz simulated stream of as
    many scans as the key frames, or rate x seconds). With `capacity`, `capacity` {"keyframes": N, "simulated":
    N} (`capacity_search`, up to service.max_robots robots a service) and `capacity_runs`. With `viewer` (an .rrd
    path) a `fieldloc view` records the key frames' service throughout (its debug keys on) and the JSON gains
    `viewer`. With `failover`, then `instances` instances of a cluster and `failover_robots` robots at
    `failover_rate` Hz on the key frames, on for `failover_seconds` after the kill (bench/failover.py), and the
    JSON gains `failover`."""
    if stream not in STREAMS:
        raise FieldlocError(Code.BENCH_INVALID, f"--stream {stream}: expected one of {', '.join(STREAMS)}")
    if viewer is not None and not config.service.debug:
        config, config_file = _with_debug(config)
    keyframes = Stream("keyframes", dataset, config, config_file, progress, echo)
    streams = {"keyframes": keyframes}
    view, result, codes = None, {"stream": stream}, {}
    try:
        if viewer is not None:
            view = ViewerProcess(keyframes.service.endpoint, viewer, config_file)
            echo(f"viewer: fieldloc view (pid {view.proc.pid}) recording to {viewer}")
        ds = keyframes.ds
        odd = [(i, keyframes.points[i], ds.stamp(i), ds.poses[i]) for i in range(1, len(ds), 2)]
        echo(f"single: {len(odd)} odd scans, one robot at {rate:g} Hz")
        answers, before, after = _run_robots(keyframes.client, ["single"], [odd], rate, ds.poses[1],
                                             False)["single"]
        s = summarize(answers, before, after, ds.unscored)
        result["single"] = {k: s.get(k) for k in SINGLE_KEYS}
        if stream == "simulated" or capacity:
            scans = len(ds) if seconds is None else max(10, int(round(seconds * rate)))
            streams["simulated"] = Stream("simulated", simulated_stream(scans, progress), config, config_file,
                                          progress, echo)
        result["multi"] = streams[stream].multi(robots, rate, seconds, echo)
        if capacity:
            result["capacity"], result["capacity_runs"] = {}, []
            for name, st in streams.items():  # the key frames' service has the single robot too
                limit = config.service.max_robots - (name == "keyframes")
                n, runs = capacity_search(lambda k: st.multi(k, rate, seconds, echo), limit)
                result["capacity"][name] = n
                result["capacity_runs"] += runs
                echo(f"capacity ({name}): {n} robots at {rate:g} Hz")
        rss, pss = tracker_memory(keyframes.service.proc.pid)  # after the runs: every process's field pages touched
        result |= {"memory_mb": rss, "memory_pss_mb": pss}
    finally:
        drawn = view.stop() if view is not None else None
        for name, st in streams.items():
            codes[name] = st.stop(echo)
    result["service_exit_code"] = max(codes.values(), key=abs)
    if failover:  # the simulated 10 Hz stream: a real lidar's motion per scan
        sim = streams.get("simulated") or Stream("simulated", simulated_stream(len(keyframes.ds), progress), config,
                                                 config_file, progress, echo, serve=False)
        robots_streams = [endless(sim.ds, sim.points, k, failover_rate) for k in range(failover_robots)]
        result["failover"] = run_failover(sim.map_file, robots_streams, sim.ds.poses[0], sim.prefix, config_file,
                                          instances, failover_rate, echo, failover_seconds)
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
        f"{'multi %dx%gHz' % (m['robots'], m['rate_hz']) + ('' if m.get('stream', 'keyframes') == 'keyframes' else ' sim'):<16} {m['scans_sent']:>6} "
        f"{m['answered']:>8} {m['unanswered']:>6} {m['rejected']:>8} "
        f"{m['dropped']:>8} {f(m['latency_p50_ms'], '7.1f')} {f(m['latency_p99_ms'], '7.1f')} {'-':>8} "
        f"{f(m['step_median_ms'], '7.1f')} {'-':>6}",
        f"multi drop rate {m['drop_rate']:.1%}; single overhead = latency - service step (median); without the wait "
        f"in the robot's slot: {f(s['overhead_unqueued_median_ms'], '.1f')} ms",
        f"tracker processes resident (Rss) {', '.join(f'{v:.0f}' for v in result['memory_mb'])} MB, proportional "
        f"(Pss) {', '.join(f'{v:.0f}' for v in result['memory_pss_mb'])} MB"]
        + [f"capacity at {m['rate_hz']:g} Hz (<= 5% dropped, p99 <= 150 ms): "
           + ", ".join(f"{k} {v} robots" for k, v in result.get("capacity", {}).items())] * ("capacity" in result)
        + [f"  {r['stream']:<9} {r['robots']:>2} robots: {r['drop_rate']:.1%} dropped, p99 "
           f"{f(r['latency_p99_ms'], '.0f')} ms" for r in result.get("capacity_runs", [])]
        + ([format_failover(result["failover"])] if "failover" in result else []))


def format_failover(r: dict) -> str:
    """The failover run as one line."""
    resume = "not all" if r["resume_s"] is None else f"{r['resume_s']:.2f} s"
    return (f"failover {r['instances']} instances, {r['robots']} robots at {r['rate_hz']:g} Hz: one SIGKILLed with "
            f"{r['killed_robots']} robots, {r['robots_moved']} moved, TRACKING again on the others after {resume}, "
            f"{r['poses_lost']} scans lost, {r['false_tracking']} false TRACKING; a 4th instance joining moved "
            f"{r['join_moved']}, leaving {r['leave_moved']}")
