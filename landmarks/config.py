"""landmarks' part of the typed configuration: the sighting noise, the landmark map and association, the fusion;
`FusedConfig` is matching's sections with these (what the fused tracker reads)."""

from fieldloc.matching.config import MatchingConfig, Section


class SightingNoise(Section):
    bias: float = 0.0
    sigma: float
    sigma_correlated: float = 0.0
    tau: float = 10.0


class LandmarksConfig(Section):
    map: str | None = None
    map_sigma_min: float = 0.001
    range: SightingNoise = SightingNoise(sigma=0.1)
    bearing: SightingNoise = SightingNoise(sigma=0.03)
    elevation: SightingNoise = SightingNoise(sigma=0.03)
    range_sigma_per_m: float = 0.0
    range_relative: bool = False
    adapt_count: float = 400.0
    noise_spread: str = "trimmed"
    offset_state: bool = True
    offset_sigma: list[float] = [0.01, 0.01]
    lever_sigma: float = 0.0
    range_slope_sigma: float = 0.0
    range_by_bearing: list[float] = [0.0, 0.0]
    range_by_bearing_fit: bool = True
    common_state: bool = True
    common_sigma: list[float] = [0.0, 0.005]
    common_tau: list[float] = [10.0, 10.0]
    common_fast_sigma: list[float] = [0.0, 0.0]
    common_fast_fit: bool = True
    latency: float = 0.0
    latency_fit: bool = True
    huber_k: float = 2.0
    gate_chi2: float = 9.21
    ambiguity_ratio: float = 0.1
    reassociate: bool = True
    reassociate_chi2: float = 1000.0
    z_det: float = 0.95
    z_fp: float = 0.05
    r_max: float = 10.0


class FusionConfig(Section):
    enabled: bool = False
    odometry_gate_chi2: float = 22.46
    relinearize_threshold: float = 0.01
    relinearize_skip: int = 10
    lag: float = 1.0
    adapt_motion: bool = False



class FusedConfig(MatchingConfig):
    """matching's sections and landmarks': what the smoother and the fused tracker read."""

    landmarks: LandmarksConfig = LandmarksConfig()
    fusion: FusionConfig = FusionConfig()
