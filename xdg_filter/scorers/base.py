"""The scorer protocol: candidate pairs (plus the image folder) -> p(match) keyed by pair_id.

A scorer knows nothing of the CLI and never edits the database. Every score is keyed by
COLMAP's ``pair_id`` (never by list position), so a dropped or reordered pair can never shift a
score onto the wrong pair.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

from xdg_filter.colmap.database import CandidatePair


@dataclass(frozen=True)
class ScoringInputs:
    """What a scorer may read: the candidates, the database they came from, the image folder.

    ``image_names`` maps every image id of the database (not only the candidates') to its name.
    """

    candidates: Sequence[CandidatePair]
    database: Path
    images: Path | None = None
    image_names: dict[int, str] = field(default_factory=dict)


@dataclass
class PairScores:
    """p(match) for scored candidates, keyed by pair_id.

    ``unscored`` lists candidates the scorer could not score (for example an unreadable image
    under ``--skip-unreadable``) with the reason; the pipeline keeps those pairs untouched and
    lists them in the report. ``warnings``: what the scorer noticed about its input that
    the user should know (printed with the summary, listed in ``--json``).
    """

    p_match: dict[int, float]
    unscored: dict[int, str] = field(default_factory=dict)
    # What the user should know about the input, for the summary (the pipeline prints them).
    warnings: list[str] = field(default_factory=list)


@runtime_checkable
class Scorer(Protocol):
    """Turns candidate pairs into p(match) in [0, 1]; 1 means "same surface, keep"."""

    name: str

    def score(self, inputs: ScoringInputs) -> PairScores: ...
