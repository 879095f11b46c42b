"""Pair scheduling for prefix-cache reuse: which pairs run together, and in what order.

Every pair needs both images' cached prefixes, so the order of pairs decides how many prefixes
must be alive at once. Images are laid out by reverse Cuthill-McKee (a breadth-first order that
keeps graph neighbours close, minimising the bandwidth of the pair graph's adjacency matrix),
and pairs are run in order of their later image: once image j arrives, all its pairs with
earlier images run, and an image is finished once its last neighbour has arrived. A cache that
holds about ``bandwidth + 1`` images then never recomputes a prefix. Database order (by image
id) is often a capture order already, but matching by retrieval or exhaustive matching of
several sequences is not; the layout costs O(pairs log pairs) and nothing on the device.
"""

from __future__ import annotations

import bisect
from collections import defaultdict
from collections.abc import Sequence

from xdg_filter import graph


def image_layout(pairs: Sequence[tuple[str, str]]) -> list[str]:
    """Every image of ``pairs`` once, neighbours close together (reverse Cuthill-McKee)."""
    images = {name for pair in pairs for name in pair}
    return graph.locality_order(images, pairs)[::-1]


def locality_order(pairs: Sequence[tuple[str, str]]) -> list[int]:
    """Indices into ``pairs`` in the order to run them: by the layout position of the later
    image, then of the earlier one."""
    position = {name: i for i, name in enumerate(image_layout(pairs))}

    def key(index: int) -> tuple[int, int]:
        a, b = position[pairs[index][0]], position[pairs[index][1]]
        return (max(a, b), min(a, b))

    return sorted(range(len(pairs)), key=key)


class Schedule:
    """Pairs cut into batches in locality order, and when each image is next needed."""

    def __init__(self, pairs: Sequence[tuple[str, str]], batch_size: int):
        if batch_size < 1:
            raise ValueError(f"batch size must be at least 1, not {batch_size}")
        order = locality_order(pairs)
        self.batches: list[list[int]] = [
            order[i : i + batch_size] for i in range(0, len(order), batch_size)
        ]
        self._uses: dict[str, list[int]] = defaultdict(list)
        for number, batch in enumerate(self.batches):
            for name in {name for index in batch for name in pairs[index]}:
                self._uses[name].append(number)

    def next_use(self, name: str, after: int) -> float:
        """The first batch after batch ``after`` that needs ``name``; infinity if none does."""
        uses = self._uses.get(name, [])
        i = bisect.bisect_right(uses, after)
        return uses[i] if i < len(uses) else float("inf")

    def first_need_order(self) -> list[str]:
        """Every image once, in the order the batches first need it (the decode order)."""
        return sorted(self._uses, key=lambda name: self._uses[name][0])
