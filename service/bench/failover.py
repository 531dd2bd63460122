"""`fieldloc bench-service --failover`: a `fieldloc router` and K `fieldloc serve --cluster` instances as processes,
robots streaming through the router as Zenoh clients. A 4th instance joins and leaves again (the robots it moves),
then one of the K is SIGKILLed: how many robots move, how long until its robots are TRACKING again on the others,
the scans lost, and the poses published as TRACKING more than 1 m or 5 deg off the truth."""

import signal
import threading
import time
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.matching.se3 import pose_error
from fieldloc.matching.states import State
from fieldloc.service.bench.children import Child
from fieldloc.service.transport.client import Client
from fieldloc.service.transport.codecs import decode_json
from fieldloc.service.transport.contract import Input
from fieldloc.service.transport.replay import Recorder, replay
from fieldloc.service.transport.session import free_port, open_session, zenoh_config

CLUSTER = "bench"


def start_instance(map_file: Path, endpoint: str, config_file: Path | None) -> tuple[str, Child]:
    args = ["serve", "--map", str(map_file), "--cluster", CLUSTER, "--connect", endpoint]
    proc = Child(args + (["--config", str(config_file)] if config_file else []), name="fieldloc-failover")
    line = proc.wait_for(f"cluster {CLUSTER} as instance")
    return line.split("as instance ")[1].split()[0], proc


def owners(session, prefix: str) -> tuple[dict[str, str], set[str]]:
    """(robot -> instance, the members every instance sees) from the instances' info replies."""
    out, members = {}, set()
    for reply in session.get(f"{prefix}/cluster/{CLUSTER}/*/*", timeout=2.0):
        if reply.ok is not None:
            info = decode_json(reply.ok.payload.to_bytes(), Code.REPLY_INVALID, "cluster info")
            out.update({r: info["instance"] for r in info["owned"]})
            members.add(tuple(info["members"]))
    return out, members


def settled(session, prefix: str, live: set[str], robots: list[str], timeout: float = 30.0) -> dict[str, str]:
    """Wait until every live instance sees exactly `live` and every robot has one of them as its owner."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        out, members = owners(session, prefix)
        if members == {tuple(sorted(live))} and set(out) == set(robots) and set(out.values()) <= live:
            return out
        time.sleep(0.1)
    raise FieldlocError(Code.CLUSTER_UNSETTLED, f"cluster {CLUSTER}: instances {sorted(live)} did not agree on "
                                                f"{len(robots)} robots within {timeout:g} s")


def _until(stop: threading.Event, items: Iterable):
    for item in items:
        if stop.is_set():
            return
        yield item


def _robots(endpoint: str, prefix: str, names: list[str], T0: np.ndarray) -> tuple[list, list, list]:
    """A client and recorder per robot, each started from T0 (its initial pose answered), and the list their
    statuses go to as they come: (monotonic s received, status)."""
    clients = [Client(endpoint, robot=n, prefix=prefix) for n in names]
    recorders = [Recorder(c) for c in clients]
    statuses: list[tuple[float, dict]] = []
    for c in clients:
        c.on_status(lambda s: statuses.append((time.monotonic(), s)))
    for n, c, r in zip(names, clients, recorders):
        r.start(c, n, T0, timeout=30.0)
    return clients, recorders, statuses


def _join_and_leave(map_file: Path, endpoint: str, config_file: Path | None, session, prefix: str, live: set[str],
                    names: list[str], before: dict[str, str], echo: Callable) -> tuple[dict[str, str], int, int]:
    """A new instance joins (the youngest), then leaves (SIGTERM): (the owners after, the robots moved by the join,
    by the leave)."""
    iid, joiner = start_instance(map_file, endpoint, config_file)
    after_join = settled(session, prefix, live | {iid}, names)
    join_moved = sum(before[r] != after_join[r] for r in names)
    echo(f"failover: instance {iid} joined: {join_moved} of {len(names)} robots moved to it")
    joiner.stop()
    back = settled(session, prefix, live, names)
    return back, join_moved, sum(after_join[r] != back[r] for r in names)


def run_failover(map_file: Path, streams: list[Iterable], T0: np.ndarray, prefix: str, config_file: Path | None,
                 instances: int = 3, rate: float = 10.0, echo: Callable = print, stream_on: float = 10.0) -> dict:
    """The failover run (module docstring) over `streams` (per robot, endless: (index, points, stamp, T_gt)): 2 s
    in, an instance joins, then leaves (SIGTERM); 2 s later the instance with the most robots is SIGKILLed; the
    robots stream on for `stream_on` s after the others agree on the new owners. Returns the `failover` JSON."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = Child(["router", "--listen", endpoint], name="fieldloc-failover")
    router.wait_for("listening on")
    procs: dict[str, Child] = {}
    names = [f"fail{k}" for k in range(len(streams))]
    stop = threading.Event()
    try:
        for _ in range(instances):
            iid, proc = start_instance(map_file, endpoint, config_file)
            procs[iid] = proc
        echo(f"failover: router on {endpoint}, {instances} instances of cluster {CLUSTER}: {', '.join(procs)}")
        session = open_session(zenoh_config("client", connect=[endpoint]))
        clients, recorders, statuses = _robots(endpoint, prefix, names, T0)
        live = set(procs)
        before = settled(session, prefix, live, names)
        threads = [threading.Thread(target=replay, args=(c, n, _until(stop, s), rate, r))
                   for c, n, s, r in zip(clients, names, streams, recorders)]
        t0 = time.monotonic()
        for t in threads:
            t.start()

        time.sleep(2.0)
        back, join_moved, leave_moved = _join_and_leave(map_file, endpoint, config_file, session, prefix, live,
                                                        names, before, echo)

        time.sleep(2.0)
        counts = {i: list(back.values()).count(i) for i in live}
        killed = max(sorted(live), key=lambda i: counts[i])
        procs[killed].proc.send_signal(signal.SIGKILL)
        t_kill = time.monotonic()
        procs[killed].proc.wait()
        live.discard(killed)
        echo(f"failover: SIGKILL instance {killed} ({counts[killed]} robots) at {t_kill - t0:.1f} s")
        after_kill = settled(session, prefix, live, names)
        time.sleep(stream_on)
        stop.set()
        for t in threads:
            t.join()
        seconds = time.monotonic() - t0
        for n, r in zip(names, recorders):
            r.settle({n: r.statuses[n]}, idle=3.0)
        session.close()
        for c in clients:
            c.close()
    finally:
        stop.set()
        for proc in procs.values():
            proc.stop()
        router.stop()

    return {"instances": instances, "robots": len(names), "rate_hz": rate, "seconds": round(seconds, 1),
            **_kill_figures(names, back, after_kill, killed, t_kill, statuses, recorders,
                            {"join_moved": join_moved, "leave_moved": leave_moved})}


def _kill_figures(names: list[str], back: dict[str, str], after_kill: dict[str, str], killed: str, t_kill: float,
                  statuses: list[tuple[float, dict]], recorders: list[Recorder], moves: dict) -> dict:
    """The failover JSON's figures of the kill, from the owners before (`back`) and after it, every status received
    and every scan sent (`moves`, the join's and leave's, go in their place among them)."""
    dead = [r for r in names if back[r] == killed]
    resumed = {}
    for t, s in statuses:
        if (t > t_kill and s["robot"] in dead and s["robot"] not in resumed and s["input"] == Input.SCAN
                and s["state"] == State.TRACKING and s.get("instance") != killed):
            resumed[s["robot"]] = t - t_kill
    answers = [a for r in recorders for a in r.answers.values()]
    lost = 0
    for n in names:
        sent = sorted((a for a in answers if a.robot == n), key=lambda a: a.stamp)
        answered = [a.pose is not None or a.status is not None for a in sent]
        # sent before the kill, answered by nobody, no later scan of the robot answered (else the latest-only slot
        # dropped it as stale); at most 2 a robot, the slot's scan and the one in the worker's hands
        lost += min(2, sum(1 for k, (a, ok) in enumerate(zip(sent, answered))
                           if a.sent < t_kill and not ok and not any(answered[k + 1:])))
    errors = [pose_error(a.T_gt, a.pose.T_map_base) for a in answers if a.pose is not None and a.status is not None
              and a.status["state"] == State.TRACKING and a.T_gt is not None]
    false_tracking = sum(1 for meters, degrees in errors if meters > 1.0 or degrees > 5.0)
    return {"robots_moved": sum(back[r] != after_kill[r] for r in names), "killed_robots": len(dead),
            "resume_s": max(resumed.values()) if len(resumed) == len(dead) else None,
            "resume_s_per_robot": [round(v, 3) for v in sorted(resumed.values())],
            "poses_lost": lost, "false_tracking": false_tracking, **moves,
            "scans_sent": len(answers), "poses": sum(a.pose is not None for a in answers),
            "unanswered_before_kill": sum(1 for a in answers if a.sent < t_kill and a.pose is None and a.status is None)}
