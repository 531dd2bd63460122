"""The `fieldloc` command line: one module per command group (maps, localize, bench, calibrate, serve, robots,
evaluate), each command parsing its options and calling service's parts; assembled in app.py."""

from fieldloc.service.cli.app import app, main

__all__ = ["app", "main"]
