"""Starting the service: `start_server` (load the map's field and serve it), `serve` (`fieldloc serve`: until
SIGINT or SIGTERM, alone or in a cluster) and the cluster's session."""

import json
import signal
import threading
from pathlib import Path
from typing import Callable

import zenoh

from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.fieldcache import load_field
from fieldloc.matching.maps import load_map
from fieldloc.service.config import Config
from fieldloc.service.server.mapdata import map_info
from fieldloc.service.server.server import Server
from fieldloc.service.transport.cluster import Cluster
from fieldloc.service.transport.session import endpoints, open_session


def open_cluster_session(zconfig: zenoh.Config, name: str) -> zenoh.Session:
    """A session for `serve --cluster`: a router that cannot be reached is CLUSTER_UNREACHABLE, never a solo service."""
    try:
        return open_session(zconfig)
    except FieldlocError as e:
        raise FieldlocError(Code.CLUSTER_UNREACHABLE, f"cluster {name}: {e.message}") from None


def start_server(session: zenoh.Session, map_file: Path, config: Config, echo: Callable[[str], None],
                 cluster: Cluster | None = None) -> Server:
    """Load (or build and cache) the map's field and serve it on `session` (in `cluster` when given). With tracker
    processes the loaded field goes when this returns: the server keeps only its mapping of the shared file, so
    this process adds no copy of its own."""
    field, info = load_field(map_file, config.field)
    points = load_map(map_file)
    echo(f"{map_file}: {len(points)} points; field {'loaded' if info['cached'] else 'built'} in "
         f"{info['seconds']:.1f} s ({info['cache']}), {field.nbytes / 1e6:.1f} MB")
    return Server(session, field, config, map_info(points, field), points, cluster)


def serve(map_file: Path, config: Config, zconfig: zenoh.Config, echo: Callable[[str], None],
          cluster_name: str | None = None) -> None:
    """`fieldloc serve`: serve the map until SIGINT or SIGTERM, stop cleanly. With `cluster_name`, first reach the
    site's router and check the cluster's map, then serve the robots the cluster's rule gives this instance."""
    session = open_cluster_session(zconfig, cluster_name) if cluster_name else None
    try:
        cluster = None
        if session is not None:
            cluster = Cluster(session, zconfig, config.service.prefix, cluster_name, map_file,
                              config.service.cluster_connect_timeout)
            cluster.check()  # a map mismatch fails now, before the field is loaded
        stop = threading.Event()
        previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
        session = session or open_session(zconfig)
        try:
            with start_server(session, map_file, config, echo, cluster):
                echo(_listening(zconfig, config, cluster_name, cluster))
                while not stop.wait(0.2):
                    if cluster is not None and cluster.failed is not None:
                        raise cluster.failed
                echo("stopping: finishing the inputs in hand")
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)
    finally:
        if session is not None:
            session.close()
    echo("stopped")


def _listening(zconfig: zenoh.Config, config: Config, cluster_name: str | None, cluster: Cluster | None) -> str:
    """The line `serve` prints once it serves: mode, endpoints, keys, cluster."""
    mode = json.loads(zconfig.get_json("mode"))
    connect = endpoints(zconfig, "connect")
    return (f"fieldloc service ({mode}) listening on {', '.join(endpoints(zconfig, 'listen')) or 'nothing'}"
            f"{'; connecting to ' + ', '.join(connect) if connect else ''}"
            f"; keys {config.service.prefix}/<robot>/{{scan,initialpose,landmarks,pose,status,state,relocalize}}"
            + (f"; cluster {cluster_name} as instance {cluster.id}" if cluster else ""))
