"""The service's commands: `fieldloc serve` (the localisation service), `fieldloc router` (a site's plain Zenoh
router), and its security set-up, `fieldloc certs` and `fieldloc acl`."""

from pathlib import Path
from typing import Optional

import typer

from fieldloc.matching.atomic import atomic_write_text
from fieldloc.service.cli.common import ConfigOption, ConnectOption, ListenOption, ZenohConfigOption, stop_event
from fieldloc.service.config import load_config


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
    from fieldloc.service.server import serve as run_serve
    from fieldloc.service.transport.session import zenoh_config

    if cluster is not None and mode is None and zenoh_config_file is None:
        mode = "client"  # through the site's routers; an instance does not listen itself
    zconfig = zenoh_config(mode, listen, connect, zenoh_config_file)
    run_serve(map_file, load_config(config), zconfig, typer.echo, cluster)


def router(listen: list[str] = ListenOption, connect: list[str] = ConnectOption,
           zenoh_config_file: Optional[Path] = ZenohConfigOption):
    """A plain Zenoh router (no map, no service) until SIGINT/SIGTERM, e.g. the site router of docker/compose.yaml
    (default: configs/zenoh/router.json5, tcp/0.0.0.0:7447, multicast scouting off).

    Example: fieldloc router --listen tcp/0.0.0.0:7447
    """
    from fieldloc.service.transport.session import endpoints, open_session, zenoh_config

    zconfig = zenoh_config("router", listen, connect, zenoh_config_file)
    stop = stop_event()
    with open_session(zconfig):
        typer.echo(f"fieldloc router listening on {', '.join(endpoints(zconfig, 'listen')) or 'nothing'}"
                   + (f"; connecting to {', '.join(endpoints(zconfig, 'connect'))}" if endpoints(zconfig, "connect")
                      else ""))
        while not stop.wait(0.2):
            pass
    typer.echo("stopped")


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
