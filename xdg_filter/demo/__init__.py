"""The built-in demo: a rendered scene with two identical buildings and known doppelgangers."""

from xdg_filter.demo.build import DemoScene, build_demo, write_known_scores
from xdg_filter.demo.fold import FoldReport, fold_report

__all__ = ["DemoScene", "FoldReport", "build_demo", "fold_report", "write_known_scores"]
