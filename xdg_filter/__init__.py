"""xdg-filter: remove doppelganger pairs from a COLMAP match graph before mapping.

The public API: :func:`filter_database` (one filter run), :func:`undo`, the scorers
(:func:`make_scorer`), and ``XDGClassifier`` (the pure-torch network). Each loads on first
use, so ``import xdg_filter`` itself is light (the console script can then catch a Ctrl-C
while the command is still loading: :mod:`xdg_filter.console`).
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

# public name -> (module, attribute); imported on first use (PEP 562)
_PUBLIC = {
    "XDGClassifier": ("xdg_filter.model.xdg", "XDGClassifier"),  # pulls in torch (1.5 s)
    "FilterOptions": ("xdg_filter.pipeline", "FilterOptions"),
    "RemoveMode": ("xdg_filter.colmap.edit", "RemoveMode"),
    "filter_database": ("xdg_filter.pipeline", "run"),
    "undo": ("xdg_filter.pipeline", "undo"),
    "FileScorer": ("xdg_filter.scorers", "FileScorer"),
    "PairScores": ("xdg_filter.scorers", "PairScores"),
    "Scorer": ("xdg_filter.scorers", "Scorer"),
    "ScorerOptions": ("xdg_filter.scorers", "ScorerOptions"),
    "ScoringInputs": ("xdg_filter.scorers", "ScoringInputs"),
    "make_scorer": ("xdg_filter.scorers", "make_scorer"),
}


def __getattr__(name: str):
    if name not in _PUBLIC:
        raise AttributeError(f"module 'xdg_filter' has no attribute {name!r}")
    import importlib

    module, attribute = _PUBLIC[name]
    value = getattr(importlib.import_module(module), attribute)
    globals()[name] = value  # the next lookup is a plain attribute
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_PUBLIC])


__all__ = [*_PUBLIC, "__version__"]
