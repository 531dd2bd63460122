"""Zenoh sessions: a packaged config of configs/zenoh/ (peer, router, client) or a user's file, with endpoints
overridden from the command line."""

import json
import socket
from importlib.resources import files
from pathlib import Path
from typing import Sequence

import zenoh

from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError

MODES = ("peer", "router", "client")
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def zenoh_config(mode: str | None = None, listen: Sequence[str] = (), connect: Sequence[str] = (),
                 config_file: str | Path | None = None) -> zenoh.Config:
    """configs/zenoh/<mode>.json5 (default peer), or `config_file`; `mode`, `listen` and `connect` override it."""
    if mode is not None and mode not in MODES:
        raise FieldlocError(Code.ZENOH_CONFIG, f"--mode {mode!r}: expected one of {', '.join(MODES)}")
    path = Path(config_file) if config_file else files("fieldloc.configs") / "zenoh" / f"{mode or 'peer'}.json5"
    try:
        config = zenoh.Config.from_file(str(path))
        if mode is not None:
            config.insert_json5("mode", json.dumps(mode))
        if listen:
            config.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if connect:
            config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    except zenoh.ZError as e:
        raise FieldlocError(Code.ZENOH_CONFIG, f"{path}: {e}") from None
    return config


def open_session(config: zenoh.Config) -> zenoh.Session:
    """Open a Zenoh session; a failure (endpoint in use, unreachable router) is ZENOH_OPEN."""
    try:
        return zenoh.open(config)
    except zenoh.ZError as e:
        raise FieldlocError(Code.ZENOH_OPEN, f"cannot open a Zenoh session ({e})") from None


def endpoints(config: zenoh.Config, what: str) -> list[str]:
    """The `listen` or `connect` endpoints a config holds (a mode-keyed default shows as its values)."""
    value = json.loads(config.get_json(f"{what}/endpoints"))
    if isinstance(value, dict):
        mode = json.loads(config.get_json("mode"))
        value = value.get(mode, [])
    return list(value)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (for an embedded service that must not collide with another)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]
