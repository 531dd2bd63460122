"""`fieldloc acl`: the Zenoh access-control config (default deny) that lets each robot use only its own keys, the
service do what it needs and a viewer read; merged into a router config (configs/zenoh/router-mtls.json5 by
default) and written as one file for `fieldloc serve --mode router` or `fieldloc router`."""

import json
from importlib.resources import files
from pathlib import Path
from typing import Sequence

import zenoh

from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.service.transport.certs import SERVICE, VIEWER
from fieldloc.service.transport.contract import Input

INPUTS = (Input.SCAN, Input.LANDMARKS, Input.INITIALPOSE)
ALL_MESSAGES = ["put", "delete", "declare_subscriber", "declare_queryable", "query", "reply",
                "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]


def _rule(rule_id: str, messages: list[str], flow: str, keys: list[str]) -> dict:
    return {"id": rule_id, "permission": "allow", "messages": messages, "flows": [flow], "key_exprs": keys}


def _receive(rule_id: str, keys: list[str]) -> list[dict]:
    """Subscribe to `keys` (the declaration comes in) and be sent their samples (they go out), nothing else."""
    return [_rule(f"{rule_id}:subscribe", ["declare_subscriber"], "ingress", keys),
            _rule(f"{rule_id}:deliver", ["put", "delete"], "egress", keys)]


def _query(rule_id: str, keys: list[str]) -> list[dict]:
    """Query `keys` (the query comes in) and be sent the replies (they go out)."""
    return [_rule(f"{rule_id}:query", ["query"], "ingress", keys), _rule(f"{rule_id}:reply", ["reply"], "egress", keys)]


def access_control(robots: Sequence[str], prefix: str = "fieldloc") -> dict:
    """The `access_control` section: subjects by certificate common name or username (`service`, each robot,
    `viewer`; ids joined with ":", which no robot id holds); one policy each, anything not allowed denied."""
    rules, policies = [], []
    for r in robots:
        inputs = [f"{prefix}/{r}/{t}" for t in INPUTS]
        # a client's publisher sends only while it knows of a matching subscriber (write-side filtering): the
        # service's subscriptions to every robot's inputs (<prefix>/*/scan, ...) must be declared to it, or every
        # put of a declared publisher after the first is dropped at the robot
        own = [_rule(f"{r}:put", ["put"], "ingress", inputs),
               _rule(f"{r}:routes", ["declare_subscriber"], "egress", [f"{prefix}/*/{t}" for t in INPUTS]),
               *_receive(r, [f"{prefix}/{r}/pose", f"{prefix}/{r}/status"]),
               *_query(r, [f"{prefix}/map/info", f"{prefix}/{r}/state", f"{prefix}/{r}/relocalize"])]
        rules += own
        policies.append((r, own))
    service = [_rule(f"{SERVICE}:{flow}", ALL_MESSAGES, flow, [f"{prefix}/**"]) for flow in ("ingress", "egress")]
    viewer = [*_receive(VIEWER, [f"{prefix}/*/{t}" for t in ("pose", "status", "debug/scan", "landmarks")]),
              *_query(VIEWER, [f"{prefix}/map/*"])]
    rules += service + viewer
    policies += [(SERVICE, service), (VIEWER, viewer)]
    subjects = [s for name, _ in policies for s in ({"id": f"{name}:cn", "cert_common_names": [name]},
                                                     {"id": f"{name}:user", "usernames": [name]})]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": [{"id": name, "rules": [rule["id"] for rule in own], "subjects": [f"{name}:cn", f"{name}:user"]}
                         for name, own in policies]}


def _changed(value, default):
    """What of a config (section) differs from zenoh's default: the leaves it sets, no section of defaults."""
    if isinstance(value, dict) and isinstance(default, dict):
        return {k: _changed(v, default.get(k)) for k, v in value.items() if v != default.get(k)}
    return value


def acl_config(robots: Sequence[str], base: str | Path | None = None, prefix: str = "fieldloc") -> str:
    """The JSON of the router config `base` (default configs/zenoh/router-mtls.json5; what it sets, nothing of
    zenoh's defaults) with the access-control section of `robots`."""
    path = Path(base) if base else files("fieldloc.configs") / "zenoh" / "router-mtls.json5"
    section = access_control(robots, prefix)
    try:
        config = zenoh.Config.from_file(str(path))
        config.insert_json5("access_control", json.dumps(section))  # zenoh checks it
    except zenoh.ZError as e:
        raise FieldlocError(Code.ZENOH_CONFIG, f"{path}: {e}") from None
    return json.dumps({**_changed(json.loads(str(config)), json.loads(str(zenoh.Config()))), "access_control": section},
                      indent=2) + "\n"
