"""`fieldloc eval`: the runs of an eval spec in a process pool or on a Dask cluster, scored as bench scores P2."""

from pathlib import Path
from typing import Optional

import typer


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
