"""`fieldloc eval`: the runs of a spec (service/evaluation/spec.py) executed in a local process pool or on a Dask cluster,
each scored with evo as `fieldloc bench` scores P2 (no alignment, the dataset's unscored.txt left out), written to
OUT/<run>/, then compared in OUT/report.json and OUT/report.md. A run whose metrics.json exists is skipped on a
re-run."""

import ctypes
import json
import multiprocessing
import os
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict
from pathlib import Path
from typing import Callable, Iterator
from uuid import uuid4

import numpy as np
from tqdm import tqdm

from fieldloc.matching.atomic import atomic_write_text
from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.odometry import threads_per_worker
from fieldloc.service.evaluation.spec import RunSpec
from fieldloc.service.offline.metrics import DIVERGED_M, evo_scores
from fieldloc.service.offline.pipeline import Progress, View, dataset_scans, offline_tracker, trajectory
from fieldloc.service.offline.pipeline import run as pipeline_run
from fieldloc.service.offline.selection import initial_pose, select_scans

REPORT_KEYS = ("ape_trans_rmse_m", "ape_rot_mean_deg", "rpe_trans_pct", "diverged", "median_ms", "p95_ms")
TABLE_KEYS = REPORT_KEYS + ("success_rate", "scans_over_1m")  # report.md and metrics.json; report.json as SPEC
PROGRESS_TOPIC = "fieldloc-eval-progress"


def _map_file(run: RunSpec, cfg, ds) -> Path:
    """The run's map: its file, or the dataset's every-Nth scans merged (cached in FIELDLOC_CACHE by inputs)."""
    from fieldloc.matching.cloud import write_pcd
    from fieldloc.matching.fieldcache import generated_map_file
    from fieldloc.service.datasets.kitti import dataset_map

    if run.map_file:
        return Path(run.map_file)
    pre = cfg.preprocess
    path = generated_map_file("eval", ds.cache_key, len(ds), run.map_every, run.map_offset, cfg.map.voxel,
                              pre.min_range, pre.max_range)
    if not path.is_file():
        write_pcd(path, dataset_map(ds, range(run.map_offset, len(ds), run.map_every), cfg.map.voxel,
                                    pre.min_range, pre.max_range, progress=False))
    return path


def plot_eval_run(folder: Path, name: str, map_points: np.ndarray, truth_xyz: np.ndarray, est_xyz: np.ndarray,
                  scored_scans: list[int], errors: np.ndarray, step_ms: list[float]) -> None:
    """trajectory.png (top view over the map, with ground truth), error.png (APE along the trajectory) and
    time.png (per-scan step time histogram) in `folder`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fieldloc.matching.atomic import atomic_write

    def save(fig, png):
        with atomic_write(folder / png, "wb") as f:
            fig.savefig(f, format="png", bbox_inches="tight")
        plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
    lo, hi = np.minimum(truth_xyz.min(0), est_xyz.min(0)) - 30, np.maximum(truth_xyz.max(0), est_xyz.max(0)) + 30
    near = map_points[(map_points[:, 0] > lo[0]) & (map_points[:, 0] < hi[0]) & (map_points[:, 1] > lo[1])
                      & (map_points[:, 1] < hi[1])]
    step = max(1, len(near) // 200_000)
    ax.scatter(near[::step, 0], near[::step, 1], s=0.05, c="0.75", linewidths=0, rasterized=True, label="map")
    ax.plot(truth_xyz[:, 0], truth_xyz[:, 1], color="0.2", lw=1.2, label="ground truth")
    ax.plot(est_xyz[:, 0], est_xyz[:, 1], color="tab:blue", lw=0.9, ls="--", label="fieldloc")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{name}: trajectory (top view)")
    ax.legend(loc="best", fontsize=8, markerscale=40)
    save(fig, "trajectory.png")

    fig, ax = plt.subplots(figsize=(9, 3.5), dpi=110)
    ax.plot(scored_scans, errors, color="tab:red", lw=0.9, marker=".", ms=3)
    ax.axhline(DIVERGED_M, color="0.5", ls=":", lw=0.8, label=f"divergence ({DIVERGED_M:g} m)")
    ax.set_xlabel("scan")
    ax.set_ylabel("APE translation [m]")
    ax.set_title(f"{name}: error along the trajectory")
    ax.set_ylim(bottom=0)
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    save(fig, "error.png")

    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=110)
    ax.hist(step_ms, bins=40, color="tab:green")
    ax.axvline(np.median(step_ms), color="k", lw=0.8, label=f"median {np.median(step_ms):.1f} ms")
    ax.axvline(np.percentile(step_ms, 95), color="k", ls="--", lw=0.8,
               label=f"p95 {np.percentile(step_ms, 95):.1f} ms")
    ax.set_xlabel("per-scan step time [ms]")
    ax.set_ylabel("scans")
    ax.set_title(f"{name}: time per scan")
    ax.legend(fontsize=8)
    save(fig, "time.png")


def execute_run(run: RunSpec, out_dir: str, position: int = 1, threads: int = 0,
                progress: Callable[[str, int, int], None] | None = None, record: bool = False) -> dict:
    """Run one spec entry through the offline pipeline and write OUT/<name>/: trajectory.txt (KITTI), config.yaml,
    the plots, with `record` run.rrd (the view's Rerun recording of the run: needs the view extra) and, last,
    metrics.json. `threads` > 0 caps KISS-ICP's threads where the run's config leaves them at 0 (all cores);
    `progress(name, done, total)` replaces the tqdm bar at `position`. Returns the report row; an error is a
    failed row, never an exception."""
    from fieldloc.service.config import Config, config_to_yaml, with_odometry_threads
    from fieldloc.service.datasets.kitti import open_dataset, write_kitti_poses

    folder = Path(out_dir) / run.name
    t_start = time.perf_counter()
    try:
        cfg = with_odometry_threads(Config.model_validate(run.config), threads)
        atomic_write_text(folder / "config.yaml", config_to_yaml(cfg))
        ds = open_dataset(run.dataset, run.topic, run.groundtruth)
        selected = select_scans(ds, run.every, run.offset)
        if ds.poses is None:
            raise FieldlocError(Code.POSES_MISSING, f"{ds.root}: eval needs ground truth (poses.txt, a bag's "
                                                  "groundtruth)")
        T0 = initial_pose(ds, selected, run.initial_pose)
        map_path = _map_file(run, cfg, ds)
        map_points, steps = _track_run(run, cfg, ds, selected, T0, map_path, position, progress, record, folder)
        poses = trajectory(steps, T0)
        write_kitti_poses(folder / "trajectory.txt", poses)
        step_ms = [s.estimate.step_ms if s.estimate is not None else s.seconds * 1e3 for s in steps]
        scored = [k for k, i in enumerate(selected) if i not in ds.unscored]
        if not scored:
            raise FieldlocError(Code.EVAL_EMPTY, f"{ds.root}: no scored scans among those localised")
        metrics, errors = evo_scores([ds.poses[selected[k]] for k in scored], [poses[k] for k in scored])
        metrics.update(median_ms=float(np.median(step_ms)), p95_ms=float(np.percentile(step_ms, 95)),
                       scans_without_pose=sum(s.estimate is None for s in steps))
        plot_eval_run(folder, run.name, map_points, np.array([ds.poses[i][:3, 3] for i in selected]),
                      np.array([T[:3, 3] for T in poses]), [selected[k] for k in scored], errors, step_ms)
        row = {"name": run.name, "status": "ok", "error": None, **{k: metrics[k] for k in TABLE_KEYS}}
        detail = {**row, **metrics, "dataset": str(ds.root), "map": str(map_path), "scans": len(selected),
                  "scored": len(scored), "wall_s": time.perf_counter() - t_start, "run": asdict(run)}
        atomic_write_text(folder / "metrics.json", json.dumps(detail, indent=2) + "\n")
        return row
    except Exception as e:  # a failing run is reported, the others go on
        error = str(e) if isinstance(e, FieldlocError) else f"{type(e).__name__}: {e}"
        atomic_write_text(folder / "error.txt", error + "\n" + traceback.format_exc())
        return _failed(run.name, error)


def _track_run(run: RunSpec, cfg, ds, selected: list[int], T0: np.ndarray, map_path: Path, position: int,
               progress: Callable[[str, int, int], None] | None, record: bool, folder: Path) -> tuple[np.ndarray, list]:
    """(the map's points, the pipeline's steps): the run's scans tracked from T0 by the service's tracker, with
    its progress and, with `record`, its recording."""
    from fieldloc.matching.fieldcache import load_field
    from fieldloc.matching.maps import load_map

    field, _ = load_field(map_path, cfg.field)
    map_points = load_map(map_path)
    tracker = offline_tracker(field, map_points, cfg)
    tracker.reset(T0)
    report = None if progress is None else (lambda done, total: progress(run.name, done, total))
    observers = [Progress(len(selected), run.name, report, position=position, leave=False)]
    recording = _recording(folder, run.name, map_points) if record else None
    if recording is not None:
        observers.append(View(recording, run.name))
    try:
        return map_points, pipeline_run(tracker, dataset_scans(ds, selected), observers)
    finally:
        if recording is not None:
            recording.close()


def _recording(folder: Path, name: str, map_points: np.ndarray):
    """The view's recording of a run, written to folder/run.rrd (rerun writes it as it goes: a run that fails
    leaves a partial file, which Rerun reads up to its end)."""
    from fieldloc.service.view.recording import Recording

    folder.mkdir(parents=True, exist_ok=True)
    recording = Recording(f"eval {name}")
    recording.save(folder / "run.rrd")
    recording.log_map(map_points)
    return recording


def _failed(name: str, error: str) -> dict:
    return {"name": name, "status": "failed", "error": error, **{k: None for k in TABLE_KEYS}}


def finished_row(out: Path, name: str) -> dict | None:
    """The report row of a run finished earlier (its metrics.json), else None."""
    path = out / name / "metrics.json"
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return {"name": name, "status": "ok", "error": None, **{k: data.get(k) for k in TABLE_KEYS}}


def _pool_rows(todo: list[RunSpec], out: Path, workers: int, record: bool = False) -> Iterator[tuple[RunSpec, dict]]:
    """(run, row) as the runs finish in a local pool; a run whose worker process dies is retried once in a fresh
    pool, then reported failed."""
    ctx = multiprocessing.get_context("spawn")  # open3d / numba threads do not survive fork
    for attempt in range(2):
        if not todo:
            return
        broken = []
        with ProcessPoolExecutor(max_workers=max(1, min(workers, len(todo))), mp_context=ctx) as pool:
            futures = {pool.submit(execute_run, r, str(out), 1 + k % workers, threads_per_worker(workers), None,
                                   record): r for k, r in enumerate(todo)}
            for f in as_completed(futures):
                r = futures[f]
                try:
                    row = f.result()
                except BrokenProcessPool as e:
                    if attempt == 0:
                        broken.append(r)
                        continue
                    row = _failed(r.name, f"worker died twice: {e}")
                except Exception as e:
                    row = _failed(r.name, f"{type(e).__name__}: {e}")
                yield r, row
        todo = broken


def _restore_malloc() -> None:
    """Undo the MALLOC_TRIM_THRESHOLD_ that Dask's nanny gives its workers: that setting also freezes glibc's mmap
    threshold at 128 kB, so every scan-sized array is a fresh mmap and its page faults (measured: runs ~30% slower
    per scan). Large blocks come from the heap again, and the heap is trimmed above 64 MB."""
    if "MALLOC_TRIM_THRESHOLD_" not in os.environ:
        return
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(-3, 32 << 20)  # M_MMAP_THRESHOLD
        libc.mallopt(-1, 64 << 20)  # M_TRIM_THRESHOLD
    except (OSError, AttributeError):  # not glibc
        pass


def _dask_execute(run: RunSpec, out_dir: str, threads: int, progress: bool, record: bool = False) -> dict:
    """execute_run as a Dask task."""
    _restore_malloc()
    return execute_run(run, out_dir, 0, threads, _report_progress if progress else None, record)


def _report_progress(name: str, done: int, total: int) -> None:
    """Progress of a run on a Dask worker, sent to the client as an event on PROGRESS_TOPIC."""
    from distributed import get_worker

    get_worker().log_event(PROGRESS_TOPIC, {"name": name, "done": done, "total": total})


def dask_client(scheduler: str):
    """A distributed.Client of the scheduler at `scheduler` (tcp://HOST:8786); SCHEDULER_UNREACHABLE if none."""
    from distributed import Client

    try:
        return Client(scheduler, timeout="5s")
    except (OSError, TimeoutError, ValueError) as e:
        raise FieldlocError(Code.SCHEDULER_UNREACHABLE, f"{scheduler}: cannot reach the Dask scheduler ({e})") from None


def _dask_run_threads(client) -> int:
    """KISS-ICP threads per run on a cluster: a host's cores over the Dask threads on that host (the smallest)."""
    from urllib.parse import urlparse

    cores = client.run(os.cpu_count)
    per_host: dict[str, list[int]] = {}
    for address, n in client.nthreads().items():
        host = urlparse(address).hostname
        per_host.setdefault(host, [cores.get(address) or 1, 0])[1] += n
    return min((max(1, c // max(n, 1)) for c, n in per_host.values()), default=1)


def _dask_rows(todo: list[RunSpec], out: Path, client, progress: bool,
               record: bool = False) -> Iterator[tuple[RunSpec, dict]]:
    """(run, row) as the runs finish on the Dask cluster of `client` (closed at the end): one task a run, the
    machine's cores shared by the cluster's threads; a run whose worker dies is rescheduled by Dask (its
    `allowed-failures`), then failed. The workers must see the spec's paths and OUT where this process does."""
    from distributed import as_completed as dask_completed

    bars: dict[str, tqdm] = {}

    def on_event(event):
        msg = event[1]
        bar = bars.get(msg["name"])
        if bar is None:
            bar = bars[msg["name"]] = tqdm(total=msg["total"], desc=msg["name"], position=1 + len(bars), leave=False)
        bar.n = msg["done"]
        bar.refresh()

    with client:
        if progress:
            client.subscribe_topic(PROGRESS_TOPIC, on_event)
        per_task = _dask_run_threads(client)
        futures = {client.submit(_dask_execute, r, str(out.resolve()), per_task, progress, record,
                                 key=f"fieldloc-eval-{r.name}-{uuid4().hex}", pure=False): r for r in todo}
        for f in dask_completed(futures):
            r = futures[f]
            try:
                row = f.result()
            except Exception as e:  # KilledWorker after Dask's retries, or the task itself failed
                row = _failed(r.name, f"{type(e).__name__}: {e}")
            yield r, row
        if progress:
            client.unsubscribe_topic(PROGRESS_TOPIC)
    for bar in bars.values():
        bar.close()


def run_eval(runs: list[RunSpec], out: str | Path, workers: int = 1, scheduler: str | None = None,
             progress: bool = True, record: bool = False) -> dict:
    """Execute the runs not finished yet (in a pool of `workers` processes, or on the Dask cluster at
    `scheduler`; with `record` each writes OUT/<run>/run.rrd), write OUT/report.json and OUT/report.md; returns the report's rows with success_rate and
    scans_over_1m besides report.json's keys."""
    out = Path(out)
    rows = {r.name: finished_row(out, r.name) for r in runs}
    todo = [r for r in runs if rows[r.name] is None]
    if todo and scheduler:
        executed = _dask_rows(todo, out, dask_client(scheduler), progress, record)
    else:
        executed = _pool_rows(todo, out, workers, record)
    out.mkdir(parents=True, exist_ok=True)
    with tqdm(total=len(runs), initial=len(runs) - len(todo), desc="eval runs", position=0,
              disable=not progress) as overall:
        for r, row in executed:
            rows[r.name] = row
            overall.update(1)
    table = [rows[r.name] for r in runs]
    shaped = {"runs": [{k: row[k] for k in ("name", "status", "error", *REPORT_KEYS)} for row in table]}
    atomic_write_text(out / "report.json", json.dumps(shaped, indent=2) + "\n")
    atomic_write_text(out / "report.md", format_report(table, out))
    return {"runs": table}


def format_report(rows: list[dict], out: Path) -> str:
    """report.md: one table row per run, then each ok run's plots."""
    fmt = lambda v, f: "-" if v is None else format(v, f)  # noqa: E731
    lines = ["# fieldloc eval", "",
             "| run | status | APE trans RMSE m | APE rot mean deg | RPE trans % | diverged | scans > 1 m | success "
             "| median ms | p95 ms | error |",
             "|---|---|---:|---:|---:|---|---:|---:|---:|---:|---|"]
    for r in rows:
        err = (r["error"] or "").replace("|", "\\|").replace("\n", " ")
        lines.append(f"| {r['name']} | {r['status']} | {fmt(r['ape_trans_rmse_m'], '.3f')} | "
                     f"{fmt(r['ape_rot_mean_deg'], '.3f')} | {fmt(r['rpe_trans_pct'], '.2f')} | "
                     f"{fmt(r['diverged'], '')} | {fmt(r.get('scans_over_1m'), 'd')} | "
                     f"{fmt(r.get('success_rate'), '.1%')} | {fmt(r['median_ms'], '.1f')} | "
                     f"{fmt(r['p95_ms'], '.1f')} | {err} |")
    for r in rows:
        if r["status"] != "ok":
            continue
        lines += ["", f"## {r['name']}", ""]
        for png, title in (("trajectory.png", "trajectory"), ("error.png", "error"), ("time.png", "time")):
            if (out / r["name"] / png).is_file():
                lines.append(f"![{r['name']} {title}]({r['name']}/{png})")
    return "\n".join(lines) + "\n"
