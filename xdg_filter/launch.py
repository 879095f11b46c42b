"""What torchrun told this process: its rank, the number of processes, its local GPU.

``torchrun`` sets ``WORLD_SIZE``, ``RANK`` and ``LOCAL_RANK``; without it (or with one process)
this is a single process of rank 0. The one place that reads those variables (no torch here).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from xdg_filter.errors import UsageError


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
    """The torchrun layout, or a single process when WORLD_SIZE is unset or 1.

    Values torchrun would never set (not a whole number, a rank outside the world) are a
    UsageError: they raised ValueError with a traceback, and a rank past the world size waited
    in torch's rendezvous for ever, deaf to SIGTERM.
    """
    world_size = _whole_number("WORLD_SIZE", "1")
    if world_size <= 1:
        return Processes()
    rank, local_rank = _whole_number("RANK", "0"), _whole_number("LOCAL_RANK", "0")
    if not 0 <= rank < world_size or local_rank < 0:
        raise UsageError(
            f"RANK={rank} and LOCAL_RANK={local_rank} do not fit WORLD_SIZE={world_size} "
            "(torchrun sets them; outside torchrun, unset WORLD_SIZE)"
        )
    return Processes(rank, world_size, local_rank)


def _whole_number(name: str, default: str) -> int:
    text = os.environ.get(name, default)
    try:
        return int(text)
    except ValueError:
        raise UsageError(
            f"the environment variable {name}={text!r} is not a whole number (torchrun sets it; "
            "outside torchrun, unset WORLD_SIZE, RANK and LOCAL_RANK)"
        ) from None
