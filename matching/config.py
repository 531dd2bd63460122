"""matching's part of the typed configuration (its sections; defaults equal configs/default.yaml) and the one YAML
loader; landmarks/config.py and service/config.py add their layers' sections on top."""

from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from .codes import Code
from .errors import FieldlocError


class Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class PreprocessConfig(Section):
    min_range: float = 1.5
    max_range: float = 80.0
    max_points: int = 500_000


class MapConfig(Section):
    voxel: float = 0.2
    every: int = 2
    offset: int = 0


class FieldLevel(Section):
    resolution: float
    sigma_hit: float
    surface: bool = False  # distance to the map's surface (exact on planes), not to its nearest point (smooth)
    truncation: float | None = Field(None, gt=0.0)  # m, distances saturate here; None: truncation_sigmas * sigma_hit


class FieldConfig(Section):
    levels: list[FieldLevel] = [FieldLevel(resolution=2.0, sigma_hit=2.0), FieldLevel(resolution=1.0, sigma_hit=1.0),
                                FieldLevel(resolution=0.5, sigma_hit=0.5),
                                FieldLevel(resolution=0.2, sigma_hit=0.05, surface=True)]
    truncation_sigmas: float = 5.0
    block: int = 8
    surface_cell: float = Field(0.3, gt=0.0)  # m, a map point's neighbours: the 3 x 3 x 3 cells around its own
    surface_flatness: float = Field(0.3, gt=0.0, lt=1.0)  # thin (plane) / narrow (line) below this sigma ratio
    surface_radius: float = Field(0.4, ge=0.0)  # m, a map point stands for this much of its plane or line

    @field_validator("levels")
    @classmethod
    def _coarse_to_fine(cls, levels: list[FieldLevel]) -> list[FieldLevel]:
        if not levels:
            raise ValueError("at least one level is needed")
        if any(a.resolution < b.resolution for a, b in zip(levels, levels[1:])):
            raise ValueError("levels must go from coarse to fine")
        return levels


class AngleBin(Section):
    """A model's parameters for beams whose angle of incidence (beam against the surface normal) is below
    `up_to_deg` (and at or above the previous bin's)."""

    up_to_deg: float = Field(gt=0.0, le=90.0)
    sigma_hit: float = Field(gt=0.0)
    z_hit: float = Field(ge=0.0)
    z_rand: float = Field(ge=0.0)
    z_short: float = Field(0.0, ge=0.0)  # beam model only
    z_max: float = Field(0.0, ge=0.0)  # beam model only
    lambda_short: float = Field(1.0, gt=0.0)  # beam model only


def _ascending(bins: list[AngleBin]) -> list[AngleBin]:
    if any(a.up_to_deg >= b.up_to_deg for a, b in zip(bins, bins[1:])):
        raise ValueError("angle bins must be in ascending up_to_deg")
    if bins and bins[-1].up_to_deg != 90.0:
        raise ValueError("the last angle bin must end at 90 deg")
    return bins


class ModelConfig(Section):
    z_hit: float = 0.9
    z_rand: float = 0.1
    z_max: float = 80.0
    by_angle: list[AngleBin] = []  # non-empty: the matcher's finest level weighs each point by its bin's sigma_hit

    _by_angle = field_validator("by_angle")(_ascending)


class BeamConfig(Section):
    z_hit: float = Field(0.7, ge=0.0, le=1.0)
    z_short: float = Field(0.1, ge=0.0, le=1.0)
    z_max: float = Field(0.1, ge=0.0, le=1.0)
    z_rand: float = Field(0.1, ge=0.0, le=1.0)
    sigma_hit: float = Field(0.2, gt=0.0)
    lambda_short: float = Field(0.1, gt=0.0)
    max_range: float = Field(80.0, gt=0.0)
    hit_threshold: float = Field(0.05, gt=0.0)
    by_angle: list[AngleBin] = []

    _by_angle = field_validator("by_angle")(_ascending)

    @model_validator(mode="after")
    def _weights_sum_to_one(self) -> "BeamConfig":
        total = self.z_hit + self.z_short + self.z_max + self.z_rand
        if abs(total - 1.0) > 1e-6:
            raise ValueError(f"z_hit + z_short + z_max + z_rand must be 1, got {total:.6g}")
        return self


class MatcherConfig(Section):
    query_voxel: float = 1.0
    query_point: Literal["surface", "nearest", "centroid"] = "surface"  # a voxel's point: the centroid if planar
    max_iterations: int = 30
    lambda_init: float = 1.0
    min_step: float = 5e-4
    inlier_sigmas: float = 3.0
    report_sigma: float = Field(0.15, gt=0.0)  # m, the sigma_hit of a match's reported score and inliers
    residual_correlation_m: float = Field(10.0, gt=0.0)
    correlation_cell: float = Field(2.0, gt=0.0)
    count_weight_power: float = 0.5
    coarse_spacing: float = 0.25
    point_weight: float = Field(0.0, ge=0.0)  # a surface level's weight on a residual to a map point of no shape
    thickness: float = Field(0.0125, ge=0.0)  # m; 0: the map's spread across its surfaces weighs nothing
    edge_weight: float = Field(0.3, ge=0.0)
    rounds: int = Field(4, ge=1)
    early_stride: int = Field(3, ge=1)
    min_surface_points: int = Field(30, ge=0)  # fewer held to a plane or a line: the coarser level's result stands
    threads: int = Field(1, ge=1)  # >1: the normal equations summed on this many of numba's threads


class OdometryConfig(Section):
    voxel_size: float = 0.8
    max_range: float = 80.0
    min_range: float = 1.5
    max_points_per_voxel: int = Field(5, ge=1)  # KISS-ICP's local map (its default: 20)
    threads: int = Field(0, ge=0)  # KISS-ICP's registration threads; 0: all cores
    max_iterations: int = Field(3, ge=1)  # KISS-ICP's ICP iterations at most per scan (its default: 500)
    convergence_criterion: float = Field(1e-4, gt=0.0)  # ... stops when a step's norm is below this (its default)
    predict_from_track: bool = True  # KISS-ICP predicts a stamped scan from the track's velocity, not its own
    stamp_scaled: bool = True  # KISS-ICP's prediction (its last increment) scaled to the gap between stamps


class LocalizerConfig(Section):
    seed_disagreement_m: float = 1.0
    seed_disagreement_deg: float = 5.0
    search_below: float = Field(0.8, ge=0.0, le=1.0)  # inlier fraction under which a wider search runs; 0: never
    search_yaw_deg: float = Field(180.0, ge=0.0)
    search_yaw_step_deg: float = Field(15.0, gt=0.0)
    search_shift_m: float = Field(3.0, ge=0.0)
    search_shift_steps: int = Field(2, ge=0)  # x and y offsets -n..n times search_shift_m (a square grid)
    search_refine: int = Field(3, ge=1)


class GroundConfig(Section):
    cell: float = Field(1.0, gt=0.0)
    percentile: float = Field(5.0, ge=0.0, le=100.0)
    band: float = Field(0.2, gt=0.0)
    min_points: int = Field(4, ge=3)
    min_spread: float = Field(0.15, ge=0.0)
    max_slope_deg: float = Field(15.0, gt=0.0, lt=90.0)
    step: float = Field(0.3, gt=0.0)
    window: int = Field(3, ge=1)
    fill: int = Field(3, ge=0)
    obstacle_points: int = Field(5, ge=1)
    clearance_low: float = Field(0.3, ge=0.0)
    clearance_high: float = Field(2.0, gt=0.0)
    scan_min_range: float = Field(3.0, ge=0.0)
    scan_max_range: float = Field(25.0, gt=0.0)
    scan_cell: float = Field(1.0, gt=0.0)
    scan_start_band: float = Field(0.5, gt=0.0)
    scan_band: float = Field(0.1, gt=0.0)
    scan_rounds: int = Field(5, ge=1)
    scan_min_columns: int = Field(20, ge=3)
    scan_max_tilt_deg: float = Field(20.0, gt=0.0, lt=90.0)


class MclConfig(Section):
    particles_global: int = Field(20000, ge=1)  # drawn over every free cell at a map-wide start
    particles_local: int = Field(3000, ge=1)  # drawn within recovery.near_radius_m of a pose
    particles_min: int = Field(300, ge=1)  # KLD-sampling's bounds on the count after resampling
    particles_max: int = Field(20000, ge=1)
    kld_epsilon: float = Field(0.05, gt=0.0)  # KLD-sampling: the bound on the KL divergence ...
    kld_z: float = Field(2.326, gt=0.0)  # ... with probability 1 - delta (z quantile; 2.326: delta 0.01)
    bin_xy_m: float = Field(1.0, gt=0.0)  # KLD-sampling's histogram bins
    bin_yaw_deg: float = Field(10.0, gt=0.0)
    points: int = Field(256, ge=1)  # scan points (every k-th of the matcher's query points) that weigh particles
    likelihood_power: float = Field(0.2, gt=0.0, le=1.0)  # log-likelihood tempering (correlated endpoints)
    mode_xy_m: float = Field(3.0, gt=0.0)  # the main mode: particles this near the likeliest one
    mode_yaw_deg: float = Field(15.0, gt=0.0)
    converged_mass: float = Field(0.8, gt=0.0, le=1.0)  # converged when the main mode holds this share of the weight


class RecoveryConfig(Section):
    track_inlier_fraction: float = Field(0.65, ge=0.0, le=1.0)  # a match below: LOST
    track_min_score: float = 0.0  # per-point log-likelihood at the finest level below: LOST
    track_max_sigma_m: float = Field(0.5, gt=0.0)  # a match whose largest position sigma is above: LOST
    lost_scans: int = Field(2, ge=1)  # this many LOST scans in a row start RELOCALISING
    confirm_scans: int = Field(1, ge=1)  # scans tracked from a candidate, each passing the checks, before TRACKING
    auto: bool = True  # scans without an initial pose start RELOCALISING map-wide (False: NO_INITIAL_POSE)
    near_radius_m: float = Field(30.0, gt=0.0)  # the first relocalisation attempt searches this far from the last pose
    search: bool = True  # each relocalising scan also goes to the branch-and-bound search (matching/search.py)
    near_scans: int = Field(2, ge=1)  # MCL near the last good pose gives up for the whole map after this many scans
    mcl_max_scans: int = Field(30, ge=1)  # MCL gives up and starts over map-wide after this many scans


class RelocalizeConfig(Section):
    level: int = Field(0, ge=0)
    leaf: float = Field(2.0, gt=0.0)
    heights: int = Field(4, ge=1)
    point_voxel: float = Field(2.0, gt=0.0)
    max_points: int = Field(150, ge=10)
    above_ground: float = Field(0.3, ge=0.0)
    yaw_range_percentile: float = Field(50.0, gt=0.0, le=100.0)
    max_yaw_step_deg: float = Field(5.0, gt=0.0)
    space: Literal["ground", "free"] = "ground"
    max_candidates: int = Field(4, ge=1)
    window: float = Field(0.03, gt=0.0)
    distinct_m: float = Field(3.0, gt=0.0)
    distinct_deg: float = Field(10.0, gt=0.0)
    accept_margin: float = Field(0.1, ge=0.0)
    max_nodes: int = Field(2_000_000, ge=1)


def _nonnegative(n: int):
    def check(values: list[float]) -> list[float]:
        if len(values) != n or any(not v >= 0 for v in values):
            raise ValueError(f"expected {n} values >= 0")
        return values
    return check


class MotionConfig(Section):
    odometry_alpha: list[float] = [0.1, 0.01, 0.1, 0.01]
    velocity_alpha: list[float] = [0.01, 0.01, 0.01, 0.01, 0.01, 0.01]
    velocity_scale: list[float] = [1.0, 1.0]
    sigma_z: float = 0.1
    sigma_roll_pitch: float = 0.02
    floor_sigma_xy: float = 0.01
    floor_sigma_yaw: float = 0.005
    spot_turn_below: float = 0.2

    _odometry_alpha = field_validator("odometry_alpha")(_nonnegative(4))
    _velocity_alpha = field_validator("velocity_alpha")(_nonnegative(6))
    _velocity_scale = field_validator("velocity_scale")(_nonnegative(2))


class MatchingConfig(Section):
    """The sections the matching layer reads: the map, field, models, matcher, odometry, localizer, ground, global
    search, recovery and motion."""

    preprocess: PreprocessConfig = PreprocessConfig()
    map: MapConfig = MapConfig()
    field: FieldConfig = FieldConfig()
    model: ModelConfig = ModelConfig()
    beam: BeamConfig = BeamConfig()
    matcher: MatcherConfig = MatcherConfig()
    odometry: OdometryConfig = OdometryConfig()
    localizer: LocalizerConfig = LocalizerConfig()
    ground: GroundConfig = GroundConfig()
    mcl: MclConfig = MclConfig()
    recovery: RecoveryConfig = RecoveryConfig()
    relocalize: RelocalizeConfig = RelocalizeConfig()
    motion: MotionConfig = MotionConfig()


def load_sections(model: type[Section], path: str | Path | None) -> Section:
    """`model`'s defaults, overridden by the YAML file at `path`; an unknown or invalid key is CONFIG_INVALID."""
    if path is None:
        return model()
    try:
        data = yaml.safe_load(Path(path).read_text()) or {}
    except (OSError, yaml.YAMLError) as e:
        raise FieldlocError(Code.CONFIG_INVALID, f"{path}: cannot read YAML ({e})") from None
    if not isinstance(data, dict):
        raise FieldlocError(Code.CONFIG_INVALID, f"{path}: the top level must be a mapping")
    try:
        return model.model_validate(data)
    except ValidationError as e:
        err = e.errors()[0]
        key = ".".join(str(p) for p in err["loc"])
        what = "unknown key" if err["type"] == "extra_forbidden" else err["msg"]
        raise FieldlocError(Code.CONFIG_INVALID, f"{path}: {key}: {what}") from None
