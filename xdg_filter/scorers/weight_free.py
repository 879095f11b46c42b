"""The weight-free default of ``--scorer auto``: the conflict scorer, the geometric scorer past
a size where a first reconstruction costs hours.

Measured on every development and real scene (README, Scorers: the scene table), the conflict
scorer repairs what the geometric scorer repairs and the objects it does not; the geometric
scorer reads only the match graph, so it stays the choice for collections too large to map
twice. What ran, and why, is in ``name`` and ``note`` once :meth:`score` returns.
"""

from __future__ import annotations

from xdg_filter.defaults import CONFLICT_MAX_IMAGES
from xdg_filter.scorers.base import PairScores, ScoringInputs


class WeightFreeScorer:
    """``--scorer auto`` without weights: conflict up to ``max_images`` images, else geometric."""

    per_pair = False  # both judge pairs from the whole database

    def __init__(self, *, max_images: int = CONFLICT_MAX_IMAGES, num_threads: int = 1):
        self.max_images = max_images
        self.num_threads = num_threads
        self.name = "conflict"
        self.note = ""
        self.details: dict = {}

    def score(self, inputs: ScoringInputs) -> PairScores:
        images = {i for c in inputs.candidates for i in (c.image_id1, c.image_id2)}
        if len(images) <= self.max_images:
            from xdg_filter.scorers.conflict import ConflictScorer

            scorer = ConflictScorer(num_threads=self.num_threads)
            why = "no XDG weights found (see `xdg-filter weights`)"
        else:
            from xdg_filter.scorers.geometric import GeometricScorer

            scorer = GeometricScorer()
            why = (
                f"no XDG weights found, and the candidates span {len(images)} images "
                f"(> {self.max_images}): a first reconstruction of them would take hours, so "
                f"the graph-only geometric scorer ran (--scorer conflict maps anyway)"
            )
            if self.num_threads != 1:
                why += f"; --scorer-threads {self.num_threads} did not apply (nothing was mapped)"
        scores = scorer.score(inputs)
        self.name, self.note = scorer.name, f"{why}; {scorer.note}"
        self.details = dict(getattr(scorer, "details", {}))
        return scores
