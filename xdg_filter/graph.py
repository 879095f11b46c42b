"""The match graph as plain numpy: connected components and what filtering does to them.

Nodes are COLMAP image ids, edges are pairs. Pure numpy (no SQLite, no torch): this runs on
a million pairs in well under a second.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np


def component_labels(image_ids: Sequence[int], edges: Iterable[tuple[int, int]]) -> np.ndarray:
    """Label each image in ``image_ids`` with its connected component (labels 0..C-1).

    Union-find with path halving over the edges; edges whose images are not in ``image_ids``
    are an error (a pair that names an unknown image is a corrupt database, not a node to add).
    """
    ids = np.asarray(image_ids, dtype=np.int64)
    index = {int(i): k for k, i in enumerate(ids)}
    parent = np.arange(len(ids))

    def find(k: int) -> int:
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    for a, b in edges:
        ra, rb = find(index[int(a)]), find(index[int(b)])
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    roots = np.array([find(k) for k in range(len(ids))], dtype=np.int64)
    _, labels = np.unique(roots, return_inverse=True)
    return labels


@dataclass(frozen=True)
class Components:
    """Connected components of a match graph: image ids per component, largest first."""

    members: tuple[tuple[int, ...], ...]

    @property
    def sizes(self) -> list[int]:
        return [len(m) for m in self.members]

    @property
    def isolated(self) -> list[int]:
        """Images without any pair in the graph."""
        return [m[0] for m in self.members if len(m) == 1]

    def component_of(self) -> dict[int, int]:
        """image id -> index of its component in ``members``."""
        return {i: c for c, m in enumerate(self.members) for i in m}


def connected_components(image_ids: Sequence[int], edges: Iterable[tuple[int, int]]) -> Components:
    """Components of the graph on ``image_ids``, sorted by size (desc), then by smallest id."""
    ids = np.asarray(image_ids, dtype=np.int64)
    if len(ids) == 0:
        return Components(())
    labels = component_labels(ids, edges)
    groups: dict[int, list[int]] = {}
    for image_id, label in zip(ids.tolist(), labels.tolist(), strict=True):
        groups.setdefault(label, []).append(image_id)
    members = sorted((tuple(sorted(g)) for g in groups.values()), key=lambda m: (-len(m), m[0]))
    return Components(tuple(members))


def splits(before: Components, after: Components) -> list[tuple[int, list[int]]]:
    """Components of ``before`` that ``after`` breaks apart.

    Returns (index in before, sizes of the pieces, largest first) for each broken component.
    """
    where_after = after.component_of()
    broken = []
    for index, members in enumerate(before.members):
        pieces: dict[int, int] = {}
        for image_id in members:
            c = where_after[image_id]
            pieces[c] = pieces.get(c, 0) + 1
        if len(pieces) > 1:
            broken.append((index, sorted(pieces.values(), reverse=True)))
    return broken
