"""Per-image prefix cache: each image's tokens after block ``alt_start``, in both roles.

Blocks 0 .. alt_start-1 see one image alone, and block alt_start differs between images only by
the camera token that replaced the cls token (reference or other view), so its output can be
kept per (image, role): an entry is a (2, N, C) fp32 tensor, role 0 = reference view. The
residual stream is fp32 even under autocast, so entries are kept in fp32 (the DA3 notes, §5).

Eviction follows Belady's rule -- drop the entry whose next use is farthest away -- which is
optimal when the future is known, as it is here (``Schedule.next_use``). Entries with no future
use are dropped at once, so with a schedule in locality order the cache holds only the images
whose pairs are still open.
"""

from __future__ import annotations

from collections.abc import Callable

from torch import Tensor


class PrefixCache:
    def __init__(self, budget_bytes: int, next_use: Callable[[str, int], float]):
        """``next_use(name, now)``: the first step after ``now`` that needs ``name`` (or inf)."""
        self.budget_bytes = budget_bytes
        self.next_use = next_use
        self._entries: dict[str, Tensor] = {}
        self.bytes = 0
        self.peak_bytes = 0
        self.computed = 0  # entries computed (first time or again after an eviction)
        self.evicted = 0  # entries dropped while still needed later

    def __contains__(self, name: str) -> bool:
        return name in self._entries

    def __len__(self) -> int:
        return len(self._entries)

    def get(self, name: str) -> Tensor:
        return self._entries[name]

    def put(self, name: str, tokens: Tensor) -> None:
        """Store a freshly computed entry; ``settle`` then enforces the budget."""
        self.computed += 1
        if name in self._entries:
            self.bytes -= _nbytes(self._entries[name])
        self._entries[name] = tokens
        self.bytes += _nbytes(tokens)

    def settle(self, now: int) -> None:
        """After step ``now``: drop finished entries, then the farthest-needed ones until the
        cache fits its budget."""
        upcoming = {name: self.next_use(name, now) for name in self._entries}
        for name in sorted(upcoming, key=upcoming.get, reverse=True):
            finished = upcoming[name] == float("inf")
            if not finished and self.bytes <= self.budget_bytes:
                break
            self.evicted += not finished
            self.bytes -= _nbytes(self._entries.pop(name))
        self.peak_bytes = max(self.peak_bytes, self.bytes)


def _nbytes(tensor: Tensor) -> int:
    return tensor.numel() * tensor.element_size()
