"""The `fieldloc` command line assembled: the root command, its groups (map, field, calibrate) and every command of
the modules beside this one, in the order `fieldloc --help` lists them; errors become one line and exit status 2."""

import logging
import sys
from importlib.metadata import version

import typer

from fieldloc.matching.errors import FieldlocError
from fieldloc.service.cli import bench, calibrate, evaluate, localize, maps, robots, serve

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="fieldloc: 3D lidar localisation against a prior map.\n\nFirst: fieldloc demo (a simulated "
                       "robot localised through the Zenoh service, every pose printed); then `fieldloc COMMAND "
                       "--help` for any command below, each with an example.")
map_app = typer.Typer(no_args_is_help=True, help="Build point-cloud maps.")
field_app = typer.Typer(no_args_is_help=True, help="Build likelihood fields.")
calibrate_app = typer.Typer(no_args_is_help=True, help="Fit model parameters from data.")
app.add_typer(map_app, name="map")
app.add_typer(field_app, name="field")
app.add_typer(calibrate_app, name="calibrate")

map_app.command("build")(maps.map_build)
field_app.command("build")(maps.field_build)
calibrate_app.command("motion")(calibrate.calibrate_motion)
calibrate_app.command("sensor")(calibrate.calibrate_sensor)
for name, command in [("localize", localize.localize), ("relocalize", localize.relocalize), ("bench", bench.bench),
                      ("bench-landmarks", bench.bench_landmarks), ("demo", robots.demo),
                      ("simulate", robots.simulate), ("serve", serve.serve), ("router", serve.router),
                      ("certs", serve.certs), ("acl", serve.acl), ("replay", robots.replay), ("view", robots.view_),
                      ("bench-global", bench.bench_global), ("bench-reliability", bench.bench_reliability),
                      ("bench-service", bench.bench_service), ("report", bench.report), ("eval", evaluate.eval_)]:
    app.command(name)(command)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"fieldloc {version('fieldloc')}")
        raise typer.Exit()


@app.callback()
def _root(_: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version.")):
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")


def main() -> None:
    """Console entry point: FieldlocError becomes one line on stderr and exit status 2. Named `fieldloc` in its
    usage lines however it was started (the console script, or `python -m fieldloc.service.cli` for children)."""
    try:
        app(prog_name="fieldloc")
    except FieldlocError as e:
        print(f"fieldloc: error: {e}", file=sys.stderr)
        sys.exit(2)
