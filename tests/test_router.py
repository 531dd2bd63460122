"""`fieldloc router`: a plain Zenoh router process that two client sessions talk through, stopped by SIGTERM."""

import signal
import subprocess
import threading
import time

import pytest

from fieldloc.service.bench.children import command
from fieldloc.service.transport.session import free_port, open_session, zenoh_config

pytestmark = pytest.mark.slow


def test_router_routes_between_clients_and_stops_on_sigterm():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen(command("router", "--listen", endpoint), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        line = proc.stdout.readline()
        assert f"listening on {endpoint}" in line, line
        got, event = [], threading.Event()
        with open_session(zenoh_config("client", connect=[endpoint])) as a, \
                open_session(zenoh_config("client", connect=[endpoint])) as b:
            def on_sample(sample):
                got.append(sample.payload.to_bytes())
                event.set()

            sub = a.declare_subscriber("fieldloc/test/router", on_sample)
            deadline = time.monotonic() + 10
            while not event.is_set() and time.monotonic() < deadline:  # until the route is up
                b.put("fieldloc/test/router", b"hello")
                event.wait(0.2)
            sub.undeclare()
            assert got and got[0] == b"hello"
        start = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=5) == 0
        assert time.monotonic() - start < 5
        assert "stopped" in proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
