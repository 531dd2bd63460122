"""The auth run of `fieldloc bench-reliability`: a real `fieldloc serve` as the site's router under the access
control of `fieldloc acl` (mutual TLS, then user/password), robots r1 and r2 and the viewer as its Zenoh clients,
and every rule tried both ways: what an identity may do works, what it may not does not."""

import os
import tempfile
import time
from contextlib import ExitStack, contextmanager
from importlib.resources import files
from pathlib import Path
from typing import Callable

import numpy as np

from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.service.bench.service import ServiceProcess
from fieldloc.service.transport.acl import acl_config
from fieldloc.service.transport.certs import SERVICE, VIEWER, make_certs
from fieldloc.service.transport.client import Client
from fieldloc.service.transport.codecs import encode_pose
from fieldloc.service.transport.contract import Input
from fieldloc.service.transport.session import free_port, zenoh_config

ROBOTS = ("r1", "r2")
CONFIGS = files("fieldloc.configs") / "zenoh"


def make_site(root: Path) -> Path:
    """`fieldloc certs` for r1 and r2 and a stranger's CA under root; a home per identity holding its certs/ (as the
    configs expect in the working directory), the service's also users.txt and both access-control configs."""
    make_certs(root / "certs", ROBOTS)
    make_certs(root / "other", ["r1"])
    for name in (SERVICE, *ROBOTS, VIEWER):
        (root / name).mkdir()
        (root / name / "certs").symlink_to(root / "certs" / name)
    (root / "stranger").mkdir()
    (root / "stranger" / "certs").symlink_to(root / "other" / "r1")
    (root / SERVICE / "users.txt").write_text("".join(f"{n}:{n}-secret\n" for n in (SERVICE, *ROBOTS, VIEWER)))
    (root / SERVICE / "acl-mtls.json5").write_text(acl_config(list(ROBOTS)))
    (root / SERVICE / "acl-usrpwd.json5").write_text(acl_config(list(ROBOTS), Path(str(CONFIGS / "router-usrpwd.json5"))))
    return root


@contextmanager
def at_home(home: Path):
    cwd = os.getcwd()
    os.chdir(home)
    try:
        yield
    finally:
        os.chdir(cwd)


class Site:
    """Opens each identity's Client (in its home, with its client config and, for user/password, its login)."""

    def __init__(self, root: Path, endpoint: str, config: str, login: Callable[[str], tuple[str, str]] | None = None):
        self.root, self.endpoint, self.config, self.login = root, endpoint, config, login

    def client(self, name: str, robot: str | None = None, config: str | None = None,
               password: str | None = None) -> Client:
        path = Path(str(CONFIGS / (config or self.config)))
        if self.login is not None:  # a copy of the client config with this identity's login
            zconfig = zenoh_config(None, config_file=path)
            zconfig.insert_json5("transport/auth/usrpwd", f'{{"user": "{name}", "password": '
                                                          f'"{password or self.login(name)}"}}')
            path = self.root / f"client-{name}-{password or 'ok'}.json5"
            path.write_text(str(zconfig))
        with at_home(self.root / name):
            return Client(self.endpoint, robot=robot, zenoh_config_file=str(path))

    def refused(self, name: str, config: str | None = None, password: str | None = None) -> bool:
        try:
            self.client(name, config=config, password=password).close()
        except FieldlocError as e:
            return e.code == Code.ZENOH_OPEN
        return False


def _wait(predicate: Callable[[], bool], timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.1)
    return predicate()


def _track(client: Client, robot: str, ds, got: list, count: int = 4) -> None:
    """Initial pose, then `count` scans 0.2 s apart, from robot `robot` (through `client`)."""
    client.set_initial_pose(ds.poses[1], robot=robot)
    time.sleep(0.3)
    for k in range(count):
        client.publish_scan(ds.scan(1 + 2 * k), 1.0 + 0.2 * k, robot=robot)
        time.sleep(0.2)


def _cases(site: Site, ds, usrpwd: bool) -> list[tuple[str, bool]]:
    """The rules over one running service; (case, passed)."""
    cases = []
    with ExitStack() as stack:
        r1 = stack.enter_context(site.client("r1", "r1"))
        r2 = stack.enter_context(site.client("r2", "r2"))
        viewer = stack.enter_context(site.client(VIEWER))
        got = {n: [] for n in ("r1", "r2", "viewer", "r1-spy")}
        r1.on_pose(got["r1"].append)
        r2.on_pose(got["r2"].append)
        viewer.on_pose(got["viewer"].append)
        r2_status = []
        r2.on_status(r2_status.append)
        r1.session.declare_subscriber("fieldloc/r2/pose", got["r1-spy"].append)  # not its key: nothing comes
        r1.wait_for_service(timeout=20.0)
        _track(r1, "r1", ds, got)
        _track(r2, "r2", ds, got)
        cases.append(("r1 puts its scans and receives its poses", _wait(lambda: len(got["r1"]) >= 2, 20.0)))
        cases.append(("r2 puts its scans and receives its poses", _wait(lambda: len(got["r2"]) >= 2, 20.0)))
        before = len(r2_status)
        r1.publish_raw(Input.INITIALPOSE, encode_pose(np.eye(4), np.eye(6), 9.0), robot="r2")  # moving r2's pose
        r1.publish_raw(Input.SCAN, b"\x00\x01\x00\x00", robot="r2")
        time.sleep(1.5)
        cases.append(("r1 cannot put on r2's initialpose or scan", len(r2_status) == before))
        cases.append(("r1 receives none of r2's poses", not got["r1-spy"]))
        cases.append(("the viewer receives r1's and r2's poses",
                      {p.robot for p in got["viewer"]} == {"r1", "r2"}))
        viewer.publish_raw(Input.INITIALPOSE, encode_pose(np.eye(4), np.eye(6), 9.5), robot="r2")
        time.sleep(1.0)
        cases.append(("the viewer cannot put on a robot's keys", len(r2_status) == before))
        answered = lambda c, k: any(r.ok is not None for r in c.session.get(k, timeout=3.0))  # noqa: E731
        cases.append(("r1 queries map/info", answered(r1, "fieldloc/map/info")))
        cases.append(("r1 queries its state", answered(r1, "fieldloc/r1/state")))
        cases.append(("r1 cannot query r2's state", not answered(r1, "fieldloc/r2/state")))
        cases.append(("r1 cannot query the robot list", not answered(r1, "fieldloc/robots")))
    if usrpwd:
        cases.append(("a wrong password is refused", site.refused("r1", password="wrong")))
        cases.append(("another robot's password is refused", site.refused("r1", password="r2-secret")))
    else:
        cases.append(("a client of another CA is refused", site.refused("stranger")))
        cases.append(("a client without a certificate is refused", site.refused("r1", config="client-tls.json5")))
    return cases


def run_auth(map_file: Path, ds, echo: Callable = print) -> dict:
    """Both services (mutual TLS, then user/password), every case; `{"cases", "passed", "failed"}`."""
    results = []
    with tempfile.TemporaryDirectory(prefix="fieldloc-auth-") as tmp:
        root = make_site(Path(tmp))
        for usrpwd in (False, True):
            protocol = "tcp" if usrpwd else "tls"
            endpoint = f"{protocol}/127.0.0.1:{free_port()}"
            site = Site(root, endpoint, "client.json5" if usrpwd else "client-mtls.json5",
                        (lambda n: f"{n}-secret") if usrpwd else None)
            acl = root / SERVICE / ("acl-usrpwd.json5" if usrpwd else "acl-mtls.json5")
            service = ServiceProcess(map_file, None, "fieldloc", endpoint=endpoint, cwd=root / SERVICE,
                                     extra=["--zenoh-config", str(acl)], probe=lambda: site.client(VIEWER))
            try:
                cases = _cases(site, ds, usrpwd)
            finally:
                service.stop()
            kind = "user/password" if usrpwd else "mutual TLS"
            results += [(f"{kind}: {name}", ok) for name, ok in cases]
    failed = [name for name, ok in results if not ok]
    echo(f"auth: {len(results) - len(failed)} of {len(results)} cases passed" +
         (f"; failed: {'; '.join(failed)}" if failed else ""))
    return {"cases": len(results), "passed": len(results) - len(failed), "failed": failed}
