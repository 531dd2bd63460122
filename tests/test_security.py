"""The security configs over real Zenoh sessions on 127.0.0.1 (a fresh port per router, multicast scouting off):
TLS, mutual TLS and user/password authentication turn away a client without the CA, its certificate or its
password; the access control of `fieldloc acl` lets each identity (by certificate common name, or by username)
do what it may and nothing else, every rule tried both ways; `fieldloc certs` and `fieldloc acl` refuse bad input
with one line."""

import json
import os
import sys
import time
from contextlib import ExitStack, contextmanager

import numpy as np
import pytest
import zenoh

from fieldloc.matching.errors import FieldlocError
from fieldloc.service.cli import main
from fieldloc.service.transport.acl import access_control, acl_config
from fieldloc.service.transport.certs import SERVICE, VIEWER, make_certs
from fieldloc.service.transport.client import Client
from fieldloc.service.transport.codecs import encode_pose
from fieldloc.service.transport.session import free_port, open_session, zenoh_config

from conftest import ROOT

pytestmark = pytest.mark.slow

CONFIGS = ROOT / "configs" / "zenoh"
ROBOTS = ["r1", "r2"]


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """`fieldloc certs` for r1, r2 and a stranger's CA; one home folder per identity holding its certs/ (as the
    configs expect beside the process), the service's also users.txt and the access-control configs."""
    root = tmp_path_factory.mktemp("site")
    make_certs(root / "certs", ROBOTS)
    make_certs(root / "other", ["r1"])
    for name, certs in [(SERVICE, "certs"), *((r, "certs") for r in ROBOTS), (VIEWER, "certs"), ("stranger", "other")]:
        (root / name).mkdir()
        (root / name / "certs").symlink_to(root / certs / (name if certs == "certs" else "r1"))
    (root / "forger" / "certs").mkdir(parents=True)  # trusts the site's CA, shows a certificate of another CA
    (root / "forger" / "certs" / "ca.pem").symlink_to(root / "certs" / "ca.pem")
    for f in ("cert.pem", "key.pem"):
        (root / "forger" / "certs" / f).symlink_to(root / "other" / "r1" / f)
    (root / SERVICE / "users.txt").write_text("".join(f"{n}:{n}-secret\n" for n in (SERVICE, *ROBOTS, VIEWER)))
    (root / SERVICE / "acl-mtls.json5").write_text(acl_config(ROBOTS))
    (root / SERVICE / "acl-usrpwd.json5").write_text(acl_config(ROBOTS, CONFIGS / "router-usrpwd.json5"))
    return root


@contextmanager
def at_home(site, name):
    """Identity `name`'s home folder (its certs/) as the working directory, as while its session opens."""
    cwd = os.getcwd()
    os.chdir(site / name)
    try:
        yield
    finally:
        os.chdir(cwd)


@contextmanager
def opened(site, name, config, mode=None, listen=(), connect=(), usrpwd=None):
    """A Zenoh session of identity `name`."""
    with at_home(site, name):
        zconfig = zenoh_config(mode, listen, connect, config)
        if usrpwd:
            zconfig.insert_json5("transport/auth/usrpwd", json.dumps({"user": usrpwd[0], "password": usrpwd[1]}))
        session = open_session(zconfig)
    with session:
        yield session


def endpoint(protocol: str) -> str:
    return f"{protocol}/127.0.0.1:{free_port()}"


def refused(site, name, config, connect, **kw) -> str:
    """The ZENOH_OPEN message of a client session that must not open."""
    with pytest.raises(FieldlocError) as e:
        with opened(site, name, config, connect=connect, **kw):
            pass
    assert e.value.code == "ZENOH_OPEN"
    return e.value.message


class Inbox:
    """What a session's subscribers received, as (receiver, key, sender) with the sender the payload."""

    def __init__(self):
        self.got: set[tuple[str, str, str]] = set()

    def subscribe(self, session, name, *keys):
        for k in keys:
            session.declare_subscriber(k, lambda s, n=name: self.got.add((n, str(s.key_expr),
                                                                          s.payload.to_bytes().decode())))

    def settle(self, puts, expected, timeout=10.0):
        """Put every (session, sender, key) until `expected` arrived (routes up), once more, then wait 0.5 s."""
        end = time.monotonic() + timeout
        while not expected <= self.got and time.monotonic() < end:
            for session, sender, k in puts:
                session.put(k, sender)
            time.sleep(0.2)
        for session, sender, k in puts:
            session.put(k, sender)
        time.sleep(0.5)
        return {g for g in self.got if g[0] != g[2]}  # what crossed the router (not a session's own puts)


def routed(router, robot_session, robot, other, timeout=10.0):
    """A sample a robot puts on its own scan reaches the router's `fieldloc/*/scan` subscriber; on another
    robot's, it does not."""
    inbox = Inbox()
    inbox.subscribe(router, "router", "fieldloc/*/scan")
    own = ("router", f"fieldloc/{robot}/scan", robot)
    puts = [(robot_session, robot, f"fieldloc/{robot}/scan"), (robot_session, robot, f"fieldloc/{other}/scan")]
    return inbox.settle(puts, {own}, timeout)


def test_tls_router_admits_a_client_that_trusts_the_site_ca_only(site):
    e = endpoint("tls")
    with opened(site, SERVICE, CONFIGS / "router-tls.json5", listen=[e]) as router:
        with opened(site, "r1", CONFIGS / "client-tls.json5", connect=[e]) as r1:
            assert ("router", "fieldloc/r1/scan", "r1") in routed(router, r1, "r1", "r2")
        # the stranger's CA is not the site's: the router's certificate does not verify
        refused(site, "stranger", CONFIGS / "client-tls.json5", [e])
        refused(site, "r1", CONFIGS / "client.json5", [e.replace("tls/", "tcp/")])  # no TLS at all


def test_mutual_tls_refuses_a_client_without_a_site_certificate(site):
    e = endpoint("tls")
    with opened(site, SERVICE, CONFIGS / "router-mtls.json5", listen=[e]) as router:
        with opened(site, "r1", CONFIGS / "client-mtls.json5", connect=[e]) as r1:
            assert ("router", "fieldloc/r1/scan", "r1") in routed(router, r1, "r1", "r2")
        refused(site, "r1", CONFIGS / "client-tls.json5", [e])  # trusts the router, shows no certificate
        refused(site, "forger", CONFIGS / "client-mtls.json5", [e])  # a certificate of another CA


def test_user_password_refuses_a_wrong_or_missing_password_and_a_peer_opens_alone(site):
    e = endpoint("tcp")
    with opened(site, SERVICE, CONFIGS / "router-usrpwd.json5", listen=[e]) as router:
        with opened(site, "r1", CONFIGS / "client.json5", connect=[e], usrpwd=("r1", "r1-secret")) as r1:
            assert ("router", "fieldloc/r1/scan", "r1") in routed(router, r1, "r1", "r2")
        refused(site, "r1", CONFIGS / "client.json5", [e], usrpwd=("r1", "wrong"))
        refused(site, "r1", CONFIGS / "client.json5", [e], usrpwd=("r2", "r1-secret"))
        refused(site, "r1", CONFIGS / "client.json5", [e])
        # why robots are clients: a peer whose authentication fails opens anyway, and nothing gets through
        with opened(site, "r1", CONFIGS / "peer.json5", listen=[endpoint("tcp")], connect=[e],
                    usrpwd=("r1", "wrong")) as peer:
            assert routed(router, peer, "r1", "r2", timeout=1.0) == set()


def test_access_control_by_certificate_every_rule_both_ways(site):
    """The site of `fieldloc router`: a router with the ACL; the service, r1, r2 and the viewer its mTLS clients."""
    e = endpoint("tls")
    client = CONFIGS / "client-mtls.json5"
    with ExitStack() as stack:
        stack.enter_context(opened(site, SERVICE, site / SERVICE / "acl-mtls.json5", listen=[e]))
        svc, r1, r2, viewer = (stack.enter_context(opened(site, n, client, connect=[e]))
                               for n in (SERVICE, "r1", "r2", VIEWER))
        inbox = Inbox()
        inbox.subscribe(svc, SERVICE, "fieldloc/*/scan", "fieldloc/*/landmarks", "fieldloc/*/initialpose")
        inbox.subscribe(r1, "r1", "fieldloc/r1/pose", "fieldloc/r1/status",  # allowed
                        "fieldloc/r2/pose", "fieldloc/r2/status", "fieldloc/r1/scan", "fieldloc/r1/debug/scan")
        inbox.subscribe(r2, "r2", "fieldloc/*/pose", "fieldloc/*/status")  # wider than its keys: receives nothing
        inbox.subscribe(viewer, VIEWER, "fieldloc/*/pose", "fieldloc/*/status", "fieldloc/*/debug/scan",
                        "fieldloc/*/landmarks", "fieldloc/*/scan", "fieldloc/*/initialpose")
        inputs = [f"fieldloc/{r}/{t}" for r in ROBOTS for t in ("scan", "landmarks", "initialpose")]
        outputs = [f"fieldloc/{r}/{t}" for r in ROBOTS for t in ("pose", "status", "debug/scan")]
        puts = ([(r1, "r1", k) for k in inputs + ["fieldloc/r1/pose", "fieldloc/r1/status"]]
                + [(svc, SERVICE, k) for k in outputs] + [(viewer, VIEWER, "fieldloc/r1/scan"),
                                                          (viewer, VIEWER, "fieldloc/r2/pose")])
        expected = ({(SERVICE, f"fieldloc/r1/{t}", "r1") for t in ("scan", "landmarks", "initialpose")}
                    | {("r1", f"fieldloc/r1/{t}", SERVICE) for t in ("pose", "status")}
                    | {(VIEWER, k, SERVICE) for k in outputs} | {(VIEWER, "fieldloc/r1/landmarks", "r1")})
        # r1 puts on r2's inputs, on its own pose and status, the viewer puts: none arrives; r1 gets no r2 pose, no
        # scan (its own included) and no debug scan; r2's wide subscribers get nothing; the viewer no scan
        assert inbox.settle(puts, expected) == expected

        # queries: the service's queryables answer what each identity may ask; a robot's queryable is not reached
        for k in ("fieldloc/map/info", "fieldloc/map/cloud", "fieldloc/robots", "fieldloc/*/state",
                  "fieldloc/*/relocalize"):
            svc.declare_queryable(k, lambda q: q.reply(q.key_expr, SERVICE))
        r2.declare_queryable("fieldloc/map/cloud", lambda q: q.reply(q.key_expr, "r2"))  # a robot posing as the service
        asks = {(r1, "r1"): {"fieldloc/map/info": True, "fieldloc/r1/state": True, "fieldloc/r1/relocalize": True,
                             "fieldloc/r2/state": False, "fieldloc/r2/relocalize": False,
                             "fieldloc/map/cloud": False, "fieldloc/robots": False},
                (viewer, VIEWER): {"fieldloc/map/info": True, "fieldloc/map/cloud": True, "fieldloc/r1/state": False,
                                   "fieldloc/r1/relocalize": False}}
        time.sleep(0.5)  # the queryables' declarations reach the router
        pending = {(who, k): session.get(k, timeout=1.5) for (session, who), keys in asks.items() for k in keys}
        answers = {q: sorted(r.ok.payload.to_bytes().decode() for r in replies if r.ok is not None)
                   for q, replies in pending.items()}
        assert answers == {(who, k): [SERVICE] if allowed else [] for (_, who), keys in asks.items()
                           for k, allowed in keys.items()}


def test_the_client_library_under_access_control_uses_only_its_robots_keys(site):
    """Client(robot="r1") with client-mtls.json5 finds the service, and its scans reach it; a Client without
    robot= (subscribed to fieldloc/*/pose) as r2 gets no pose, while the same as the viewer gets r2's poses."""
    e = endpoint("tls")
    config = CONFIGS / "client-mtls.json5"
    with ExitStack() as stack:
        stack.enter_context(opened(site, SERVICE, site / SERVICE / "acl-mtls.json5", listen=[e]))
        svc = stack.enter_context(opened(site, SERVICE, config, connect=[e]))
        svc.declare_queryable("fieldloc/map/info", lambda q: q.reply(q.key_expr, json.dumps({"points": 1})))
        scans = []
        svc.declare_subscriber("fieldloc/*/scan", lambda s: scans.append(str(s.key_expr)))
        with at_home(site, "r1"):
            r1 = stack.enter_context(Client([e], robot="r1", zenoh_config_file=str(config)))
        wide = {}
        for name in ("r2", VIEWER):
            with at_home(site, name):
                wide[name] = stack.enter_context(Client([e], zenoh_config_file=str(config)))
        assert r1.wait_for_service(5.0) == {"points": 1}
        poses = {name: [] for name in wide}
        for name, client in wide.items():
            client.on_pose(lambda p, n=name: poses[n].append(p.robot))
        end = time.monotonic() + 10
        while not (scans and poses[VIEWER]) and time.monotonic() < end:
            r1.publish_scan(np.zeros((4, 3), np.float32), 1.0)
            svc.put("fieldloc/r2/pose", encode_pose(np.eye(4), np.eye(6), 1.0))
            time.sleep(0.2)
        time.sleep(0.5)
        assert set(scans) == {"fieldloc/r1/scan"} and set(poses[VIEWER]) == {"r2"} and poses["r2"] == []
        n = len(scans)  # the publisher knows of the service's subscriber (r1:routes): every put arrives
        for k in range(5):
            r1.publish_scan(np.zeros((4, 3), np.float32), 2.0 + k)
            time.sleep(0.1)
        time.sleep(0.5)
        assert len(scans) == n + 5


def test_access_control_by_username_with_the_service_as_the_router(site):
    """`fieldloc serve --mode router` with the ACL: the service's own declarations are the router's, which the ACL
    does not filter; robots by username."""
    e = endpoint("tcp")
    client = CONFIGS / "client.json5"
    with opened(site, SERVICE, site / SERVICE / "acl-usrpwd.json5", listen=[e]) as router, \
            opened(site, "r1", client, connect=[e], usrpwd=("r1", "r1-secret")) as r1, \
            opened(site, VIEWER, client, connect=[e], usrpwd=(VIEWER, "viewer-secret")) as viewer:
        inbox = Inbox()
        inbox.subscribe(router, SERVICE, "fieldloc/*/scan")
        inbox.subscribe(r1, "r1", "fieldloc/r1/pose", "fieldloc/r2/pose")
        inbox.subscribe(viewer, VIEWER, "fieldloc/*/pose")
        expected = {(SERVICE, "fieldloc/r1/scan", "r1"), ("r1", "fieldloc/r1/pose", SERVICE),
                    (VIEWER, "fieldloc/r1/pose", SERVICE), (VIEWER, "fieldloc/r2/pose", SERVICE)}
        puts = [(r1, "r1", "fieldloc/r1/scan"), (r1, "r1", "fieldloc/r2/scan"), (viewer, VIEWER, "fieldloc/r1/scan"),
                (router, SERVICE, "fieldloc/r1/pose"), (router, SERVICE, "fieldloc/r2/pose")]
        assert inbox.settle(puts, expected) == expected


def test_acl_config_is_default_deny_and_names_every_identity():
    section = access_control(ROBOTS)
    assert section["enabled"] and section["default_permission"] == "deny"
    assert {p["id"] for p in section["policies"]} == {SERVICE, *ROBOTS, VIEWER}
    assert all(rule["permission"] == "allow" for rule in section["rules"])
    r1_keys = {k for rule in section["rules"] if rule["id"].startswith("r1:") and rule["id"] != "r1:routes"
               for k in rule["key_exprs"]}
    assert not any("/r2/" in k or "*" in k for k in r1_keys)
    routes = next(rule for rule in section["rules"] if rule["id"] == "r1:routes")  # only learns what the service
    assert routes["messages"] == ["declare_subscriber"] and routes["flows"] == ["egress"]  # subscribes to


def cli(capsys, *args) -> tuple[int, str, str]:
    """`fieldloc args...` in this process: (exit status, stdout, stderr)."""
    argv = sys.argv
    sys.argv = ["fieldloc", *map(str, args)]
    try:
        main()
        status = 0
    except SystemExit as e:
        status = e.code or 0
    finally:
        sys.argv = argv
    out = capsys.readouterr()
    return status, out.out, out.err


def test_certs_and_acl_commands_write_their_files_and_refuse_bad_input_in_one_line(tmp_path, capsys):
    status, out, _ = cli(capsys, "certs", tmp_path / "c", "--robots", "r1,r2")
    assert status == 0 and "service, r1, r2, viewer" in out
    assert sorted(p.name for p in (tmp_path / "c" / "r2").iterdir()) == ["ca.pem", "cert.pem", "key.pem"]
    assert (tmp_path / "c" / "r2" / "key.pem").stat().st_mode & 0o077 == 0
    status, out, _ = cli(capsys, "acl", "--robots", "r1,r2", "-o", tmp_path / "acl.json5")
    loaded = zenoh.Config.from_file(str(tmp_path / "acl.json5"))
    expected = zenoh.Config()
    expected.insert_json5("access_control", json.dumps(access_control(ROBOTS)))
    assert loaded.get_json("access_control") == expected.get_json("access_control")
    assert json.loads(loaded.get_json("transport/link/tls/enable_mtls")) is True  # router-mtls.json5 underneath
    written = json.loads((tmp_path / "acl.json5").read_text())  # what the base sets, none of zenoh's defaults
    assert set(written) == {"mode", "listen", "scouting", "transport", "access_control"}
    assert written["transport"] == {"link": {"protocols": ["tls"], "tls": {
        "root_ca_certificate": "certs/ca.pem", "listen_certificate": "certs/cert.pem",
        "listen_private_key": "certs/key.pem", "enable_mtls": True}}}
    for args, code in [(("certs", tmp_path / "c", "--robots", "r1"), "CERTS_DIR_NOT_EMPTY"),
                       (("certs", tmp_path / "acl.json5", "--robots", "r1"), "CERTS_DIR_NOT_EMPTY"),
                       (("certs", tmp_path / "d", "--robots", "r1,map"), "ROBOT_ID_INVALID"),
                       (("certs", tmp_path / "d", "--robots", "r1,r1"), "ROBOT_ID_INVALID"),
                       (("certs", tmp_path / "d", "--robots", "viewer"), "ROBOT_ID_INVALID"),
                       (("acl", "--robots", "r/1"), "ROBOT_ID_INVALID"),
                       (("acl", "--robots", ""), "ROBOT_ID_INVALID"),
                       (("acl", "--robots", "r1", "--zenoh-config", tmp_path / "missing.json5"), "ZENOH_CONFIG")]:
        status, out, err = cli(capsys, *args)
        assert status == 2 and err.startswith(f"fieldloc: error: {code}: ") and err.count("\n") == 1, (args, err)
    assert not (tmp_path / "d").exists()
