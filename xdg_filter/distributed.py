"""Scoring one database with many workers: torchrun ranks, or ``--shard K/N`` job arrays.

Both split the candidates the same way (:func:`shard_of`): contiguous blocks of the graph's
locality order, so a worker's pairs share images and the per-image cache pays off. Only
per-pair scorers (XDG, score files) can be split; a scorer that looks at the whole graph
(geometric) cannot, and is refused.

Under torchrun every rank lists the candidates read-only, scores its block, and the scores are
gathered on every rank (``all_gather_object``); rank 0 alone then decides, edits, maps and
reports. A rank that fails exits non-zero, torchrun stops the others, and rank 0 never reaches
the edit: no partial edit is possible.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from collections.abc import Sequence
from dataclasses import dataclass

from xdg_filter.colmap.database import CandidatePair
from xdg_filter.errors import ExitCode, XdgFilterError
from xdg_filter.graph import partition_pairs
from xdg_filter.scorers.base import PairScores, Scorer, ScoringInputs

SHARD_HEADER = "# xdg-filter shard"


def candidates_fingerprint(candidates: Sequence[CandidatePair]) -> str:
    """Identifies a candidate set: shards scored for another set must not be merged."""
    digest = hashlib.sha256()
    for c in sorted(candidates, key=lambda c: c.pair_id):
        digest.update(f"{c.pair_id}:{c.name1}:{c.name2};".encode())
    return digest.hexdigest()[:16]


def shard_of(
    candidates: Sequence[CandidatePair], image_ids: Sequence[int], index: int, count: int
) -> list[CandidatePair]:
    """The candidates of block ``index`` (0-based) of ``count``, in database order."""
    assignment = partition_pairs(image_ids, [(c.image_id1, c.image_id2) for c in candidates], count)
    return [c for c, part in zip(candidates, assignment.tolist(), strict=True) if part == index]


def check_splittable(scorer: Scorer) -> None:
    if not getattr(scorer, "per_pair", False):
        raise XdgFilterError(
            f"the {scorer.name} scorer judges each pair from the whole match graph, so its work "
            "cannot be split across workers; run it in one process (it is fast)",
            ExitCode.USAGE,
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
            raise XdgFilterError(
                f"--shard {text!r}: expected K/N, e.g. 3/8", ExitCode.USAGE
            ) from None
        if not 1 <= k <= n:
            raise XdgFilterError(f"--shard {text}: need 1 <= K <= N", ExitCode.USAGE)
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


@dataclass(frozen=True)
class Worker:
    rank: int
    world_size: int
    local_rank: int

    @classmethod
    def from_env(cls) -> Worker | None:
        """The torchrun worker this process is, or None outside torchrun (or with 1 worker)."""
        world = int(os.environ.get("WORLD_SIZE", "1"))
        if world <= 1:
            return None
        return cls(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")))

    @property
    def device(self) -> str:
        import torch

        return f"cuda:{self.local_rank}" if torch.cuda.is_available() else "cpu"

    def init(self) -> None:
        import torch
        import torch.distributed as dist

        if not dist.is_initialized():
            backend = "nccl" if torch.cuda.is_available() else "gloo"
            dist.init_process_group(backend=backend)
            if backend == "nccl":
                torch.cuda.set_device(self.local_rank)


class DistributedScorer:
    """Each torchrun rank scores its block; every rank gets all scores back."""

    per_pair = True

    def __init__(self, scorer: Scorer, worker: Worker):
        check_splittable(scorer)
        self.scorer, self.worker = scorer, worker
        self.name = scorer.name
        self.shared_images = 0.0

    @property
    def note(self) -> str:
        return (
            f"{self.worker.world_size} workers, {self.shared_images:.0%} of the images encoded "
            f"by more than one; {getattr(self.scorer, 'note', '')}"
        )

    @property
    def details(self) -> dict:
        return {
            **getattr(self.scorer, "details", {}),  # this rank's scorer: precision, threads
            "workers": self.worker.world_size,
            "images_on_several_workers": self.shared_images,
        }

    def score(self, inputs: ScoringInputs) -> PairScores:
        import torch.distributed as dist

        from xdg_filter.graph import images_on_several_parts

        pairs = [(c.image_id1, c.image_id2) for c in inputs.candidates]
        assignment = partition_pairs(list(inputs.image_names), pairs, self.worker.world_size)
        self.shared_images = images_on_several_parts(pairs, assignment)
        mine = [
            c
            for c, part in zip(inputs.candidates, assignment.tolist(), strict=True)
            if part == self.worker.rank
        ]
        part = self.scorer.score(dataclasses.replace(inputs, candidates=mine))
        gathered: list = [None] * self.worker.world_size
        dist.all_gather_object(gathered, (part.p_match, part.unscored))
        merged = PairScores(p_match={}, unscored={})
        for p_match, unscored in gathered:
            merged.p_match.update(p_match)
            merged.unscored.update(unscored)
        return merged
