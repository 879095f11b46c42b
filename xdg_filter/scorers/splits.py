"""Candidate splits of a camera graph, on its edge list only (no N x N array): the maximum
spanning tree and the side of one of its edges (Heinly et al. ECCV 2014 §4.2), the part of the
tree between two of its edges, the spectral order whose sweep cuts give balanced weak cuts,
and the stretches of the capture order between two of its breaks."""

from __future__ import annotations

import itertools
import re
import unicodedata

import numpy as np

# Standard deviations above chance that the photos next to each other in the order of their
# names must be strong pairs, for that order to count as the order of capture.
ORDER_Z = 3.0


def candidate_sides(
    num_nodes: int, edges: np.ndarray, weights: np.ndarray, max_splits: int, pair_cuts: int
) -> list[np.ndarray]:
    """Boolean masks of one side of each candidate split (empty without a spanning edge).

    The sides of the ``max_splits`` weakest edges of the maximum spanning tree (Heinly §4.2),
    the parts between two of its ``pair_cuts`` weakest edges (:func:`tree_middle`) and the
    ``max_splits`` sweep cuts of the spectral order, each split once (a side and its
    complement are one split; the first found is kept). A side may hold a single node; the
    caller skips what it cannot judge.
    """
    tree = maximum_spanning_tree(num_nodes, edges, weights)
    if len(tree) == 0:
        return []
    tree_edges = edges[tree]
    weakest = np.argsort(weights[tree], kind="stable").tolist()
    sides = [tree_side(num_nodes, tree_edges, cut) for cut in weakest[:max_splits]]
    for a, b in itertools.combinations(weakest[:pair_cuts], 2):
        middle = tree_middle(num_nodes, tree_edges, a, b)
        if middle is not None:
            sides.append(middle)
    order = spectral_order(num_nodes, edges, weights)
    for cut in np.linspace(2, num_nodes - 2, max(0, min(max_splits, num_nodes - 3))):
        side = np.zeros(num_nodes, dtype=bool)
        side[order[: int(round(cut))]] = True
        sides.append(side)
    unique: dict[bytes, np.ndarray] = {}
    for side in sides:
        unique.setdefault((side if side[0] else ~side).tobytes(), side)
    return list(unique.values())


def conductance(num_nodes: int, edges: np.ndarray, weights: np.ndarray, side: np.ndarray) -> float:
    """The weight of the edges across ``side`` (a boolean mask) over the lighter side's volume
    (the summed weights of the edges at its nodes): how weakly the two sides hang together,
    not favouring a side of one node as the plain cut would."""
    across = side[edges[:, 0]] != side[edges[:, 1]]
    degree = np.bincount(edges[:, 0], weights, num_nodes) + np.bincount(
        edges[:, 1], weights, num_nodes
    )
    volume = min(degree[side].sum(), degree[~side].sum())
    return float(weights[across].sum() / volume) if volume > 0 else float("inf")


def maximum_spanning_tree(num_nodes: int, edges: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Kruskal: indices of the edges of a maximum spanning forest (union-find, no N x N)."""
    parent = np.arange(num_nodes)

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    chosen = []
    for e in np.argsort(-weights, kind="stable"):
        a, b = find(int(edges[e, 0])), find(int(edges[e, 1]))
        if a != b:
            parent[a] = b
            chosen.append(int(e))
    return np.array(chosen, dtype=np.int64)


def spectral_order(num_nodes: int, edges: np.ndarray, weights: np.ndarray, iterations: int = 300):
    """Nodes sorted by the second eigenvector of the normalised weighted adjacency.

    Power iteration on ``(I + D^-1/2 W D^-1/2) / 2`` with the top eigenvector (``sqrt(d)``)
    projected out; only the edge list is touched (no N x N array). Sweeping a cut along this
    order gives the balanced weak cuts (spectral bisection, Shi & Malik 2000) that a single
    spanning-tree edge can miss when a group is held to the rest by several weak links.
    """
    degree = np.bincount(edges[:, 0], weights, num_nodes) + np.bincount(
        edges[:, 1], weights, num_nodes
    )
    scale = 1.0 / np.sqrt(np.maximum(degree, 1e-12))
    top = np.sqrt(degree) / max(np.linalg.norm(np.sqrt(degree)), 1e-12)
    w = weights * scale[edges[:, 0]] * scale[edges[:, 1]]
    vector = np.random.default_rng(0).standard_normal(num_nodes)
    for _ in range(iterations):
        vector -= top * (top @ vector)
        product = np.bincount(edges[:, 0], w * vector[edges[:, 1]], num_nodes)
        product += np.bincount(edges[:, 1], w * vector[edges[:, 0]], num_nodes)
        vector = 0.5 * (vector + product)
        vector /= max(np.linalg.norm(vector), 1e-12)
    return np.argsort(vector * scale, kind="stable")


def tree_components(num_nodes: int, tree_edges: np.ndarray, cuts) -> np.ndarray:
    """Component label of every node once the tree edges ``cuts`` (indices) are removed."""
    removed = set(int(c) for c in cuts)
    neighbours: list[list[int]] = [[] for _ in range(num_nodes)]
    for k, (a, b) in enumerate(tree_edges.tolist()):
        if k not in removed:
            neighbours[a].append(b)
            neighbours[b].append(a)
    label = np.full(num_nodes, -1, dtype=np.int64)
    count = 0
    for start in range(num_nodes):
        if label[start] >= 0:
            continue
        label[start] = count
        stack = [start]
        while stack:
            for n in neighbours[stack.pop()]:
                if label[n] < 0:
                    label[n] = count
                    stack.append(n)
        count += 1
    return label


def tree_side(num_nodes: int, tree_edges: np.ndarray, cut: int) -> np.ndarray:
    """Boolean mask of the nodes on the side of tree edge ``cut``'s first node."""
    label = tree_components(num_nodes, tree_edges, [cut])
    return label == label[int(tree_edges[cut, 0])]


def tree_middle(
    num_nodes: int, tree_edges: np.ndarray, cut_a: int, cut_b: int
) -> np.ndarray | None:
    """Boolean mask of the part of the tree between edges ``cut_a`` and ``cut_b``.

    Removing two tree edges leaves three parts; the two outer ones are single-edge sides
    already, the middle one (touching both removed edges) is not: it is a group that hangs on
    the rest by two weak links, as one half of a ring of views does. None when the two edges
    lie in different trees of a spanning forest (a graph in several pieces): nothing lies
    between them.
    """
    label = tree_components(num_nodes, tree_edges, [cut_a, cut_b])
    ends_a = {int(label[n]) for n in tree_edges[cut_a].tolist()}
    ends_b = {int(label[n]) for n in tree_edges[cut_b].tolist()}
    middle = ends_a & ends_b
    if not middle:
        return None
    return label == middle.pop()


def capture_order(names) -> np.ndarray:
    """Indices of ``names`` in the order the photos were most likely taken: natural order of
    their names (``IMG_9`` before ``IMG_10``), the order cameras and phones number them.

    A run of decimal digits (any script's: ``\\d``) compares by its value, without ``int()``:
    by its length without leading zeros, then digit by digit, so a run of any length sorts (past
    4,300 digits ``int()`` refuses). Other characters, ``²`` or ``①`` too, compare as text."""

    def key(name: str):
        runs = re.split(r"(\d+)", name)  # text, digits, text, ...: like compares with like
        return [digit_run_key(t) if k % 2 else t for k, t in enumerate(runs)]

    return np.array(sorted(range(len(names)), key=lambda k: (key(names[k]), names[k])), np.int64)


def digit_run_key(digits: str) -> tuple[int, str]:
    """A run of decimal digits (of any script) as (number of digits, ASCII digits), leading
    zeros dropped: compares as the run's value does."""
    value = "".join(str(unicodedata.decimal(c)) for c in digits).lstrip("0")
    return len(value), value


def capture_order_support(names, edges: np.ndarray, strength, top: int = 2):
    """How far the natural order of ``names`` (one per node) looks like an order of capture,
    from the pairs alone: (photos next to each other in it whose pair is among the ``top``
    strongest pairs of one of the two, photos next to each other in it, the share of *all*
    pairs of two photos that are, which is what an order of no meaning gets by chance).
    ``edges``: the candidate pairs as node pairs, ``strength``: their inliers (ties at the
    ``top``-th count count).

    Photos taken one after the other see the same place, so each one's strongest pairs are
    mostly with the photos taken just before and after it (``top`` 2: those two); in an order
    with nothing to do with the capture (photos named by a hash, a download id, a shuffle)
    two neighbours are such a pair by chance only."""
    _, held, chance = name_neighbours(names, edges, strength, top)
    return sum(held), len(held), chance


def name_neighbours(names, edges, strength, top: int = 2) -> tuple[list[int], list[bool], float]:
    """(the natural order of ``names`` as nodes; for the photos at places k and k + 1 of it,
    whether their pair is among the ``top`` strongest pairs of one of the two; the share of
    all pairs of two photos that are): what :func:`capture_order_support` counts and
    :func:`unplaced_along` reads, from one pass over the pairs."""
    n = len(names)
    order = capture_order(names).tolist()
    if n < 2:
        return order, [], 1.0
    strongest = strongest_partners(n, edges, strength, top)
    related = {(min(a, b), max(a, b)) for a in range(n) for b in strongest[a]}
    held = [b in strongest[a] or a in strongest[b] for a, b in itertools.pairwise(order)]
    return order, held, len(related) / (n * (n - 1) / 2)


def strongest_partners(n: int, edges, strength, top: int = 2) -> list[set[int]]:
    """Per node of ``n``, the partners of its ``top`` strongest pairs (``edges`` and their
    ``strength``; ties at the ``top``-th count count)."""
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    partners: list[list[tuple[float, int]]] = [[] for _ in range(n)]
    for (a, b), s in zip(edges.tolist(), np.asarray(strength, np.float64).tolist(), strict=True):
        if a != b:
            partners[a].append((s, b))
            partners[b].append((s, a))
    strongest: list[set[int]] = []
    for found in partners:
        counts = sorted((s for s, _ in found), reverse=True)
        least = counts[min(top, len(counts)) - 1] if counts else np.inf
        strongest.append({other for s, other in found if s >= least})
    return strongest


def unplaced_neighbours(names, edges, strength, top: int = 2) -> set[tuple[int, int]]:
    """The photos next to each other in the natural order of ``names`` (and the last and the
    first, the order as a ring) of which one is not *placed* there by its other neighbour:
    its pair with the photo on its other side is no strong pair of either (the ``top``
    strongest, :func:`capture_order_support`). As node pairs (the lower first). A photo at
    an end of the order has no other neighbour and is placed.

    Where names are partly in order, a photo named out of its place sits between two
    photos it has nothing to do with, and its pairs with both are chance pairs: a
    doppelganger pair between two such neighbours is no break of the capture. Where they
    are in order, both photos of every break measured are placed (session 29: the 22 breaks
    of step 9 on 19 folded scenes)."""
    order, held, _ = name_neighbours(names, edges, strength, top)
    return unplaced_along(order, held)


def unplaced_along(order: list[int], held: list[bool]) -> set[tuple[int, int]]:
    """:func:`unplaced_neighbours` from :func:`name_neighbours`' order and its strong
    neighbours."""
    n = len(order)
    if n < 3:
        return set()
    found = set()
    for k in range(n - 1):  # the pair order[k], order[k + 1]
        if not ((k == 0 or held[k - 1]) and (k == n - 2 or held[k + 1])):
            found.add((min(order[k], order[k + 1]), max(order[k], order[k + 1])))
    if not (held[n - 2] and held[0]):  # the ring's last and first
        found.add((min(order[0], order[-1]), max(order[0], order[-1])))
    return found


def capture_order_holds(held: int, tested: int, chance: float, z: float = ORDER_Z) -> bool:
    """Whether :func:`capture_order_support`'s counts say the names are in an order of
    capture: most photos next to each other in it are a strong pair (``held`` over half of
    ``tested``), and more of them than an order of no meaning gives, by ``z`` standard
    deviations of that chance count (a binomial of ``tested`` draws at ``chance``). Where
    every pair is a strong pair (``chance`` 1: a handful of photos), no order can tell."""
    if tested < 1:
        return False
    expected = tested * chance
    spread = float(np.sqrt(tested * chance * (1.0 - chance)))
    return 2 * held > tested and held > expected and held >= expected + z * spread


def sequence_breaks(
    order: np.ndarray, edges: np.ndarray, used: np.ndarray, strength: np.ndarray, limit: int
) -> list[int]:
    """Positions k of the capture ``order`` (cyclic) where the pair of photos ``order[k]`` and
    ``order[k + 1]``, taken one after the other, is a candidate pair the model does not use
    (``used`` below one half): the model puts them apart although they match, as a fold puts
    the photos at its seam. At most ``limit``, the strongest pairs (``strength``) first.
    ``edges`` index the nodes that ``order`` lists."""
    n = len(order)
    if n < 4 or limit <= 0:
        return []
    lookup = {(int(min(a, b)), int(max(a, b))): k for k, (a, b) in enumerate(edges.tolist())}
    found = []
    for k in range(n):
        a, b = int(order[k]), int(order[(k + 1) % n])
        edge = lookup.get((min(a, b), max(a, b)))
        if edge is not None and used[edge] < 0.5:
            found.append((-float(strength[edge]), k))
    return sorted(k for _, k in sorted(found)[:limit])


def closes_loop(order: np.ndarray, edges: np.ndarray, used: np.ndarray) -> bool:
    """Whether the last photo of the capture ``order`` and the first are a candidate pair that
    the model uses (half its inliers or more): a ring of views that closes where it began, so
    the end of the order is no seam."""
    if len(order) < 3:
        return False
    a, b = int(order[-1]), int(order[0])
    hit = ((edges[:, 0] == a) & (edges[:, 1] == b)) | ((edges[:, 0] == b) & (edges[:, 1] == a))
    return bool(np.any(used[hit] >= 0.5))


def sequence_sides(order: np.ndarray, breaks: list[int], closed: bool = False) -> list[np.ndarray]:
    """Boolean masks of the stretches of the cyclic capture ``order`` between two ``breaks``,
    and, when the capture does not close a loop (``closed``, :func:`closes_loop`), between a
    break and the end of the order: the photos from one seam of a fold to the next are one of
    its layers. In a ring that closes, the end of the order lies inside a layer (the near-
    symmetric box, seed 9: the stretch to the end took the last photo into the wrong layer)."""
    n = len(order)
    cuts = sorted(set(breaks) | (set() if closed else {n - 1}))
    sides = []
    for p, q in itertools.combinations(cuts, 2):
        side = np.zeros(n, dtype=bool)
        side[order[p + 1 : q + 1]] = True
        if 0 < side.sum() < n:
            sides.append(side)
    return sides
