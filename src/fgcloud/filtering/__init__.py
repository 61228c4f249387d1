"""Noise and outlier filtering: the paper's Algorithm 1 and the detectors for ALS noise (``detectors``)."""

from fgcloud.filtering.detectors import AUTO, METHODS, NoiseConfig, detect_array, parse_methods
from fgcloud.filtering.outlier import FilterConfig, GaussianModel, classify, filter_array, fit_model, local_statistics
from fgcloud.filtering.stage import Action, FilterReport, FilterRun, auto_radius, run_filter

__all__ = [
    "AUTO",
    "METHODS",
    "NoiseConfig",
    "detect_array",
    "parse_methods",
    "Action",
    "FilterConfig",
    "FilterReport",
    "FilterRun",
    "GaussianModel",
    "auto_radius",
    "classify",
    "filter_array",
    "fit_model",
    "local_statistics",
    "run_filter",
]
