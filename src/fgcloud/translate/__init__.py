"""Translate: format conversion, point selection and reprojection as one streamed pipeline stage."""

from fgcloud.translate.selection import Selection, parse_ranges, parse_returns
from fgcloud.translate.stage import TranslateConfig, TranslateReport, TranslateStage, run_translate, translate_config

__all__ = ["Selection", "TranslateConfig", "TranslateReport", "TranslateStage", "parse_ranges", "parse_returns",
           "run_translate", "translate_config"]
