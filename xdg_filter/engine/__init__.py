"""Fast XDG inference: prefix cache, locality scheduling, batching, pipelined input, score store."""

from xdg_filter.engine.engine import PairEngine, PairOutcome
from xdg_filter.engine.loader import FolderImages, ImageSource, MemoryImages
from xdg_filter.engine.schedule import Schedule, locality_order

__all__ = [
    "FolderImages",
    "ImageSource",
    "MemoryImages",
    "PairEngine",
    "PairOutcome",
    "Schedule",
    "locality_order",
]
