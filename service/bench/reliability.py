"""`fieldloc bench-reliability`: the service's security and reliability, each part against a real `fieldloc serve`
on 127.0.0.1 (SPEC.md's JSON): auth (every access rule both ways, mutual TLS and user/password), fuzz (decoders and
a live service), restart (SIGKILL while robots stream, resumed from the checkpoints), starvation (one core kept
busy), router_restart (sessions reconnect) and soak (robots at 10 Hz for minutes, memory growth)."""

import tempfile
from pathlib import Path
from typing import Callable

from fieldloc.service.bench.auth import run_auth
from fieldloc.service.bench.fuzz import fuzz_decoders, fuzz_service
from fieldloc.service.bench.restarts import run_restart, run_router_restart
from fieldloc.service.bench.service import ServiceProcess, simulated_stream
from fieldloc.service.bench.soak import run_soak
from fieldloc.service.bench.starvation import run_starvation
from fieldloc.service.config import Config, config_to_yaml
from fieldloc.service.datasets.kitti import even_scans_map, open_dataset
from fieldloc.service.transport.session import open_session, zenoh_config

PARTS = ("auth", "fuzz", "restart", "starvation", "router_restart", "soak")
SIMULATED_SCANS = 60  # of bench-service's simulated 10 Hz stream (1 m apart at 10 m/s): 6 s, driven back and forth


def run_bench_reliability(keyframes: Path, config: Config, config_file: Path | None, fuzz_inputs: int = 100_000,
                          live_inputs: int = 2_000, soak_minutes: float = 10.0, parts=PARTS,
                          echo: Callable = print) -> dict:
    """The parts named in `parts`, in order; the JSON of SPEC.md (plus detail keys)."""
    result = {}
    with tempfile.TemporaryDirectory(prefix="fieldloc-reliability-") as tmp:
        sim = open_dataset(simulated_stream(SIMULATED_SCANS, progress=False))
        sim_map = even_scans_map(sim, config)
        if "auth" in parts:
            result["auth"] = run_auth(sim_map, sim, echo)
        if "fuzz" in parts:
            decoders = fuzz_decoders(fuzz_inputs, echo)
            # the inputs go one at a time, faster than service.max_scan_rate: off, so every scan is decoded
            unlimited = Path(tmp) / "fuzz.yaml"
            unlimited.write_text(config_to_yaml(config.model_copy(update={"service": config.service.model_copy(
                update={"max_scan_rate": 0.0})})))
            service = ServiceProcess(sim_map, unlimited, config.service.prefix)
            try:
                with open_session(zenoh_config("client", connect=[service.endpoint])) as session:
                    live = fuzz_service(session, config.service.prefix, live_inputs, echo)
            finally:
                code = service.stop()
            result["fuzz"] = {"inputs": decoders["inputs"] + live["inputs"],
                              "crashes": decoders["crashes"] + live["crashes"] + (code != 0),
                              "hangs": decoders["hangs"] + live["hangs"], "retimed": decoders["retimed"],
                              "decoders": decoders,
                              "service": live | {"exit_code": code}}
        if "restart" in parts:
            state = Path(tmp) / "state"
            restart_config = Path(tmp) / "restart.yaml"
            restart_config.write_text(config_to_yaml(config.model_copy(update={"service": config.service.model_copy(
                update={"state_dir": str(state)})})))
            result["restart"] = run_restart(sim_map, sim, state, restart_config, echo=echo)
        if "starvation" in parts:
            result["starvation"] = run_starvation(keyframes, config, config_file, echo=echo)
        if "router_restart" in parts:
            result["router_restart"] = run_router_restart(sim_map, sim, config_file, echo=echo)
        if "soak" in parts:
            result["soak"] = run_soak(sim_map, sim, config_file, soak_minutes, echo=echo)
    return result


def format_table(result: dict) -> str:
    """One line per part that ran (the report's sentences)."""
    from fieldloc.service.bench.report import reliability_lines

    return "\n".join(reliability_lines(result))
