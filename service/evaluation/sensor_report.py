"""What `fieldloc calibrate sensor` reports of a sensor-model fit (evaluation/calibrate.py): its summary lines, the
residual plots of each fit and the text of the config it writes."""

from pathlib import Path

import yaml

from fieldloc.service.bench.plots import plot_sensor_fit


def fit_lines(report: dict, evaluate: str) -> list[str]:
    """One line per model: the learned parameters and the mean log-likelihood per beam on the scans `evaluate`."""
    lines = []
    for name in ("beam", "endpoint"):
        ll = report[name]["log_likelihood"]
        fit = {k: round(v, 4) for k, v in report[name]["learned"].items() if k not in ("iterations", "log_likelihood")}
        lines.append(f"{name} model: learned {fit}; mean log-likelihood per beam on {evaluate}: "
                     + ", ".join(f"{k} {v:.4f}" for k, v in ll.items()))
    return lines


def write_fit_plots(folder: Path, report: dict, plots: list, train) -> int:
    """A PNG in `folder` per fit (model, label, mask of the learning samples, fit): the residuals against the fitted
    density; returns how many."""
    folder.mkdir(parents=True, exist_ok=True)
    g = report["grid"]
    for kind, label, mask, f in plots:
        name = f"{kind}_{label.replace(' deg', 'deg').replace(' ', '_')}.png"
        plot_sensor_fit(folder / name, kind, label, train.r[mask], train.z_star[mask], train.d[mask], f,
                        g["max_range_m"], g["truncation_m"], g["z_max_m"])
    return len(plots)


def fitted_config_text(overrides: dict, argv: list[str]) -> str:
    """The YAML of the fitted parameters, headed by the command that fitted them."""
    return "# fitted by: fieldloc " + " ".join(argv) + "\n" + yaml.safe_dump(overrides, sort_keys=False)
