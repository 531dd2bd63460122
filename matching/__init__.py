"""fieldloc.matching: SE(3), clouds and maps, the likelihood field, sensor and motion models, matcher, Localizer,
the ground map and the global search.

Its names load on first use (PEP 562): importing the package, or a light module of it such as `errors` or
`states`, does not pull in open3d or numba, so the robot-side client stays light."""

from importlib import import_module

_EXPORTS = {
    "beam": ["beam_log_likelihoods", "beam_range_finder_model", "expected_ranges"],
    "config": ["MatchingConfig", "load_sections"],
    "errors": ["FieldlocError"],
    "field": ["FieldGrid", "LikelihoodField"],
    "fieldcache": ["load_field"],
    "ground": ["GroundMap", "level_scan", "pose_on_ground"],
    "learn": ["learn_endpoint_parameters", "learn_intrinsic_parameters"],
    "localizer": ["Estimate", "Localizer"],
    "matcher": ["MatchResult", "ScanMatcher"],
    "search": ["Candidate", "SearchResult", "global_search"],
    "sensor": ["endpoint_log_likelihood", "endpoint_log_likelihoods", "likelihood_field_range_finder_model"],
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = list(_MODULE_OF)


def __getattr__(name: str):
    """An exported name, imported from its module the first time it is asked for."""
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
