"""The localisation service's server, in parts: inbox, scheduler, ownership, endpoints, robot, composed in
server.py and started by launch.py."""

from fieldloc.service.server.launch import open_cluster_session, serve, start_server
from fieldloc.service.server.mapdata import debug_replies, map_info
from fieldloc.service.server.server import Server

__all__ = ["Server", "debug_replies", "map_info", "open_cluster_session", "serve", "start_server"]
