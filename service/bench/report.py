"""`fieldloc report`: docs/benchmarks.md (and the README's results table) generated from bench JSON files, so that
no figure in them is typed by hand; and the provenance (command, machine) every bench JSON carries."""

import json
import os
import platform
import shlex
import sys
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from fieldloc.matching.errors import FieldlocError
from fieldloc.service.bench.matching import DIVERGED_M, SUCCESS_DEG, SUCCESS_M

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
        raise FieldlocError("REPORT_INVALID", f"{path}: cannot read ({e.strerror})") from None
    except (ValueError, UnicodeDecodeError) as e:
        raise FieldlocError("REPORT_INVALID", f"{path}: not JSON ({e})") from None
    if not isinstance(result, dict) or "command" not in result or "machine" not in result:
        raise FieldlocError("REPORT_INVALID", f"{path}: not a bench JSON with its command and machine (written by "
                                              "fieldloc bench, bench-landmarks or bench-service --json)")
    return result


def _kind(result: dict, path: Path) -> str:
    for kind, key in (("matching", "methods"), ("landmarks", "robot"), ("service", "single"), ("global", "kidnap"),
                      ("reliability", "fuzz")):
        if key in result:
            return kind
    raise FieldlocError("REPORT_INVALID", f"{path}: not a bench, bench-landmarks, bench-service, bench-global or "
                                          "bench-reliability JSON")


def _num(v, fmt: str, scale: float = 1.0, unit: str = "") -> str:
    return "-" if v is None else f"{v * scale:{fmt}}{unit}"


def _pct(v) -> str:
    return _num(v, ".1f", 100.0, "%")


def _machine_line(m: dict) -> str:
    packages = ", ".join(f"{k} {v}" for k, v in m["packages"].items())
    return f"{m['cores']} cores, {m['memory_gib']} GiB, {m['os']}, Python {m['python']}; {packages}"


def _label(result: dict) -> str:
    sim = result.get("simulated")
    if sim is None:
        return Path(result["dataset"]).name
    return f"simulated street, yaw {sim['yaw']:g} deg, seed {sim['seed']}"


def _simulate_command(result: dict) -> str:
    sim = result["simulated"]
    args = " ".join(f"--{k} {sim[k]:g}" for k in ("scans", "spacing", "speed", "noise", "seed", "yaw"))
    return f"fieldloc simulate {result['dataset']} {args}"


class _Matching:
    """One dataset's bench runs: the normal one and the `--hard` one (either may be missing)."""

    def __init__(self):
        self.normal: dict | None = None
        self.hard: dict | None = None

    def add(self, result: dict, path: Path) -> None:
        slot = "hard" if result["hard"] else "normal"
        if getattr(self, slot) is not None:
            raise FieldlocError("REPORT_INVALID", f"{path}: a second {'--hard ' if result['hard'] else ''}bench of "
                                                  f"{_label(result)}")
        setattr(self, slot, result)

    @property
    def first(self) -> dict:
        return self.normal or self.hard

    def rows(self, methods, key: str = "methods") -> list[dict]:
        """One row a method (or, with key "variants", a variant of fieldloc) of the normal and the hard run."""
        out = []
        for name in methods:
            normal = (self.normal or {}).get(key, {}).get(name)
            hard = (self.hard or {}).get(key, {}).get(name)
            if normal is None and hard is None:
                continue
            out.append({"name": name if key == "methods" else f"fieldloc, variant `{name}`",
                        "p1": (normal or {}).get("p1"), "p2": (normal or {}).get("p2"), "hard": (hard or {}).get("p1")})
        return out


def _p2_ate(p2: dict | None) -> str:
    if p2 is None:
        return "-"
    return "diverged" if p2["diverged"] else _num(p2["ate_rmse_m"], ".4f", unit=" m")


def _matching_section(group: _Matching) -> list[str]:
    first = group.first
    lines = [f"## Scan matching: {_label(first)}", "", "```sh"]
    if first.get("simulated") is not None:
        lines.append(_simulate_command(first))
    lines += [r["command"] for r in (group.normal, group.hard) if r is not None]
    lines += ["```", "", f"Machine: {_machine_line(first['machine'])}.", "",
              "| method | P1 success | P1 median error | P1 mean error x, y, z (mm) | P1 median / p95 ms | `--hard` "
              "success | P2 ATE RMSE | P2 max | P2 NEES | P2 step ms |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    variants = {**(group.hard or {}).get("variants", {}), **(group.normal or {}).get("variants", {})}
    for row in group.rows(first["methods"]) + group.rows(variants, "variants"):
        p1, p2, hard = row["p1"], row["p2"], row["hard"]
        if p1 is not None:
            mean = "[" + ", ".join(f"{1000 * c:+.1f}" for c in p1["mean_error_xyz_m"]) + "]" \
                if p1.get("mean_error_xyz_m") is not None else "-"
            p1_cells = [_pct(p1["success_rate"]), f"{_num(p1['median_trans_m'], '.4f', unit=' m')}, "
                        f"{_num(p1['median_rot_deg'], '.3f', unit=' deg')}", mean,
                        f"{p1['median_ms']:.1f} / {p1['p95_ms']:.1f}"]
        else:
            p1_cells = ["-"] * 4
        p2_cells = [_p2_ate(p2), _num((p2 or {}).get("max_err_m"), ".3f", unit=" m"),
                    _num((p2 or {}).get("nees_mean"), ".2f"), _num((p2 or {}).get("median_step_ms"), ".0f")]
        lines.append(f"| {row['name']} | " + " | ".join(p1_cells + [_pct((hard or {}).get("success_rate"))] + p2_cells)
                     + " |")
    lines.append("")
    m, f = first["map"], first["field"]
    shapes = f.get("shapes")
    lines.append(f"- Map: {m['points']:,} points, merged in {m['build_s']:.1f} s. Field: {f['bytes'] / 1e6:.1f} MB, "
                 f"built in {f['build_s']:.1f} s, its cache loaded in {f['load_s']:.2f} s"
                 + (f"; map points fitted as planes {shapes['plane']:,}, lines {shapes['line']:,}, points "
                    f"{shapes['point']:,}." if shapes else "."))
    lines.append(f"- Scored query scans: {first['queries_scored']}"
                 + (f" (unscored: {', '.join(map(str, first['unscored']))})." if first["unscored"] else "."))
    for result, what in ((group.normal, "P1"), (group.hard, "`--hard`")):
        if result is not None and "fieldloc" in result["methods"]:
            failed = result["methods"]["fieldloc"]["p1"]["failed"]
            lines.append(f"- fieldloc's {what} failures: {', '.join(map(str, failed)) if failed else 'none'}.")
    gt = first.get("groundtruth_sigma")
    lines.append("- P2 NEES: " + (f"with the ground truth's own noise ({gt['trans_m']:g} m, {gt['rot_deg']:g} deg "
                                   "per axis, the dataset's groundtruth.yaml) added to fieldloc's covariance."
                                   if gt else "the poses are exact; nothing is added to fieldloc's covariance."))
    for name, reason in sorted(first.get("skipped", {}).items()):
        lines.append(f"- {name} skipped: {reason}.")
    return lines + [""]


def _landmarks_section(results: list[dict]) -> list[str]:
    results = sorted(results, key=lambda r: r["robot"])
    lines = ["## Landmark fusion: MRCLAM", "", "```sh", *(r["command"] for r in results), "```", "",
             f"Machine: {_machine_line(results[0]['machine'])}.", "",
             "| robot | dead reckoning ATE | fused ATE | fused ATE at 10 Hz | mean yaw error | NEES mean / median | "
             "ms per update | outliers rejected | corrected ATE | corrected NEES mean | sightings rejected |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        f, c = r["fused"], r["fused_corrected"]
        rejected = ", ".join(f"{k} {v}" for k, v in r["rejected"].items())
        lines.append(f"| {r['robot']} | {r['dead_reckoning']['ate_rmse_m']:.3f} m | {f['ate_rmse_m']:.3f} m | "
                     f"{f['ate_rmse_10hz_m']:.3f} m | {f['mean_yaw_err_deg']:.2f} deg | {f['nees_mean']:.2f} / "
                     f"{f['nees_median']:.2f} | {f['ms_per_update']:.2f} | {f['outliers_rejected']} | "
                     f"{c['ate_rmse_m']:.3f} m | {c['nees_mean']:.2f} | {rejected} |")
    return lines + ["", "`fused` scores the published landmark map; `corrected` the same run with landmarks 11 and 17 "
                    "swapped back ([landmarks.md](landmarks.md)).", ""]


def _service_section(result: dict) -> list[str]:
    s, m = result["single"], result["multi"]
    return ["## Service", "", "```sh", result["command"], "```", "", f"Machine: {_machine_line(result['machine'])}.",
            "", "| run | scans sent | answered | dropped | latency p50 / p99 | overhead median | ATE RMSE |",
            "| --- | --- | --- | --- | --- | --- | --- |",
            f"| one robot at 10 Hz | {s['scans_sent']} | {s['answered']} | {s.get('dropped', '-')} | "
            f"{s['latency_p50_ms']:.0f} / {s['latency_p99_ms']:.0f} ms | {s['overhead_median_ms']:.1f} ms | "
            f"{_num(s.get('ate_rmse_m'), '.3f', unit=' m')} |",
            f"| {m['robots']} robots at {m['rate_hz']:g} Hz for {m['seconds']:g} s | {m['scans_sent']} | "
            f"{m.get('answered', '-')} | {m['dropped']} ({_pct(m['drop_rate'])}) | {m['latency_p50_ms']:.0f} / "
            f"{m['latency_p99_ms']:.0f} ms | - | - |", "",
            "Latency is the client's send-to-pose time on the same machine; overhead is latency minus the Localizer "
            "step the service measured ([service.md](service.md)).", ""] + _capacity_lines(result) \
        + _failover_lines(result.get("failover"))


def _capacity_lines(result: dict) -> list[str]:
    """The capacity search's runs (bench-service --capacity), when the JSON has them."""
    if "capacity" not in result:
        return []
    lines = [f"Capacity at {result['multi']['rate_hz']:g} Hz (the most robots with <= 5% dropped and p99 <= 150 ms, "
             "searched up from 1): " + ", ".join(f"{k} {v}" for k, v in result["capacity"].items()) + ".", "",
             "| stream | robots | dropped | latency p50 / p99 | step median |", "| --- | --- | --- | --- | --- |"]
    for r in result["capacity_runs"]:
        lines.append(f"| {r['stream']} | {r['robots']} | {_pct(r['drop_rate'])} | {_num(r['latency_p50_ms'], '.0f')} / "
                     f"{_num(r['latency_p99_ms'], '.0f')} ms | {_num(r['step_median_ms'], '.1f', unit=' ms')} |")
    return lines + [""]


def _failover_lines(f: dict | None) -> list[str]:
    """The `--failover` run, when the JSON has one."""
    if f is None:
        return []
    resume = "not all of them" if f["resume_s"] is None else f"{f['resume_s']:.2f} s"
    return [f"Failover (`--failover`): {f['instances']} `serve --cluster` instances behind a router, {f['robots']} "
            f"robots at {f['rate_hz']:g} Hz; the instance SIGKILLed held {f['killed_robots']} robots, "
            f"{f['robots_moved']} robots moved, its robots were TRACKING again on the others after {resume}; "
            f"{f['poses_lost']} scans lost, {f['false_tracking']} poses published as TRACKING more than 1 m or 5 deg "
            f"off; robots moved by a 4th instance joining: {f['join_moved']}, by it leaving again: "
            f"{f['leave_moved']} ([service.md](service.md#many-instances)).", ""]


def _global_section(results: list[dict]) -> list[str]:
    lines = ["## Global localisation and kidnapping", "", "```sh"]
    for r in results:
        lines += ([_simulate_command(r)] if r.get("simulated") else []) + [r["command"]]
    lines += ["```", "", f"Machine: {_machine_line(results[0]['machine'])}.", "",
              "| data | branch and bound: success, median / p95 s | MCL: success, median scans to confirm | "
              "kidnaps recovered, median scans (s) | wrong poses as TRACKING |", "| --- | --- | --- | --- | --- |"]
    for r in results:
        b, m, k = r["global"].get("bnb"), r["global"]["mcl"], r["kidnap"]
        bnb = "-" if b is None else f"{_pct(b['success_rate'])}, {b['median_s']:.2f} / {b['p95_s']:.2f} s"
        lines.append(f"| {_label(r)} | {bnb} | {_pct(m['success_rate'])}, {_num(m['median_scans'], '.0f')} | "
                     f"{k['recovered']} of {k['kidnaps']}, {_num(k['median_scans_to_recover'], '.0f')} "
                     f"({_num(k['median_s_to_recover'], '.1f', unit=' s')}) | {k['false_tracking']} |")
    return lines + ["", "Starts: every 5th odd scan with no prior; success within 0.5 m and 2 deg. Kidnaps: at a "
                    "quarter, a half and three quarters of the odd scans the stream continues about 100 m away "
                    "([matching.md](matching.md), \"Lost and found\").", ""]


PROTOCOL = f"""\
`fieldloc bench DATASET` builds the map from the even scans and registers each odd scan (the queries) in two
ways: P1 from its ground truth perturbed by the protocol's seeded draw (`--hard`: x, y and yaw four times as
far), a success when it lands within {SUCCESS_M:g} m and {SUCCESS_DEG:g} deg; P2 tracking the queries in order
with KISS-ICP's odometry as the seed, scored by the ATE RMSE ("diverged": a scored scan more than {DIVERGED_M:g} m
off). Every method gets the same cropped scan, the same starts and the same threads. "ms" is the registration
call alone (fieldloc's includes its covariance); "P2 step ms" the whole Localizer step, KISS-ICP included. "P1
mean error" is the mean signed error in the ground truth's lidar frame (x forward, y left, z up); "P2 NEES" the
mean 6-DoF NEES of fieldloc's tracked poses. Timings vary between runs on a shared machine: compare methods
within one table, which is one run."""


def build(paths: list[Path]) -> tuple[str, str]:
    """(docs/benchmarks.md, the README's results block) from bench JSON files."""
    if not paths:
        raise FieldlocError("REPORT_INVALID", "no bench JSON files given")
    matching: dict[str, _Matching] = {}
    landmarks, service, global_, reliability = [], [], [], []
    for path in paths:
        result = _load(path)
        kind = _kind(result, path)
        if kind == "matching":
            key = json.dumps([result["dataset"], result.get("simulated")], sort_keys=True)
            matching.setdefault(key, _Matching()).add(result, path)
        elif kind == "landmarks":
            if any(r["robot"] == result["robot"] for r in landmarks):
                raise FieldlocError("REPORT_INVALID", f"{path}: a second bench-landmarks of robot {result['robot']}")
            landmarks.append(result)
        elif kind == "reliability":
            if reliability:
                raise FieldlocError("REPORT_INVALID", f"{path}: a second bench-reliability JSON")
            reliability.append(result)
        elif kind == "global":
            if any(r["dataset"] == result["dataset"] for r in global_):
                raise FieldlocError("REPORT_INVALID", f"{path}: a second bench-global of {result['dataset']}")
            global_.append(result)
        else:
            if service:
                raise FieldlocError("REPORT_INVALID", f"{path}: a second bench-service JSON")
            service.append(result)
    groups = sorted(matching.values(), key=lambda g: (g.first.get("simulated") is not None, _label(g.first)))
    doc = ["# Benchmarks", "", "Generated by `fieldloc report` from the bench JSON files in [results/](results/); "
           "each figure's command is given with it. Rebuild with "
           "`fieldloc report docs/results/*.json -o docs/benchmarks.md --readme README.md`.", ""]
    if groups:
        doc += [PROTOCOL, ""]
    for group in groups:
        doc += _matching_section(group)
    if landmarks:
        doc += _landmarks_section(landmarks)
    if service:
        doc += _service_section(service[0])
    global_.sort(key=lambda r: (r.get("simulated") is not None, _label(r)))
    if global_:
        doc += _global_section(global_)
    if reliability:
        doc += ["## Reliability", "", "```sh", reliability[0]["command"], "```", "",
                f"Machine: {_machine_line(reliability[0]['machine'])}.", "",
                *(f"- {line}" for line in reliability_lines(reliability[0])), ""]
    block = _readme_block(groups, landmarks, service, global_, reliability)
    return "\n".join(doc).rstrip() + "\n", block


def reliability_lines(result: dict) -> list[str]:
    """One sentence per part of a bench-reliability JSON."""
    lines = []
    if "auth" in result:
        a = result["auth"]
        lines.append(f"auth: {a['passed']} of {a['cases']} access cases passed (each rule allowed and denied, mutual "
                     "TLS and user/password, a real `fieldloc serve`)" + (f"; failed: {'; '.join(a['failed'])}"
                                                                          if a["failed"] else "") + ".")
    if "fuzz" in result:
        z = result["fuzz"]
        lines.append(f"fuzz: {z['inputs']} inputs ({z['service']['inputs']} of them to a live service, one at a time), "
                     f"{z['crashes']} crashes, {z['hangs']} hangs.")
    if "restart" in result:
        r = result["restart"]
        lines.append(f"restart: SIGKILL while {r['robots']} robots stream at 10 Hz; every robot TRACKING "
                     f"{_num(r['resume_s'], '.2f', unit=' s')} after the restarted service's first status (its start-up "
                     f"{r['startup_s']:.1f} s); {r['poses_lost']} of {r['poses_before_kill']} poses published before "
                     f"the kill missing from the trajectory logs; one tracker process SIGKILLed: every robot TRACKING "
                     f"again within {_num(r.get('tracker_resume_s'), '.2f', unit=' s')}.")
    if "starvation" in result:
        t = result["starvation"]
        lines.append(f"starvation (the single robot of bench-service, one core kept busy for the first 70% of the "
                     f"stream): ATE {_num(t['ate_rmse_m'], '.3f', unit=' m')} over the poses published as TRACKING, "
                     f"{t['false_tracking']} more than 1 m or 5 deg off, {t['dropped']} of {t['scans_sent']} scans "
                     f"dropped, {t['final_state']} at the end.")
    if "router_restart" in result:
        r = result["router_restart"]
        lines.append(f"router restart: `fieldloc router` SIGKILLed, back after {r['outage_s']:g} s; poses flowing again "
                     f"{_num(r['reconnect_s'], '.2f', unit=' s')} after it listened.")
    if "soak" in result:
        k = result["soak"]
        lines.append(f"soak: {k['robots']} robots at {k['rate_hz']:g} Hz for {k['minutes']:g} min, "
                     f"{'the service died' if k['crashed'] else 'no crash'}; memory {k['memory_growth']:+.1%} after "
                     f"the warm-up, {_pct(k['dropped_fraction'])} dropped, latency p50 / p99 "
                     f"{_num(k['p50_ms'], '.0f')} / {_num(k['p99_ms'], '.0f')} ms.")
    return lines


def _readme_block(groups: list[_Matching], landmarks: list[dict], service: list[dict], global_: list[dict],
                  reliability: list[dict] = ()) -> str:
    lines = [README_BEGIN,
             "| data | method | P1 success | P1 median error | P1 ms | `--hard` | P2 ATE RMSE | P2 NEES |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for group in groups:
        label = _label(group.first)
        for row in group.rows(README_METHODS):
            p1, p2, hard = row["p1"] or {}, row["p2"], row["hard"] or {}
            error = (f"{_num(p1.get('median_trans_m'), '.4f', unit=' m')}, "
                     f"{_num(p1.get('median_rot_deg'), '.3f', unit=' deg')}") if p1 else "-"
            lines.append(f"| {label} | {METHOD_NAMES[row['name']]} | {_pct(p1.get('success_rate'))} | {error} | "
                         f"{_num(p1.get('median_ms'), '.1f')} | {_pct(hard.get('success_rate'))} | {_p2_ate(p2)} | "
                         f"{_num((p2 or {}).get('nees_mean'), '.2f')} |")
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
                     f"{m['rate_hz']:g} Hz dropped {_pct(m['drop_rate'])}"
                     + ("" if "capacity" not in service[0] else
                        f"; capacity at {m['rate_hz']:g} Hz (<= 5% dropped, p99 <= 150 ms) "
                        + ", ".join(f"{v} robots on the {k} stream" for k, v in service[0]["capacity"].items()))
                     + ("" if "failover" not in service[0] else
                        "; failover of {instances} instances with {robots} robots at {rate_hz:g} Hz: the killed one's "
                        "robots TRACKING again on the others after {resume}, {poses_lost} scans lost, "
                        "{false_tracking} false TRACKING".format(**service[0]["failover"], resume=_num(
                            service[0]["failover"]["resume_s"], ".2f", unit=" s")))
                     + ".")
    for r in global_:
        b, m, k = r["global"].get("bnb"), r["global"]["mcl"], r["kidnap"]
        bnb = "" if b is None else f"branch and bound {_pct(b['success_rate'])} in {b['median_s']:.2f} s (median), "
        lines.append(f"Global localisation on {_label(r)} (`fieldloc bench-global`): {bnb}MCL {_pct(m['success_rate'])} "
                     f"in {_num(m['median_scans'], '.0f')} scans; {k['recovered']} of {k['kidnaps']} kidnaps recovered "
                     f"in {_num(k['median_scans_to_recover'], '.0f')} scans (median), {k['false_tracking']} wrong poses "
                     "published as TRACKING.")
    for r in reliability:
        command = r.get("command", "fieldloc bench-reliability").split(" --json")[0]
        lines.append(f"Reliability (`{command}`): " + " ".join(reliability_lines(r)))
    if groups:
        lines.append(f"Machine: {_machine_line(groups[0].first['machine'])}.")
    return "\n".join(lines + [README_END])


def replace_readme_block(readme: str, block: str, name: str = "README.md") -> str:
    """`readme` with the text between README_BEGIN and README_END replaced by `block`."""
    start, end = readme.find(README_BEGIN), readme.find(README_END)
    if start < 0 or end < start:
        raise FieldlocError("REPORT_INVALID", f"{name}: no '{README_BEGIN}' ... '{README_END}' block to replace")
    return readme[:start] + block + readme[end + len(README_END):]
