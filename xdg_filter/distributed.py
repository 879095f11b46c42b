"""Scoring one database with many torchrun workers (job arrays: ``scorers/shard.py``).

Workers split the candidates as ``--shard`` does (contiguous blocks of the graph's locality
order, so a worker's pairs share images and the per-image cache pays off); only per-pair
scorers can be split. Every rank lists the candidates read-only, scores its block, and the
scores are gathered on every rank (``all_gather_object``); rank 0 alone then decides, edits,
maps and reports. A rank that fails exits non-zero, torchrun stops the others, and rank 0
never reaches the edit: no partial edit is possible.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from xdg_filter.errors import UsageError
from xdg_filter.graph import partition_pairs
from xdg_filter.launch import from_environment
from xdg_filter.scorers.base import PairScores, Scorer, ScoringInputs
from xdg_filter.scorers.shard import check_splittable


@dataclass(frozen=True)
class Worker:
    rank: int
    world_size: int
    local_rank: int

    @classmethod
    def from_env(cls) -> Worker | None:
        """The torchrun worker this process is, or None outside torchrun (or with 1 worker)."""
        processes = from_environment()
        if not processes.distributed:
            return None
        return cls(processes.rank, processes.world_size, processes.local_rank)

    @property
    def device(self) -> str:
        import torch

        return f"cuda:{self.local_rank}" if torch.cuda.is_available() else "cpu"

    def init(self) -> None:
        import torch
        import torch.distributed as dist

        if not dist.is_initialized():
            backend = "nccl" if torch.cuda.is_available() else "gloo"
            try:
                dist.init_process_group(backend=backend)
            except ValueError as err:  # MASTER_ADDR or MASTER_PORT missing: not torchrun's
                raise UsageError(
                    f"torch.distributed cannot start ({err}); launch with torchrun, or unset "
                    "WORLD_SIZE to run one process"
                ) from None
            if backend == "nccl":
                torch.cuda.set_device(self.local_rank)

    def close(self) -> None:
        """Destroy the process group before the interpreter exits: left to finalisation, gloo's
        worker thread can free a finished collective's tensors after Python is gone and abort
        the process (SIGABRT, "terminate called without an active exception")."""
        import torch.distributed as dist

        if dist.is_initialized():
            dist.destroy_process_group()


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
