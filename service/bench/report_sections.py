"""The sections of docs/benchmarks.md, one per bench, and the formatting of their figures."""

from pathlib import Path

from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.service.bench.matching import DIVERGED_M, SUCCESS_DEG, SUCCESS_M


def num(v, fmt: str, scale: float = 1.0, unit: str = "") -> str:
    """`v * scale` formatted with `fmt` and `unit`, or "-" when the bench has no such figure."""
    return "-" if v is None else f"{v * scale:{fmt}}{unit}"


def pct(v) -> str:
    """A fraction as a percentage, one decimal."""
    return num(v, ".1f", 100.0, "%")


def machine_line(m: dict) -> str:
    """A bench JSON's machine in one line: cores, memory, OS, Python and the packages' versions."""
    packages = ", ".join(f"{k} {v}" for k, v in m["packages"].items())
    return f"{m['cores']} cores, {m['memory_gib']} GiB, {m['os']}, Python {m['python']}; {packages}"


def dataset_label(result: dict) -> str:
    """The dataset's folder name, or which simulated street."""
    sim = result.get("simulated")
    if sim is None:
        return Path(result["dataset"]).name
    return f"simulated street, yaw {sim['yaw']:g} deg, seed {sim['seed']}"


def simulate_command(result: dict) -> str:
    """The `fieldloc simulate` command that made a bench's simulated dataset."""
    sim = result["simulated"]
    args = " ".join(f"--{k} {sim[k]:g}" for k in ("scans", "spacing", "speed", "noise", "seed", "yaw"))
    return f"fieldloc simulate {result['dataset']} {args}"


class MatchingRuns:
    """One dataset's bench runs: the normal one and the `--hard` one (either may be missing)."""

    def __init__(self):
        self.normal: dict | None = None
        self.hard: dict | None = None

    def add(self, result: dict, path: Path) -> None:
        slot = "hard" if result["hard"] else "normal"
        if getattr(self, slot) is not None:
            raise FieldlocError(Code.REPORT_INVALID, f"{path}: a second {'--hard ' if result['hard'] else ''}bench of "
                                                     f"{dataset_label(result)}")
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


def p2_ate(p2: dict | None) -> str:
    """The P2 ATE RMSE cell: metres, "diverged", or "-"."""
    if p2 is None:
        return "-"
    return "diverged" if p2["diverged"] else num(p2["ate_rmse_m"], ".4f", unit=" m")


def matching_section(group: MatchingRuns) -> list[str]:
    """One dataset's scan-matching table (every method and variant) with its commands, machine and notes."""
    first = group.first
    lines = [f"## Scan matching: {dataset_label(first)}", "", "```sh"]
    if first.get("simulated") is not None:
        lines.append(simulate_command(first))
    lines += [r["command"] for r in (group.normal, group.hard) if r is not None]
    lines += ["```", "", f"Machine: {machine_line(first['machine'])}.", "",
              "| method | P1 success | P1 median error | P1 mean error x, y, z (mm) | P1 median / p95 ms | `--hard` "
              "success | P2 ATE RMSE | P2 max | P2 NEES | P2 step ms |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    variants = {**(group.hard or {}).get("variants", {}), **(group.normal or {}).get("variants", {})}
    for row in group.rows(first["methods"]) + group.rows(variants, "variants"):
        p1, p2, hard = row["p1"], row["p2"], row["hard"]
        if p1 is not None:
            mean = "[" + ", ".join(f"{1000 * c:+.1f}" for c in p1["mean_error_xyz_m"]) + "]" \
                if p1.get("mean_error_xyz_m") is not None else "-"
            p1_cells = [pct(p1["success_rate"]), f"{num(p1['median_trans_m'], '.4f', unit=' m')}, "
                        f"{num(p1['median_rot_deg'], '.3f', unit=' deg')}", mean,
                        f"{p1['median_ms']:.1f} / {p1['p95_ms']:.1f}"]
        else:
            p1_cells = ["-"] * 4
        p2_cells = [p2_ate(p2), num((p2 or {}).get("max_err_m"), ".3f", unit=" m"),
                    num((p2 or {}).get("nees_mean"), ".2f"), num((p2 or {}).get("median_step_ms"), ".0f")]
        lines.append(f"| {row['name']} | " + " | ".join(p1_cells + [pct((hard or {}).get("success_rate"))] + p2_cells)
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


def landmarks_section(results: list[dict]) -> list[str]:
    """The landmark-fusion table, one row per MRCLAM robot."""
    results = sorted(results, key=lambda r: r["robot"])
    lines = ["## Landmark fusion: MRCLAM", "", "```sh", *(r["command"] for r in results), "```", "",
             f"Machine: {machine_line(results[0]['machine'])}.", "",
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


def service_section(result: dict) -> list[str]:
    """The service's table (one robot, many robots), then its capacity and failover runs."""
    s, m = result["single"], result["multi"]
    return ["## Service", "", "```sh", result["command"], "```", "", f"Machine: {machine_line(result['machine'])}.",
            "", "| run | scans sent | answered | dropped | latency p50 / p99 | overhead median | ATE RMSE |",
            "| --- | --- | --- | --- | --- | --- | --- |",
            f"| one robot at 10 Hz | {s['scans_sent']} | {s['answered']} | {s.get('dropped', '-')} | "
            f"{s['latency_p50_ms']:.0f} / {s['latency_p99_ms']:.0f} ms | {s['overhead_median_ms']:.1f} ms | "
            f"{num(s.get('ate_rmse_m'), '.3f', unit=' m')} |",
            f"| {m['robots']} robots at {m['rate_hz']:g} Hz for {m['seconds']:g} s | {m['scans_sent']} | "
            f"{m.get('answered', '-')} | {m['dropped']} ({pct(m['drop_rate'])}) | {m['latency_p50_ms']:.0f} / "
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
        lines.append(f"| {r['stream']} | {r['robots']} | {pct(r['drop_rate'])} | {num(r['latency_p50_ms'], '.0f')} / "
                     f"{num(r['latency_p99_ms'], '.0f')} ms | {num(r['step_median_ms'], '.1f', unit=' ms')} |")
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


def global_section(results: list[dict]) -> list[str]:
    """The global localisation and kidnapping table, one row per dataset."""
    lines = ["## Global localisation and kidnapping", "", "```sh"]
    for r in results:
        lines += ([simulate_command(r)] if r.get("simulated") else []) + [r["command"]]
    lines += ["```", "", f"Machine: {machine_line(results[0]['machine'])}.", "",
              "| data | branch and bound: success, median / p95 s | MCL: success, median scans to confirm | "
              "kidnaps recovered, median scans (s) | wrong poses as TRACKING |", "| --- | --- | --- | --- | --- |"]
    for r in results:
        b, m, k = r["global"].get("bnb"), r["global"]["mcl"], r["kidnap"]
        bnb = "-" if b is None else f"{pct(b['success_rate'])}, {b['median_s']:.2f} / {b['p95_s']:.2f} s"
        lines.append(f"| {dataset_label(r)} | {bnb} | {pct(m['success_rate'])}, {num(m['median_scans'], '.0f')} | "
                     f"{k['recovered']} of {k['kidnaps']}, {num(k['median_scans_to_recover'], '.0f')} "
                     f"({num(k['median_s_to_recover'], '.1f', unit=' s')}) | {k['false_tracking']} |")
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
                     f"{num(r['resume_s'], '.2f', unit=' s')} after the restarted service's first status (its start-up "
                     f"{r['startup_s']:.1f} s); {r['poses_lost']} of {r['poses_before_kill']} poses published before "
                     f"the kill missing from the trajectory logs; one tracker process SIGKILLed: every robot TRACKING "
                     f"again within {num(r.get('tracker_resume_s'), '.2f', unit=' s')}.")
    if "starvation" in result:
        t = result["starvation"]
        lines.append(f"starvation (the single robot of bench-service, one core kept busy for the first 70% of the "
                     f"stream): ATE {num(t['ate_rmse_m'], '.3f', unit=' m')} over the poses published as TRACKING, "
                     f"{t['false_tracking']} more than 1 m or 5 deg off, {t['dropped']} of {t['scans_sent']} scans "
                     f"dropped, {t['final_state']} at the end.")
    if "router_restart" in result:
        r = result["router_restart"]
        lines.append(f"router restart: `fieldloc router` SIGKILLed, back after {r['outage_s']:g} s; poses flowing "
                     f"again {num(r['reconnect_s'], '.2f', unit=' s')} after it listened.")
    if "soak" in result:
        k = result["soak"]
        lines.append(f"soak: {k['robots']} robots at {k['rate_hz']:g} Hz for {k['minutes']:g} min, "
                     f"{'the service died' if k['crashed'] else 'no crash'}; memory {k['memory_growth']:+.1%} after "
                     f"the warm-up, {pct(k['dropped_fraction'])} dropped, latency p50 / p99 "
                     f"{num(k['p50_ms'], '.0f')} / {num(k['p99_ms'], '.0f')} ms.")
    return lines




def reliability_section(result: dict) -> list[str]:
    """The bench-reliability section: its command, machine and one bullet per part."""
    return ["## Reliability", "", "```sh", result["command"], "```", "", f"Machine: {machine_line(result['machine'])}.",
            "", *(f"- {line}" for line in reliability_lines(result)), ""]
