"""fieldloc.matching: SE(3), clouds and maps, the likelihood field, sensor and motion models, matcher, Localizer,
the ground map and the global search."""

from .beam import beam_log_likelihoods, beam_range_finder_model, expected_ranges
from .config import Config, load_config
from .errors import FieldlocError
from .field import FieldGrid, LikelihoodField
from .fieldcache import load_field
from .ground import GroundMap, level_scan, pose_on_ground
from .learn import learn_endpoint_parameters, learn_intrinsic_parameters
from .localizer import Estimate, Localizer
from .matcher import MatchResult, ScanMatcher
from .search import Candidate, SearchResult, global_search
from .sensor import endpoint_log_likelihood, endpoint_log_likelihoods, likelihood_field_range_finder_model

__all__ = ["Config", "load_config", "FieldlocError", "FieldGrid", "LikelihoodField", "load_field", "GroundMap",
           "level_scan", "pose_on_ground", "Estimate",
           "Localizer", "MatchResult", "ScanMatcher", "Candidate", "SearchResult", "global_search",
           "endpoint_log_likelihood", "endpoint_log_likelihoods", "likelihood_field_range_finder_model",
           "beam_log_likelihoods", "beam_range_finder_model", "expected_ranges", "learn_endpoint_parameters",
           "learn_intrinsic_parameters"]
