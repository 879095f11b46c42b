"""The match graph as plain numpy: connected components and what filtering does to them.

Nodes are COLMAP image ids, edges are pairs. Pure numpy (no SQLite, no torch): this runs on
a million pairs in well under a second.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Hashable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np


def node_labels(num_nodes: int, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Component label (the smallest node id) of every node, by hooking and pointer jumping.

    Each round hooks the larger root of every unfinished edge onto the smaller one, then
    compresses paths fully; edges inside one component drop out. Rounds are O(live edges), and
    the live edges shrink geometrically in practice, so the total is about linear.
    Deterministic: the result (smallest id per component) does not depend on edge order.
    """
    parent = np.arange(num_nodes, dtype=np.int64)
    while u.size:
        ru, rv = parent[u], parent[v]
        live = ru != rv
        if not live.any():
            break
        u, v, ru, rv = u[live], v[live], ru[live], rv[live]
        low, high = np.minimum(ru, rv), np.maximum(ru, rv)
        # Any one of several writes to parent[high] wins; all point lower, so no cycle forms.
        parent[high] = low
        while True:
            grand = parent[parent]
            if np.array_equal(grand, parent):
                break
            parent = grand
    # Hooking onto an arbitrary smaller root can leave a component's label above its minimum
    # id only if the minimum was hooked; it never is (it has nothing lower), so label = min.
    return parent


def component_labels(image_ids: Sequence[int], edges: Iterable[tuple[int, int]]) -> np.ndarray:
    """Label each image in ``image_ids`` with its connected component (labels 0..C-1).

    Edges whose images are not in ``image_ids`` are an error (a pair that names an unknown
    image is a corrupt database, not a node to add).
    """
    ids = np.asarray(image_ids, dtype=np.int64)
    index = {int(i): k for k, i in enumerate(ids)}
    pairs = np.array([(index[int(a)], index[int(b)]) for a, b in edges], np.int64).reshape(-1, 2)
    roots = node_labels(len(ids), pairs[:, 0], pairs[:, 1])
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


def split_warnings(before: Components, after: Components) -> list[str]:
    """What the report says of each component that filtering breaks apart."""
    return [
        f"filtering splits a connected component of {sum(pieces)} images into "
        f"{' + '.join(map(str, pieces))}; the mapper will build separate models"
        for _, pieces in splits(before, after)
    ]


def locality_order(nodes: Iterable[Hashable], edges: Iterable[tuple[Hashable, Hashable]]) -> list:
    """Nodes ordered so that graph neighbours sit close together (Cuthill-McKee).

    Each connected component is traversed breadth-first from a least-connected node, visiting
    neighbours by increasing degree (ties by key, so the order is deterministic). Along a
    capture path this recovers the path; contiguous blocks of the order share many images. The
    engine's schedule runs pairs in the reverse of this order; the torchrun split cuts it into
    blocks.
    """
    neighbours: dict = {node: set() for node in nodes}
    for a, b in edges:
        neighbours.setdefault(a, set()).add(b)
        neighbours.setdefault(b, set()).add(a)

    def rank(node):
        return (len(neighbours[node]), node)

    order: list = []
    seen: set = set()
    for start in sorted(neighbours, key=rank):
        if start in seen:
            continue
        seen.add(start)
        queue = deque([start])
        while queue:
            node = queue.popleft()
            order.append(node)
            fresh = sorted(neighbours[node] - seen, key=rank)
            seen.update(fresh)
            queue.extend(fresh)
    return order


def partition_pairs(
    image_ids: Sequence[int], pairs: Sequence[tuple[int, int]], parts: int
) -> np.ndarray:
    """Split pairs into ``parts`` contiguous blocks of (nearly) equal size along the graph.

    Pairs are sorted by the locality-order positions of their images and cut into blocks, so
    each block's pairs share images and a per-image cache pays off within each worker. Returns
    the part index (0 .. parts-1) of each pair, in the order given. Deterministic.
    """
    if parts < 1:
        raise ValueError(f"parts must be >= 1, got {parts}")
    if not pairs:
        return np.zeros(0, dtype=np.int64)
    position = {image: k for k, image in enumerate(locality_order(image_ids, pairs))}
    keys = np.array([sorted((position[a], position[b])) for a, b in pairs], dtype=np.int64)
    ranked = np.lexsort((keys[:, 1], keys[:, 0]))
    assignment = np.empty(len(pairs), dtype=np.int64)
    assignment[ranked] = np.arange(len(pairs)) * parts // len(pairs)
    return assignment


def images_on_several_parts(pairs: Sequence[tuple[int, int]], assignment: np.ndarray) -> float:
    """Share of the pairs' images that more than one part must encode (0 = no duplication)."""
    parts_of: dict[int, set[int]] = {}
    for (a, b), part in zip(pairs, assignment.tolist(), strict=True):
        parts_of.setdefault(a, set()).add(part)
        parts_of.setdefault(b, set()).add(part)
    if not parts_of:
        return 0.0
    return sum(len(p) > 1 for p in parts_of.values()) / len(parts_of)
