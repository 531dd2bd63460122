"""The restart and router-restart runs of `fieldloc bench-reliability`, with robots streaming at 10 Hz throughout
(each its own Zenoh client, driving the simulated street back and forth):
- restart: `fieldloc serve` (state_dir on) SIGKILLed and started again: how long after the restarted service's
  first status every robot is TRACKING again (start-up itself reported apart), and how many poses the robots got
  before the kill that their trajectory logs lack; then one tracker process SIGKILLed, the same.
- router_restart: the service and the robots are clients of a `fieldloc router`, which is SIGKILLed and started
  again on its port: how long until every robot's poses flow again."""

import subprocess
import threading
import time
from pathlib import Path
from typing import Callable

from fieldloc.matching.se3 import pose_error
from fieldloc.matching.states import State
from fieldloc.service.bench.children import Child
from fieldloc.service.bench.service import ServiceProcess, back_and_forth
from fieldloc.service.bench.starvation import FALSE_DEG, FALSE_M
from fieldloc.service.transport.client import Client
from fieldloc.service.transport.contract import Input
from fieldloc.service.transport.journal import read_trajectory
from fieldloc.service.transport.session import free_port


class Fleet:
    """Robots streaming the dataset back and forth at `rate` Hz from their initial poses until stopped; what came
    back, with the monotonic time it arrived."""

    def __init__(self, endpoint: str, ds, robots: list[str], rate: float = 10.0):
        self.ds, self.robots, self.rate = ds, robots, rate
        self.scans = [ds.scan(i) for i in range(len(ds))]  # read once: decoding LAZ per send would load the bench
        self.clients = {r: Client(endpoint, robot=r) for r in robots}
        self.poses = {r: [] for r in robots}  # (arrived, PoseUpdate)
        self.statuses = {r: [] for r in robots}  # (arrived, status)
        self.sent = {r: {} for r in robots}  # stamp -> (scan index, monotonic s sent)
        self._stop = threading.Event()
        for r, c in self.clients.items():
            c.on_pose(lambda p, r=r: self.poses[r].append((time.monotonic(), p)))
            c.on_status(lambda s, r=r: self.statuses[r].append((time.monotonic(), s)))
        self.clients[robots[0]].wait_for_service(timeout=30.0)
        self._threads = [threading.Thread(target=self._stream, args=(k, r), daemon=True) for k, r in enumerate(robots)]

    def start(self) -> None:
        for r, c in self.clients.items():
            c.set_initial_pose(self.ds.poses[0])
        time.sleep(0.5)
        for t in self._threads:
            t.start()

    def _stream(self, k: int, robot: str) -> None:
        time.sleep(k / (self.rate * len(self.robots)))  # phases staggered over one period
        period, due, j = 1.0 / self.rate, time.monotonic(), 0
        cycle = back_and_forth(len(self.ds), 2 * len(self.ds) - 2)
        while not self._stop.is_set():
            index, stamp = cycle[j % len(cycle)], 100.0 + j / self.rate
            self.sent[robot][round(stamp, 6)] = (index, time.monotonic())
            self.clients[robot].publish_scan(self.scans[index], stamp)
            j += 1
            due += period
            time.sleep(max(0.0, due - time.monotonic()))

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join()
        for c in self.clients.values():
            c.close()

    def latencies_ms(self, after: float = 0.0) -> list[float]:
        """Send to pose arrival of every pose sent after monotonic time `after`."""
        out = []
        for r in self.robots:
            for at, p in self.poses[r]:
                _, sent = self.sent[r].get(round(p.stamp, 6), (None, None))
                if sent is not None and sent > after:
                    out.append((at - sent) * 1e3)
        return out

    def tracking_after(self, robot: str, t: float) -> float | None:
        """When the robot's first TRACKING status of a scan arrived after monotonic time t."""
        return next((at for at, s in self.statuses[robot] if at > t and s["input"] == Input.SCAN
                     and s["state"] == State.TRACKING), None)

    def first_status_after(self, t: float) -> float | None:
        return min((at for r in self.robots for at, _ in self.statuses[r] if at > t), default=None)

    def false_tracking(self) -> int:
        """Poses with a TRACKING status more than 1 m or 5 deg off the scan's truth."""
        count = 0
        for r in self.robots:
            tracking = {round(s["stamp"], 6) for _, s in self.statuses[r]
                        if s["input"] == Input.SCAN and s["state"] == State.TRACKING}
            for _, p in self.poses[r]:
                index, _ = self.sent[r].get(round(p.stamp, 6), (None, None))
                if index is not None and round(p.stamp, 6) in tracking:
                    meters, degrees = pose_error(self.ds.poses[index], p.T_map_base)
                    count += meters > FALSE_M or degrees > FALSE_DEG
        return count


def _wait_all_tracking(fleet: Fleet, robots: list[str], t: float, timeout: float) -> dict[str, float | None]:
    end = time.monotonic() + timeout
    while time.monotonic() < end and any(fleet.tracking_after(r, t) is None for r in robots):
        time.sleep(0.05)
    return {r: fleet.tracking_after(r, t) for r in robots}


def tracker_pids(pid: int) -> list[int]:
    """The service's tracker processes (its spawned children other than multiprocessing's resource tracker)."""
    children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    return [int(c) for c in children if b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes()]


def run_restart(map_file: Path, ds, state_dir: Path, config_file: Path, robots: int = 2, stream_s: float = 4.0,
                echo: Callable = print) -> dict:
    """SIGKILL the service while the robots stream, start it again; then SIGKILL one tracker process."""
    names = [f"r{k + 1}" for k in range(robots)]
    service = ServiceProcess(map_file, config_file, "fieldloc")
    fleet = Fleet(service.endpoint, ds, names)
    try:
        fleet.start()
        time.sleep(stream_s)
        t_kill = time.monotonic()
        service.kill()
        received = {r: [p.stamp for at, p in fleet.poses[r] if at < t_kill] for r in names}
        logged = {r: {round(stamp, 6) for stamp, _, _ in read_trajectory(state_dir / f"{r}.tum")} for r in names}
        lost = sum(round(s, 6) not in logged[r] for r in names for s in received[r])
        t_start = time.monotonic()
        service.start()
        startup_s = time.monotonic() - t_start
        # statuses in flight at the kill arrive within milliseconds; a restart takes seconds (the field, the
        # tracker processes' warm-up): what arrives a second after the kill is the restarted service's
        first = fleet.first_status_after(t_kill + 1.0)
        back = _wait_all_tracking(fleet, names, t_kill + 1.0, 30.0)
        resume = [None if at is None or first is None else at - first for at in back.values()]
        echo(f"restart: service up again in {startup_s:.1f} s; robots TRACKING "
             f"{', '.join('never' if v is None else f'{v:.2f} s' for v in resume)} after its first status; "
             f"{lost} of {sum(map(len, received.values()))} poses before the kill missing from the logs")

        pids = tracker_pids(service.proc.pid)
        tracker = {}
        if pids:  # its robots: those whose statuses stop; all are checked for TRACKING again
            time.sleep(2.0)
            t_kill = time.monotonic()
            subprocess.run(["kill", "-KILL", str(pids[0])], check=True)
            back = _wait_all_tracking(fleet, names, t_kill + 0.5, 30.0)
            waits = [None if at is None else at - t_kill for at in back.values()]
            tracker = {"tracker_resume_s": None if None in waits else max(waits)}
            echo(f"restart: a tracker process killed; every robot TRACKING again within "
                 f"{'never' if None in waits else f'{max(waits):.2f} s'}")
        time.sleep(1.0)
        false = fleet.false_tracking()
    finally:
        fleet.stop()
        service.stop()
    return {"resume_s": None if None in resume else max(resume), "poses_lost": lost, "startup_s": startup_s,
            "robots": robots, "poses_before_kill": sum(map(len, received.values())), "false_tracking": false,
            **tracker}


class RouterProcess(Child):
    """`fieldloc router` on `endpoint`; kill() and start() again on the same port."""

    def __init__(self, endpoint: str):
        self.endpoint = endpoint
        super().__init__(["router", "--listen", endpoint], name="fieldloc-router")

    def start(self) -> None:
        super().start()
        self.wait_for("listening on")


def run_router_restart(map_file: Path, ds, config_file: Path | None, robots: int = 2, outage_s: float = 4.0,
                       echo: Callable = print) -> dict:
    """The router SIGKILLed while the robots stream, started again after `outage_s`: seconds from the new router
    listening until every robot has a new pose."""
    names = [f"r{k + 1}" for k in range(robots)]
    router = RouterProcess(f"tcp/127.0.0.1:{free_port()}")
    service = fleet = None
    try:
        service = ServiceProcess(map_file, config_file, "fieldloc", endpoint=router.endpoint,
                                 extra=["--mode", "client", "--connect", router.endpoint], listen=False)
        fleet = Fleet(router.endpoint, ds, names)
        fleet.start()
        time.sleep(3.0)
        router.kill()
        time.sleep(outage_s)
        router.start()
        t0 = time.monotonic()
        end = t0 + 30.0
        while time.monotonic() < end and not all(any(at > t0 for at, _ in fleet.poses[r]) for r in names):
            time.sleep(0.05)
        back = [min((at for at, _ in fleet.poses[r] if at > t0), default=None) for r in names]
        reconnect = None if None in back else max(back) - t0
        echo(f"router restart: poses again {'never' if reconnect is None else f'{reconnect:.2f} s'} after the router "
             f"listened again ({outage_s:g} s outage)")
    finally:
        if fleet is not None:
            fleet.stop()
        if service is not None:
            service.stop()
        router.kill()
    return {"reconnect_s": reconnect, "outage_s": outage_s, "robots": robots}
