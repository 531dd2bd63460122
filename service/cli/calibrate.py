"""`fieldloc calibrate motion` and `fieldloc calibrate sensor`: model parameters fitted from data, written as a
config."""

import json
import sys
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from fieldloc.matching.atomic import atomic_write_text
from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError
from fieldloc.service.cli.common import ConfigOption
from fieldloc.service.config import config_to_yaml, load_config


def calibrate_motion(log_dir: Path = typer.Argument(..., metavar="DIR", help="An MRCLAM log (folder, zips inside)."),
                     output: Path = typer.Option(..., "-o", "--output", help="Config file to write (YAML)."),
                     exclude: Optional[int] = typer.Option(None, help="Leave this robot out of the fit."),
                     config: Optional[Path] = ConfigOption):
    """Fit the motion models (command scales, odometry alpha1-4 and floor, velocity alpha1-6) and the sighting
    noise by maximum likelihood from velocity commands, sightings and ground truth; write them into a config.

    Example: fieldloc calibrate motion ../shared/data/mrclam-ds1 --exclude 1 -o configs/mrclam-loo1.yaml
    """
    from fieldloc.service.evaluation.calibrate import calibrate_mrclam

    fitted = calibrate_mrclam(log_dir, exclude, load_config(config))
    atomic_write_text(output, config_to_yaml(fitted))
    m = fitted.motion
    typer.echo(f"{output}: velocity_scale {np.round(m.velocity_scale, 4).tolist()}, odometry_alpha "
               f"{np.round(m.odometry_alpha, 4).tolist()}, velocity_alpha {np.round(m.velocity_alpha, 5).tolist()}")


def calibrate_sensor(dataset: Path = typer.Argument(..., help="A KITTI-like folder with poses.txt."),
                     map_file: Path = typer.Option(..., "--map", help="The map (.pcd/.ply/.laz) the scans are scored "
                                                                     "against; its field is cached."),
                     output: Path = typer.Option(..., "-o", "--output", help="Config file to write (YAML, only the "
                                                                            "fitted parameters)."),
                     by_angle: bool = typer.Option(False, "--by-angle", help="Also fit per angle of incidence "
                                                                             "(0-15-30-45-60-75-90 deg bins)."),
                     plot: Optional[Path] = typer.Option(None, "--plot", help="Folder for PNGs: residual histogram "
                                                                             "against the fitted density, per bin."),
                     learn: str = typer.Option("1-99", help="Learn on the odd scans of this range."),
                     evaluate: str = typer.Option("101-199", help="Score on the odd scans of this range."),
                     beams: int = typer.Option(2000, min=1, help="Beams drawn from each scan."),
                     min_samples: int = typer.Option(1000, min=1, help="An angle bin with fewer samples is merged "
                                                                       "with its neighbour."),
                     json_out: Optional[Path] = typer.Option(None, "--json", help="Write the fits and figures."),
                     config: Optional[Path] = ConfigOption):
    """Fit the beam model's six intrinsic parameters (EM, Probabilistic Robotics Table 6.2) and the endpoint model's
    z_hit, z_rand and finest sigma_hit from scans with known poses; score them on other scans; write a config.

    Example: fieldloc calibrate sensor ../shared/data/kitti00-keyframes --map map.pcd --by-angle -o sensor.yaml
    """
    from fieldloc.service.evaluation.calibrate import calibrate_sensor as fit_sensor
    from fieldloc.service.evaluation.sensor_report import fit_lines, fitted_config_text, write_fit_plots

    cfg = load_config(config)
    if not map_file.is_file():
        raise FieldlocError(Code.MAP_UNREADABLE, f"{map_file}: no such map file")
    overrides, report, (plots, train) = fit_sensor(dataset, map_file, cfg, by_angle, learn, evaluate, beams,
                                                   min_samples, say=lambda m: typer.echo(m, err=True))
    for line in fit_lines(report, evaluate):
        typer.echo(line)
    if plot is not None:
        typer.echo(f"{plot}: {write_fit_plots(plot, report, plots, train)} plots")
    if json_out is not None:
        atomic_write_text(json_out, json.dumps(report, indent=1))
    atomic_write_text(output, fitted_config_text(overrides, sys.argv[1:]))
    typer.echo(f"{output}: beam, model and the finest field level's sigma_hit")
