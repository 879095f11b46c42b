"""Scorers: candidate pairs -> p(match) keyed by pair_id. ``make_scorer`` picks one by name."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from xdg_filter.defaults import DEFAULT_RESOLUTION
from xdg_filter.errors import ScoresError
from xdg_filter.scorers.base import PairScores, Scorer, ScoringInputs
from xdg_filter.scorers.file import FileScorer

SCORER_NAMES = ("auto", "xdg", "geometric", "conflict", "file")


@dataclass
class ScorerOptions:
    """Everything any scorer may need, as the CLI collected it."""

    scores: Sequence[Path] = ()
    weights: Path | None = None
    device: str = "auto"
    batch_size: int | None = None
    resolution: int = DEFAULT_RESOLUTION
    skip_unreadable: bool = False
    dtype: str = "auto"
    # The fast engine (xdg_filter/engine): prefix-cache bound, score store, compile, decoders.
    cache_mem: int | None = None  # bytes; None: a quarter of the free memory
    no_score_cache: bool = False
    score_cache: Path | None = None  # None: DATABASE.xdg-scores.sqlite
    compile: bool | None = None  # None: when it pays (the engine's rule)
    decode_workers: int | None = None  # image decoding threads
    # The conflict scorer's private mappings: 1 thread gives the same scores on every run
    # (pycolmap's multi-threaded mapper does not); more is faster on large collections.
    scorer_threads: int = 1


def make_scorer(name: str, options: ScorerOptions) -> Scorer:
    """``auto``: the score files when given, else XDG when its weights are found, else the
    weight-free default (:class:`~xdg_filter.scorers.weight_free.WeightFreeScorer`: the
    conflict scorer, the geometric scorer past ``CONFLICT_MAX_IMAGES`` images)."""
    if name not in SCORER_NAMES:
        raise ScoresError(f"unknown scorer {name!r}; choose one of {', '.join(SCORER_NAMES)}")
    if name == "file" or (name == "auto" and options.scores):
        return FileScorer(options.scores)
    if options.scores:
        raise ScoresError(f"--scores files are only read by --scorer file (not {name})")
    if name == "conflict":
        from xdg_filter.scorers.conflict import ConflictScorer

        return ConflictScorer(num_threads=options.scorer_threads)
    if name == "geometric":
        from xdg_filter.scorers.geometric import GeometricScorer

        return GeometricScorer()
    if name == "auto" and not xdg_weights_found(options):
        from xdg_filter.scorers.weight_free import WeightFreeScorer

        return WeightFreeScorer(num_threads=options.scorer_threads)
    from xdg_filter.scorers.xdg import XDGScorer  # torch: imported only when needed

    return XDGScorer.from_options(options, required=True)


def xdg_weights_found(options: ScorerOptions) -> bool:
    from xdg_filter.weights import find_weights

    return find_weights(options.weights) is not None


__all__ = ["PairScores", "Scorer", "ScoringInputs", "ScorerOptions", "FileScorer", "make_scorer"]
