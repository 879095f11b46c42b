"""xdg-filter: remove doppelganger pairs from a COLMAP match graph before mapping.

The public API: :func:`filter_database` (one filter run), :func:`undo`, the scorers
(:func:`make_scorer`), and ``XDGClassifier`` (the pure-torch network).
"""

from __future__ import annotations

__version__ = "0.1.0"

from xdg_filter.colmap.edit import RemoveMode  # noqa: E402
from xdg_filter.pipeline import FilterOptions, undo  # noqa: E402
from xdg_filter.pipeline import run as filter_database  # noqa: E402
from xdg_filter.scorers import (  # noqa: E402
    FileScorer,
    PairScores,
    Scorer,
    ScorerOptions,
    ScoringInputs,
    make_scorer,
)


def __getattr__(name: str):
    # XDGClassifier pulls in torch (1.5 s); import it only when asked for.
    if name == "XDGClassifier":
        from xdg_filter.model.xdg import XDGClassifier

        return XDGClassifier
    raise AttributeError(f"module 'xdg_filter' has no attribute {name!r}")


__all__ = [
    "XDGClassifier",
    "FilterOptions",
    "RemoveMode",
    "filter_database",
    "undo",
    "FileScorer",
    "PairScores",
    "Scorer",
    "ScorerOptions",
    "ScoringInputs",
    "make_scorer",
    "__version__",
]
