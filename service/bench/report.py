"""`fieldloc report`: docs/benchmarks.md (and the README's results table) generated from bench JSON files, so that
no figure in them is typed by hand; and the provenance (command, machine) every bench JSON carries."""

import json
import os
import platform
import shlex
import sys
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.service.bench.report_sections import (
    PROTOCOL,
    MatchingRuns,
    dataset_label,
    global_section,
    landmarks_section,
    machine_line,
    matching_section,
    num,
    p2_ate,
    pct,
    reliability_lines,
    reliability_section,
    service_section,
)

PACKAGES = ("numba", "open3d-cpu", "open3d", "kiss-icp", "gtsam", "eclipse-zenoh", "small_gicp")
README_BEGIN, README_END = "<!-- results: begin (fieldloc report) -->", "<!-- results: end -->"
README_METHODS = ("fieldloc", "open3d_icp", "small_vgicp")
METHOD_NAMES = {"fieldloc": "fieldloc", "open3d_icp": "Open3D ICP", "open3d_gicp": "Open3D GICP",
                "small_gicp": "small_gicp GICP", "small_vgicp": "small_gicp VGICP"}


def machine() -> dict:
    """The machine a bench ran on: cores, memory, OS, Python and the versions of the packages that set its speed."""
    os_name = platform.platform()
    try:
        fields = dict(line.split("=", 1) for line in Path("/etc/os-release").read_text().splitlines() if "=" in line)
        os_name = fields.get("PRETTY_NAME", os_name).strip('"')
    except OSError:
        pass
    packages = {}
    for name in PACKAGES:
        try:
            packages[name] = version(name)
        except PackageNotFoundError:
            pass
    memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") if hasattr(os, "sysconf") else 0
    return {"cores": os.cpu_count(), "memory_gib": round(memory / 2**30), "os": os_name,
            "python": platform.python_version(), "packages": packages}


def provenance() -> dict:
    """{"command": the fieldloc command line as typed, "machine": machine()}, put at the top of every bench JSON."""
    return {"command": "fieldloc " + shlex.join(sys.argv[1:]), "machine": machine()}


def _load(path: Path) -> dict:
    try:
        result = json.loads(Path(path).read_text())
    except OSError as e:
        raise FieldlocError(Code.REPORT_INVALID, f"{path}: cannot read ({e.strerror})") from None
    except (ValueError, UnicodeDecodeError) as e:
        raise FieldlocError(Code.REPORT_INVALID, f"{path}: not JSON ({e})") from None
    if not isinstance(result, dict) or "command" not in result or "machine" not in result:
        raise FieldlocError(Code.REPORT_INVALID, f"{path}: not a bench JSON with its command and machine (written by "
                                                 "fieldloc bench, bench-landmarks or bench-service --json)")
    return result


def _kind(result: dict, path: Path) -> str:
    for kind, key in (("matching", "methods"), ("landmarks", "robot"), ("service", "single"), ("global", "kidnap"),
                      ("reliability", "fuzz")):
        if key in result:
            return kind
    raise FieldlocError(Code.REPORT_INVALID, f"{path}: not a bench, bench-landmarks, bench-service, bench-global or "
                                             "bench-reliability JSON")


def build(paths: list[Path]) -> tuple[str, str]:
    """(docs/benchmarks.md, the README's results block) from bench JSON files."""
    if not paths:
        raise FieldlocError(Code.REPORT_INVALID, "no bench JSON files given")
    matching: dict[str, MatchingRuns] = {}
    landmarks, service, global_, reliability = [], [], [], []
    for path in paths:
        result = _load(path)
        kind = _kind(result, path)
        if kind == "matching":
            key = json.dumps([result["dataset"], result.get("simulated")], sort_keys=True)
            matching.setdefault(key, MatchingRuns()).add(result, path)
        elif kind == "landmarks":
            if any(r["robot"] == result["robot"] for r in landmarks):
                raise FieldlocError(Code.REPORT_INVALID, f"{path}: a second bench-landmarks of robot {result['robot']}")
            landmarks.append(result)
        elif kind == "reliability":
            if reliability:
                raise FieldlocError(Code.REPORT_INVALID, f"{path}: a second bench-reliability JSON")
            reliability.append(result)
        elif kind == "global":
            if any(r["dataset"] == result["dataset"] for r in global_):
                raise FieldlocError(Code.REPORT_INVALID, f"{path}: a second bench-global of {result['dataset']}")
            global_.append(result)
        else:
            if service:
                raise FieldlocError(Code.REPORT_INVALID, f"{path}: a second bench-service JSON")
            service.append(result)
    groups = sorted(matching.values(), key=lambda g: (g.first.get("simulated") is not None, dataset_label(g.first)))
    doc = ["# Benchmarks", "", "Generated by `fieldloc report` from the bench JSON files in [results/](results/); "
           "each figure's command is given with it. Rebuild with "
           "`fieldloc report docs/results/*.json -o docs/benchmarks.md --readme README.md`.", ""]
    if groups:
        doc += [PROTOCOL, ""]
    for group in groups:
        doc += matching_section(group)
    if landmarks:
        doc += landmarks_section(landmarks)
    if service:
        doc += service_section(service[0])
    global_.sort(key=lambda r: (r.get("simulated") is not None, dataset_label(r)))
    if global_:
        doc += global_section(global_)
    if reliability:
        doc += reliability_section(reliability[0])
    block = _readme_block(groups, landmarks, service, global_, reliability)
    return "\n".join(doc).rstrip() + "\n", block


def _readme_block(groups: list[MatchingRuns], landmarks: list[dict], service: list[dict], global_: list[dict],
                  reliability: list[dict] = ()) -> str:
    lines = [README_BEGIN,
             "| data | method | P1 success | P1 median error | P1 ms | `--hard` | P2 ATE RMSE | P2 NEES |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for group in groups:
        label = dataset_label(group.first)
        for row in group.rows(README_METHODS):
            p1, p2, hard = row["p1"] or {}, row["p2"], row["hard"] or {}
            error = (f"{num(p1.get('median_trans_m'), '.4f', unit=' m')}, "
                     f"{num(p1.get('median_rot_deg'), '.3f', unit=' deg')}") if p1 else "-"
            lines.append(f"| {label} | {METHOD_NAMES[row['name']]} | {pct(p1.get('success_rate'))} | {error} | "
                         f"{num(p1.get('median_ms'), '.1f')} | {pct(hard.get('success_rate'))} | {p2_ate(p2)} | "
                         f"{num((p2 or {}).get('nees_mean'), '.2f')} |")
            label = ""
    lines.append("")
    if landmarks:
        ate = [r["fused"]["ate_rmse_m"] for r in landmarks]
        ms = [r["fused"]["ms_per_update"] for r in landmarks]
        nees = [r["fused"]["nees_mean"] for r in landmarks]
        lines.append(f"Landmark fusion on MRCLAM (`fieldloc bench-landmarks`, {len(landmarks)} robots): fused ATE "
                     f"{min(ate):.3f}-{max(ate):.3f} m, NEES {min(nees):.2f}-{max(nees):.2f}, "
                     f"{min(ms):.2f}-{max(ms):.2f} ms per update.")
    if service:
        s, m = service[0]["single"], service[0]["multi"]
        command = service[0].get("command", "fieldloc bench-service").split(" --json")[0]
        lines.append(f"Service (`{command}`): one robot at 10 Hz answered {s['answered']} of "
                     f"{s['scans_sent']} scans, latency p50 {s['latency_p50_ms']:.0f} ms; {m['robots']} robots at "
                     f"{m['rate_hz']:g} Hz dropped {pct(m['drop_rate'])}"
                     + ("" if "capacity" not in service[0] else
                        f"; capacity at {m['rate_hz']:g} Hz (<= 5% dropped, p99 <= 150 ms) "
                        + ", ".join(f"{v} robots on the {k} stream" for k, v in service[0]["capacity"].items()))
                     + ("" if "failover" not in service[0] else
                        "; failover of {instances} instances with {robots} robots at {rate_hz:g} Hz: the killed one's "
                        "robots TRACKING again on the others after {resume}, {poses_lost} scans lost, "
                        "{false_tracking} false TRACKING".format(**service[0]["failover"], resume=num(
                            service[0]["failover"]["resume_s"], ".2f", unit=" s")))
                     + ".")
    for r in global_:
        b, m, k = r["global"].get("bnb"), r["global"]["mcl"], r["kidnap"]
        bnb = "" if b is None else f"branch and bound {pct(b['success_rate'])} in {b['median_s']:.2f} s (median), "
        lines.append(f"Global localisation on {dataset_label(r)} (`fieldloc bench-global`): {bnb}MCL "
                     f"{pct(m['success_rate'])} in {num(m['median_scans'], '.0f')} scans; {k['recovered']} of "
                     f"{k['kidnaps']} kidnaps recovered in {num(k['median_scans_to_recover'], '.0f')} scans (median), "
                     f"{k['false_tracking']} wrong poses published as TRACKING.")
    for r in reliability:
        command = r.get("command", "fieldloc bench-reliability").split(" --json")[0]
        lines.append(f"Reliability (`{command}`): " + " ".join(reliability_lines(r)))
    if groups:
        lines.append(f"Machine: {machine_line(groups[0].first['machine'])}.")
    return "\n".join(lines + [README_END])


def replace_readme_block(readme: str, block: str, name: str = "README.md") -> str:
    """`readme` with the text between README_BEGIN and README_END replaced by `block`."""
    start, end = readme.find(README_BEGIN), readme.find(README_END)
    if start < 0 or end < start:
        raise FieldlocError(Code.REPORT_INVALID, f"{name}: no '{README_BEGIN}' ... '{README_END}' block to replace")
    return readme[:start] + block + readme[end + len(README_END):]
