"""xdg-filter: remove doppelganger pairs from a COLMAP match graph before mapping.

The public API: :func:`filter_database` (one filter run), :func:`undo`, the scorers
(:func:`make_scorer`), and ``XDGClassifier`` (the pure-torch network).
"""

from __future__ import annotations

# zlib must be loaded before pycolmap: with pycolmap 4.2.1's wheel loaded first, every later
# deflate in the process (a cv2 or Pillow PNG write, gzip) aborts with "free(): invalid
# pointer" (measured with CPython 3.11's shared zlib module). Loaded here, before any of our
# modules can import pycolmap; a script that imported pycolmap first is warned.
import sys  # noqa: E402
import warnings  # noqa: E402
import zlib  # noqa: F401, E402

_loaded = list(sys.modules)  # in import order
if "pycolmap" in _loaded and _loaded.index("pycolmap") < _loaded.index("zlib"):
    warnings.warn(
        "pycolmap was imported before zlib: with pycolmap 4.2.1 a PNG write (the HTML report, "
        "--graph-png, the demo) can then abort the process; import xdg_filter (or zlib) before "
        "pycolmap",
        RuntimeWarning,
        stacklevel=2,
    )
del _loaded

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
