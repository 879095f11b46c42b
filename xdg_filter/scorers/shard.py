"""Splitting the candidates into slices, and the shard file format (``--shard K/N``).

A slice is a contiguous block of the graph's locality order (:func:`shard_of`), so a job's pairs
share images and the per-image cache pays off; torchrun workers split the same way. Only
per-pair scorers (XDG, score files) can be split; a scorer that looks at the whole graph
(geometric) cannot, and is refused. A slice's score file starts with a ``# xdg-filter shard
K/N candidates=... fingerprint=...`` line, so that applying the merged slices detects a
missing, doubled or stale one (:func:`xdg_filter.scorers.file.check_shards`).
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Sequence
from dataclasses import dataclass

from xdg_filter.colmap.database import CandidatePair
from xdg_filter.errors import UsageError
from xdg_filter.graph import partition_pairs
from xdg_filter.scorers.base import PairScores, Scorer, ScoringInputs

SHARD_HEADER = "# xdg-filter shard"


def candidates_fingerprint(candidates: Sequence[CandidatePair]) -> str:
    """Identifies a candidate set: shards scored for another set must not be merged."""
    digest = hashlib.sha256()
    for c in sorted(candidates, key=lambda c: c.pair_id):
        digest.update(f"{c.pair_id}:{c.name1}:{c.name2};".encode())
    return digest.hexdigest()[:16]


MAX_SHARDS = 1_000_000


def shard_of(
    candidates: Sequence[CandidatePair], image_ids: Sequence[int], index: int, count: int
) -> list[CandidatePair]:
    """The candidates of block ``index`` (0-based) of ``count``, in database order."""
    assignment = partition_pairs(image_ids, [(c.image_id1, c.image_id2) for c in candidates], count)
    return [c for c, part in zip(candidates, assignment.tolist(), strict=True) if part == index]


def check_splittable(scorer: Scorer) -> None:
    if not getattr(scorer, "per_pair", False):
        raise UsageError(
            f"the {scorer.name} scorer judges each pair from the whole match graph, so its work "
            "cannot be split across workers; run it in one process (it is fast)"
        )


@dataclass(frozen=True)
class ShardSpec:
    index: int  # 0-based
    count: int

    @classmethod
    def parse(cls, text: str) -> ShardSpec:
        """``K/N`` with 1 <= K <= N, as a scheduler's job-array index reads."""
        try:
            k, n = (int(x) for x in text.split("/"))
        except ValueError:
            raise UsageError(f"--shard {text!r}: expected K/N, e.g. 3/8") from None
        if not 1 <= k <= n:
            raise UsageError(f"--shard {text}: need 1 <= K <= N")
        if n > MAX_SHARDS:  # the block arithmetic of graph.partition_pairs stays in int64
            raise UsageError(f"--shard {text}: at most {MAX_SHARDS:,} slices")
        return cls(k - 1, n)

    def header(self, candidates: Sequence[CandidatePair]) -> str:
        return (
            f"{SHARD_HEADER} {self.index + 1}/{self.count} "
            f"candidates={len(candidates)} fingerprint={candidates_fingerprint(candidates)}"
        )


class ShardScorer:
    """Scores only one shard's candidates (the rest are left to the other shards)."""

    per_pair = True

    def __init__(self, scorer: Scorer, shard: ShardSpec):
        check_splittable(scorer)
        self.scorer, self.shard = scorer, shard
        self.name = scorer.name
        self.note = f"shard {shard.index + 1}/{shard.count}; {getattr(scorer, 'note', '')}"

    @property
    def details(self) -> dict:
        return getattr(self.scorer, "details", {})

    def score(self, inputs: ScoringInputs) -> PairScores:
        mine = shard_of(
            inputs.candidates, list(inputs.image_names), *dataclasses.astuple(self.shard)
        )
        return self.scorer.score(dataclasses.replace(inputs, candidates=mine))
