"""What torchrun told this process: its rank, the number of processes, its local GPU.

``torchrun`` sets ``WORLD_SIZE``, ``RANK`` and ``LOCAL_RANK``; without it (or with one process)
this is a single process of rank 0. The one place that reads those variables (no torch here).
"""

from __future__ import annotations

import os
from dataclasses import dataclass


@dataclass(frozen=True)
class Processes:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def who(self) -> str:
        """How error messages name this process."""
        if not self.distributed:
            return "xdg-filter"
        return f"xdg-filter (rank {self.rank} of {self.world_size})"


def from_environment() -> Processes:
    """The torchrun layout, or a single process when WORLD_SIZE is unset or 1."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size <= 1:
        return Processes()
    rank = int(os.environ.get("RANK", "0"))
    return Processes(rank, world_size, int(os.environ.get("LOCAL_RANK", "0")))
