"""Noise and outlier filtering (the paper's Algorithm 1)."""

from fgcloud.filtering.outlier import FilterConfig, GaussianModel, classify, filter_array, fit_model, local_statistics
from fgcloud.filtering.run import Action, FilterReport, FilterRun, auto_radius, run_filter

__all__ = [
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
