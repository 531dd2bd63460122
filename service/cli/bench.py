"""The benchmark commands: `fieldloc bench` (matching, P1/P2 beside the peers), bench-landmarks, bench-global,
bench-reliability, bench-service, and `fieldloc report` (the benchmark document from their JSON)."""

from pathlib import Path
from typing import Optional

import typer

from fieldloc.matching.atomic import atomic_write_text
from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.extras import require
from fieldloc.service.cli.common import ConfigOption
from fieldloc.service.cli.common import write_bench_json as _write_bench_json  # the name the bodies have called
from fieldloc.service.config import load_config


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
            raise FieldlocError(Code.VARIANT_INVALID, f"--variant {v!r}: expected NAME=CONFIG.yaml")
        variants[name] = load_config(path)
    result = run_bench(dataset, load_config(config), hard, limit, seed, names, not no_peer_p2, threads=threads,
                       variants=variants)
    typer.echo(format_table(result))
    _write_bench_json(json_out, result)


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
    require("hypothesis")  # the fuzz part's inputs are built by it, and reliability imports it
    from fieldloc.service.bench.reliability import PARTS, format_table, run_bench_reliability
    from fieldloc.service.bench.service import default_dataset

    part = part or list(PARTS)
    unknown = sorted(set(part) - set(PARTS))
    if unknown:
        raise FieldlocError(Code.BENCH_INVALID, f"--part {unknown[0]}: expected one of {', '.join(PARTS)}")
    result = run_bench_reliability(dataset or default_dataset(), load_config(config), config, fuzz_inputs,
                                   live_inputs, soak_minutes, part, echo=typer.echo)
    typer.echo(format_table(result))
    _write_bench_json(json_out, result)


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
        raise FieldlocError(Code.REPORT_INVALID, f"--readme {readme}: no such file")
    document, block = build(files)
    readme_text = replace_readme_block(readme.read_text(), block, str(readme)) if readme else None
    atomic_write_text(output, document)
    if readme:
        atomic_write_text(readme, readme_text)
    typer.echo(f"{output}: {len(files)} bench files" + (f"; {readme}: results table" if readme else ""))
