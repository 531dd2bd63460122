"""The soak run of `fieldloc bench-reliability`: robots streaming at 10 Hz to `fieldloc serve` for minutes; the
service's memory (its process and its tracker processes, resident) from the end of the warm-up (the first minute,
or the first third of a shorter run: tracks, local maps and allocator pools filled) to the end, the scans dropped
and the latency percentiles."""

import time
from pathlib import Path
from typing import Callable

import numpy as np

from fieldloc.service.bench.restarts import Fleet
from fieldloc.service.bench.service import ServiceProcess


def resident_mb(pid: int) -> float:
    """Resident memory (MB) of a process and its children, from /proc."""
    total = 0
    for p in [str(pid), *Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]:
        status = Path(f"/proc/{p}/status").read_text()
        total += int(next(line.split()[1] for line in status.splitlines() if line.startswith("VmRSS:")))
    return total / 1024


def run_soak(map_file: Path, ds, config_file: Path | None, minutes: float, robots: int = 6, rate: float = 10.0,
             echo: Callable = print) -> dict:
    """`robots` robots at `rate` Hz for `minutes`: `{"minutes", "robots", "memory_growth", "dropped_fraction",
    "p99_ms", ...}`; `crashed` when the service exited meanwhile."""
    service = ServiceProcess(map_file, config_file, "fieldloc")
    fleet = Fleet(service.endpoint, ds, [f"soak{k}" for k in range(robots)], rate)
    seconds = 60.0 * minutes
    try:
        fleet.start()
        t0 = time.monotonic()
        time.sleep(min(60.0, seconds / 3))
        t_base = time.monotonic()
        base = resident_mb(service.proc.pid)
        samples = [base]
        while time.monotonic() < t0 + seconds and service.proc.poll() is None:
            time.sleep(min(10.0, max(0.0, t0 + seconds - time.monotonic())))
            if service.proc.poll() is None:
                samples.append(resident_mb(service.proc.pid))
        crashed = service.proc.poll() is not None
    finally:
        fleet.stop()
        code = service.stop()
    last = {r: fleet.statuses[r][-1][1] for r in fleet.robots if fleet.statuses[r]}
    received = sum(s["scans_received"] for s in last.values())
    dropped = sum(s["scans_dropped"] for s in last.values())
    latency = fleet.latencies_ms(after=t_base)
    pct = lambda q: float(np.percentile(latency, q)) if latency else None  # noqa: E731
    result = {"minutes": minutes, "robots": robots, "rate_hz": rate, "memory_growth": samples[-1] / base - 1.0,
              "memory_mb": [round(v, 1) for v in samples], "dropped_fraction": dropped / received if received else None,
              "scans_sent": sum(map(len, fleet.sent.values())), "scans_received": received, "p50_ms": pct(50), "p99_ms": pct(99), "crashed": crashed,
              "exit_code": code, "false_tracking": fleet.false_tracking()}
    echo(f"soak: {robots} robots at {rate:g} Hz for {minutes:g} min: memory {base:.0f} -> {samples[-1]:.0f} MB "
         f"({result['memory_growth']:+.1%}), {dropped} of {received} scans dropped, p99 {pct(99) or 0:.0f} ms"
         + (", THE SERVICE DIED" if crashed else ""))
    return result
