"""The one typed configuration of fieldloc; defaults equal configs/default.yaml, a YAML file overrides them."""

from pathlib import Path

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError, field_validator

from .errors import FieldlocError


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class PreprocessConfig(_Section):
    min_range: float = 1.5
    max_range: float = 80.0
    max_points: int = 500_000


class MapConfig(_Section):
    voxel: float = 0.2
    every: int = 2
    offset: int = 0


class FieldLevel(_Section):
    resolution: float
    sigma_hit: float


class FieldConfig(_Section):
    levels: list[FieldLevel] = [FieldLevel(resolution=r, sigma_hit=r) for r in (2.0, 1.0, 0.5, 0.2)]
    truncation_sigmas: float = 5.0
    block: int = 8

    @field_validator("levels")
    @classmethod
    def _coarse_to_fine(cls, levels: list[FieldLevel]) -> list[FieldLevel]:
        if not levels:
            raise ValueError("at least one level is needed")
        if any(a.resolution < b.resolution for a, b in zip(levels, levels[1:])):
            raise ValueError("levels must go from coarse to fine")
        return levels


class ModelConfig(_Section):
    z_hit: float = 0.9
    z_rand: float = 0.1
    z_max: float = 80.0


class MatcherConfig(_Section):
    query_voxel: float = 1.0
    max_iterations: int = 30
    lambda_init: float = 1e-3
    min_step: float = 5e-4
    inlier_sigmas: float = 3.0
    covariance_inflation: float = 6.5
    count_weight_power: float = 0.5
    coarse_spacing: float = 0.25


class OdometryConfig(_Section):
    voxel_size: float = 0.8
    max_range: float = 80.0
    min_range: float = 1.5


class LocalizerConfig(_Section):
    lost_inlier_fraction: float = 0.3


class Config(_Section):
    preprocess: PreprocessConfig = PreprocessConfig()
    map: MapConfig = MapConfig()
    field: FieldConfig = FieldConfig()
    model: ModelConfig = ModelConfig()
    matcher: MatcherConfig = MatcherConfig()
    odometry: OdometryConfig = OdometryConfig()
    localizer: LocalizerConfig = LocalizerConfig()


def load_config(path: str | Path | None = None) -> Config:
    """The defaults, overridden by the YAML file at `path`; an unknown or invalid key is a CONFIG_INVALID error."""
    if path is None:
        return Config()
    try:
        data = yaml.safe_load(Path(path).read_text()) or {}
    except (OSError, yaml.YAMLError) as e:
        raise FieldlocError("CONFIG_INVALID", f"{path}: cannot read YAML ({e})") from None
    if not isinstance(data, dict):
        raise FieldlocError("CONFIG_INVALID", f"{path}: the top level must be a mapping")
    try:
        return Config.model_validate(data)
    except ValidationError as e:
        err = e.errors()[0]
        key = ".".join(str(p) for p in err["loc"])
        what = "unknown key" if err["type"] == "extra_forbidden" else err["msg"]
        raise FieldlocError("CONFIG_INVALID", f"{path}: {key}: {what}") from None


def config_to_yaml(config: Config) -> str:
    """The configuration as YAML (for writing a fitted or effective config)."""
    return yaml.safe_dump(config.model_dump(), sort_keys=False)
