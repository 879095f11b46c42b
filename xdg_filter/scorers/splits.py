"""Candidate splits of a camera graph, on its edge list only (no N x N array): the maximum
spanning tree and the side of one of its edges (Heinly et al. ECCV 2014 §4.2), and the spectral
order whose sweep cuts give balanced weak cuts."""

from __future__ import annotations

import numpy as np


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


def tree_side(num_nodes: int, tree_edges: np.ndarray, cut: int) -> np.ndarray:
    """Boolean mask of the nodes on the side of tree edge ``cut``'s first node."""
    neighbours: list[list[int]] = [[] for _ in range(num_nodes)]
    for k, (a, b) in enumerate(tree_edges.tolist()):
        if k != cut:
            neighbours[a].append(b)
            neighbours[b].append(a)
    side = np.zeros(num_nodes, dtype=bool)
    stack = [int(tree_edges[cut, 0])]
    side[stack[0]] = True
    while stack:
        for n in neighbours[stack.pop()]:
            if not side[n]:
                side[n] = True
                stack.append(n)
    return side
