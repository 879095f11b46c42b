"""Pictures, drawn with opencv alone: the match graph, and a pairwise evaluation.

Both functions return the BGR image (H, W, 3) uint8 and write it as PNG when given a path.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import ArrayLike

from xdg_filter.evaluate.errors import EvaluationError
from xdg_filter.evaluate.pairs import precision_recall_curve
from xdg_filter.graph import connected_components
from xdg_filter.image_files import write_image

WHITE, BLACK, GREY = (255, 255, 255), (0, 0, 0), (150, 150, 150)
RED, GREEN, BLUE = (40, 40, 220), (60, 160, 60), (200, 110, 30)  # BGR
FONT = cv2.FONT_HERSHEY_SIMPLEX
_EXACT_REPULSION = 400  # nodes up to which the layout computes every pairwise repulsion
_STRESS_NODES = 1000  # up to here a component is laid out by stress (O(N^2); 2-6 s at 1000)


def _write(image: np.ndarray, path: str | Path | None) -> np.ndarray:
    if path is None:
        return image
    try:
        written = write_image(path, image)
    except OSError as err:
        raise EvaluationError(f"could not write the picture to {path} ({err.strerror})") from None
    if not written:
        raise EvaluationError(
            f"could not write the picture to {path}: give it an image extension (.png, .jpg)"
        )
    return image


def _text(image, text, origin, scale=0.5, color=BLACK, thickness=1) -> None:
    position = (int(origin[0]), int(origin[1]))
    cv2.putText(image, text, position, FONT, scale, color, thickness, cv2.LINE_AA)


def _palette(count: int) -> list[tuple[int, int, int]]:
    """``count`` well-separated colours (golden-angle hues), BGR, never red: red is "removed"."""
    # OpenCV hue runs 0..180 with red at both ends; stay within 20..160.
    hues = (20 + np.arange(count) * 0.618033988749895 % 1.0 * 140).astype(np.uint8)
    hsv = np.stack([hues, np.full(count, 200, np.uint8), np.full(count, 210, np.uint8)], axis=1)
    bgr = cv2.cvtColor(hsv[None], cv2.COLOR_HSV2BGR)[0]
    return [tuple(int(c) for c in colour) for colour in bgr]


# --- the match graph -----------------------------------------------------------------------


def hop_distances(num_nodes: int, edges: np.ndarray) -> np.ndarray:
    """(N, N) shortest-path lengths in hops (inf where unreachable).

    Breadth-first from every node at once: each hop expands the (source, node) pairs reached
    last through the node's neighbours, so every pair is expanded once (O(N^2 * degree) in
    all; a dense frontier product costs an (N, N) matrix product per hop: over a minute for a
    1,000-image walk of 100 hops).
    """
    ends = np.concatenate([edges[:, 0], edges[:, 1]])
    others = np.concatenate([edges[:, 1], edges[:, 0]])
    order = np.argsort(ends, kind="stable")
    ends, others = ends[order], others[order]
    start = np.searchsorted(ends, np.arange(num_nodes + 1))
    distance = np.full((num_nodes, num_nodes), np.inf)
    np.fill_diagonal(distance, 0)
    source = node = np.arange(num_nodes)
    hop = 0
    while source.size:
        hop += 1
        degree = start[node + 1] - start[node]
        first = np.repeat(start[node], degree)
        offset = np.arange(degree.sum()) - np.repeat(np.cumsum(degree) - degree, degree)
        source, node = np.repeat(source, degree), others[first + offset]
        new = np.isinf(distance[source, node])
        key = np.unique(source[new] * num_nodes + node[new])
        source, node = np.divmod(key, num_nodes)
        distance[source, node] = hop
    return distance


def stress_layout(distance: np.ndarray, iterations: int | None = None) -> np.ndarray:
    """Positions whose distances match ``distance`` (stress majorization, weights 1/d^2).

    Classical MDS gives the start; the majorization update of Gansner, Koren and North (2004,
    "Graph drawing by stress majorization"), all nodes at once, refines it. A chain of photos
    taken along a street comes out as a line, a ring as a ring: what hop distances say.
    """
    n = len(distance)
    d = distance.copy()
    d[~np.isfinite(d)] = np.nanmax(np.where(np.isfinite(d), d, np.nan)) + 1
    squared = d**2
    centred = -0.5 * (
        squared - squared.mean(axis=0) - squared.mean(axis=1)[:, None] + squared.mean()
    )
    # Its two leading eigenvectors by subspace iteration: a full eigh costs seconds at N = 1000.
    rng = np.random.default_rng(0)
    basis = np.linalg.qr(rng.normal(size=(n, 2)))[0]
    for _ in range(40):
        basis = np.linalg.qr(centred @ basis)[0]
    values = np.maximum(np.einsum("ik,ij,jk->k", basis, centred, basis), 1e-9)
    position = basis * np.sqrt(values)
    position += rng.normal(0, 1e-3, position.shape)  # split equal rows
    weight = np.zeros_like(d)
    off = ~np.eye(n, dtype=bool)
    weight[off] = 1.0 / squared[off]
    total = weight.sum(axis=1, keepdims=True)
    # float32 from here: the (N, N) passes are memory-bound, and a picture needs no more.
    weight, target = weight.astype(np.float32), (weight * d).astype(np.float32)
    position = position.astype(np.float32)
    if iterations is None:  # the picture settles sooner than the stress: fewer when big
        iterations = 100 if n <= 300 else 40
    for _ in range(iterations):
        norms = (position**2).sum(axis=1)
        length = np.sqrt(
            np.maximum(norms[:, None] + norms[None, :] - 2 * position @ position.T, 1e-18)
        )
        pull = target / length
        np.fill_diagonal(pull, 0)
        # sum_j w_ij x_j + sum_j pull_ij (x_i - x_j), without (N, N, 2) temporaries
        moved = weight @ position + pull.sum(axis=1, keepdims=True) * position - pull @ position
        position = moved / total
    return position.astype(np.float64)


_recent_layouts: dict[bytes, np.ndarray] = {}  # a before and an after picture share one


def graph_layout(num_nodes: int, edges: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """:func:`compute_graph_layout`, remembered for the last few graphs (seconds at N = 1000)."""
    digest = hashlib.blake2b(digest_size=16)
    for part in (np.int64(num_nodes), np.ascontiguousarray(edges, np.int64), weights):
        digest.update(np.ascontiguousarray(part).tobytes())
    key = digest.digest()
    if key not in _recent_layouts:
        if len(_recent_layouts) >= 4:
            _recent_layouts.pop(next(iter(_recent_layouts)))
        _recent_layouts[key] = compute_graph_layout(num_nodes, edges, weights)
    return _recent_layouts[key].copy()


def compute_graph_layout(num_nodes: int, edges: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Deterministic layout of one connected graph; returns (N, 2) in [0, 1], aspect kept.

    Up to _STRESS_NODES nodes: stress majorization on hop distances (:func:`stress_layout`),
    its longer axis horizontal. Larger graphs: a spectral start, then Fruchterman-Reingold
    steps; ``weights`` (E,) are their attraction factors.
    """
    if num_nodes <= 1:
        return np.full((num_nodes, 2), 0.5)
    if len(edges) and num_nodes <= _STRESS_NODES:
        position = stress_layout(hop_distances(num_nodes, edges))
        position -= position.mean(axis=0)
        _, _, axes = np.linalg.svd(position, full_matrices=False)
        position = position @ axes.T
        low, high = position.min(axis=0), position.max(axis=0)
        span = max(float((high - low).max()), 1e-9)
        return (position - low) / span + (1 - (high - low) / span) / 2
    position = np.random.default_rng(0).uniform(-0.5, 0.5, size=(num_nodes, 2))
    if len(edges) and 3 <= num_nodes <= 1500:  # a dense eigendecomposition: about 1 s at 1500
        adjacency = np.zeros((num_nodes, num_nodes))
        np.add.at(adjacency, (edges[:, 0], edges[:, 1]), weights)
        adjacency += adjacency.T
        laplacian = np.diag(adjacency.sum(axis=1)) - adjacency
        _, vectors = np.linalg.eigh(laplacian)
        spectral = vectors[:, 1:3]
        spectral = spectral / np.maximum(np.abs(spectral).max(axis=0), 1e-12) / 2
        position = 0.9 * spectral + 0.1 * position  # a little noise separates equal rows
    k = 1.0 / np.sqrt(num_nodes)  # ideal edge length on a unit square
    # Repulsion is O(N * M) per step against M nodes; above _EXACT_REPULSION nodes M is a fixed
    # random sample, scaled up (the usual sampled approximation), so 3000 images take seconds.
    rng = np.random.default_rng(1)
    sampled = num_nodes > _EXACT_REPULSION
    steps = 200
    temperature = np.linspace(0.05, 0.002, steps)
    for step in range(steps):
        if sampled:
            others = position[rng.choice(num_nodes, _EXACT_REPULSION, replace=False)]
        else:
            others = position
        dx = position[:, 0, None] - others[None, :, 0]  # x and y apart: (N, M) arrays are
        dy = position[:, 1, None] - others[None, :, 1]  # several times faster than (N, M, 2)
        push = k * k * (num_nodes / len(others)) / np.maximum(dx * dx + dy * dy, 1e-8)
        force = np.stack([(dx * push).sum(axis=1), (dy * push).sum(axis=1)], axis=1)
        if len(edges):
            d = position[edges[:, 0]] - position[edges[:, 1]]
            length = np.linalg.norm(d, axis=1, keepdims=True)
            pull = d * length / k * weights[:, None]
            np.add.at(force, edges[:, 0], -pull)
            np.add.at(force, edges[:, 1], pull)
        force -= 0.5 * position  # the centre pull
        norm = np.maximum(np.linalg.norm(force, axis=1, keepdims=True), 1e-9)
        position += force / norm * np.minimum(norm, temperature[step])
    low, high = position.min(axis=0), position.max(axis=0)
    return (position - low) / np.maximum(high - low, 1e-9)


def _shelf_pack(sizes: list[int], aspect: float) -> np.ndarray:
    """Square cells (x, y, side) for components of ``sizes`` (largest first), area ~ size.

    Greedy shelves, left to right; of the shelf widths tried, the one whose packing fills a
    box of width/height ``aspect`` best once scaled.
    """
    sides = np.sqrt(np.asarray(sizes, dtype=np.float64))
    widths = np.unique(np.cumsum(sides))
    widths = widths[np.linspace(0, len(widths) - 1, min(len(widths), 200)).astype(int)]
    best, best_scale = None, -1.0
    for row_width in widths:
        cells, x, y, shelf = [], 0.0, 0.0, sides[0]
        for side in sides:
            if x + side > row_width + 1e-9:
                x, y, shelf = 0.0, y + shelf, side
            cells.append((x, y, side))
            x += side
        cells = np.array(cells)
        extent = (cells[:, :2] + cells[:, 2:3]).max(axis=0)
        scale = min(aspect / extent[0], 1.0 / extent[1])
        if scale > best_scale:
            best, best_scale = cells, scale
    return best


def _as_index_pairs(pairs: ArrayLike, index: dict[int, int], what: str) -> np.ndarray:
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    try:
        return np.array([[index[a], index[b]] for a, b in pairs.tolist()], np.int64).reshape(-1, 2)
    except KeyError as err:
        raise EvaluationError(f"a {what} pair names image id {err}, not in image_ids") from None


def _component_layout(ids, index, components, kept: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Each component after filtering laid out from its kept pairs alone, in a cell of area
    ~ its size; removed pairs between components then show as red bridges between cells."""
    sizes = components.sizes
    if len(sizes) == 1:  # one component: the whole box, not a square in it
        unit = graph_layout(len(ids), kept, np.ones(len(kept)))
        return 0.06 * box + unit * 0.88 * box
    cells = _shelf_pack(sizes, box[0] / box[1])
    scale = (box / np.maximum((cells[:, :2] + cells[:, 2:3]).max(axis=0), 1e-9)).min()
    component = np.empty(len(ids), np.int64)
    local = np.empty(len(ids), np.int64)  # a node's index inside its component
    for c, members in enumerate(components.members):
        nodes = [index[i] for i in members]
        component[nodes], local[nodes] = c, np.arange(len(nodes))
    # Kept pairs grouped by their component (both ends lie in one, by definition).
    edge_component = component[kept[:, 0]]
    by_component = np.argsort(edge_component, kind="stable")
    bounds = np.searchsorted(edge_component[by_component], np.arange(len(sizes) + 1))
    xy = np.zeros((len(ids), 2))
    for c, (members, (x, y, side)) in enumerate(zip(components.members, cells, strict=True)):
        nodes = np.array([index[i] for i in members])
        inside = by_component[bounds[c] : bounds[c + 1]]
        unit = graph_layout(len(nodes), local[kept[inside]], np.ones(len(inside)))
        pad = 0.15 * side if len(nodes) > 1 else 0.5 * side
        xy[nodes] = (np.array([x, y]) + pad + unit * (side - 2 * pad)) * scale
    used = (cells[:, :2] + cells[:, 2:3]).max(axis=0) * scale
    return xy + (box - used) / 2


def _arc(a: np.ndarray, b: np.ndarray, bulge: float = 0.25, points: int = 24) -> np.ndarray:
    """A quadratic curve from ``a`` to ``b`` bowing upwards by ``bulge`` times its length."""
    a, b = a.astype(np.float64), b.astype(np.float64)
    normal = np.array([b[1] - a[1], a[0] - b[0]])
    if normal[1] > 0:
        normal = -normal
    control = (a + b) / 2 + bulge * normal
    t = np.linspace(0, 1, points)[:, None]
    curve = (1 - t) ** 2 * a + 2 * (1 - t) * t * control + t**2 * b
    return np.rint(curve).astype(np.int32)


def _placed_layout(ids, positions: Mapping[int, ArrayLike], box: np.ndarray) -> np.ndarray:
    """Nodes at ``positions`` (aspect kept, centred); the others in a row along the bottom."""
    placed = [k for k, i in enumerate(ids) if i in positions]
    others = [k for k, i in enumerate(ids) if i not in positions]
    row = 50.0 if others else 0.0
    xy = np.zeros((len(ids), 2))
    if placed:
        given = np.array([np.asarray(positions[ids[k]], np.float64)[:2] for k in placed])
        low, span = given.min(axis=0), np.maximum(np.ptp(given, axis=0), 1e-9)
        area = box - [40, 40 + row]
        scale = (area / span).min()
        xy[placed] = (given - low) * scale + 20 + (area - span * scale) / 2
    if others:
        xy[others, 0] = np.linspace(20, box[0] - 20, len(others) + 2)[1:-1]
        xy[others, 1] = box[1] - row / 2
    return xy


def draw_match_graph(
    image_ids: ArrayLike,
    kept_pairs: ArrayLike,
    removed_pairs: ArrayLike,
    path: str | Path | None = None,
    *,
    names: Mapping[int, str] | None = None,
    size: tuple[int, int] = (1280, 960),
    positions: Mapping[int, ArrayLike] | None = None,
) -> np.ndarray:
    """Draw the match graph: images as nodes, kept pairs grey, removed pairs red.

    Nodes are laid out from what is trusted, never from the removed pairs: by default from the
    kept pairs, one connected component after filtering at a time, largest first; with
    ``positions`` (image id -> (x, y), e.g. camera centres of a mapped model seen from above)
    at those places, the images without one in a row below. A capture path then looks like a
    path and a removed pair like a chord across it. (Laid out from every pair, the street's 98
    removed pairs pulled its 19 photos into one knot.) Nodes are coloured by their component
    after filtering; isolated images are white. ``names`` (image id -> name) labels the nodes
    when there are at most 60.
    """
    ids = [int(i) for i in np.asarray(image_ids, dtype=np.int64).ravel()]
    if not ids:
        raise EvaluationError("no images to draw")
    index = {image_id: k for k, image_id in enumerate(ids)}
    kept = _as_index_pairs(kept_pairs, index, "kept")
    removed = _as_index_pairs(removed_pairs, index, "removed")
    width, height = size
    legend_height, margin = 70, 30
    components = connected_components(ids, [(ids[a], ids[b]) for a, b in kept.tolist()])
    sizes = components.sizes
    multi = sum(1 for s in sizes if s > 1)
    colours = _palette(multi)
    node_colour = [WHITE] * len(ids)

    for c, members in enumerate(components.members[:multi]):
        for i in members:
            node_colour[index[i]] = colours[c]
    box = np.array([width - 2 * margin, height - legend_height - 2 * margin], np.float64)
    if positions is None:
        xy = _component_layout(ids, index, components, kept, box)
    else:
        xy = _placed_layout(ids, positions, box)
    xy = np.rint(xy + [margin, legend_height + margin]).astype(np.int32)

    image = np.full((height, width, 3), 255, np.uint8)
    for a, b in kept.tolist():
        cv2.line(image, tuple(xy[a]), tuple(xy[b]), GREY, 1, cv2.LINE_AA)
    if len(removed):
        # Arcs, not straight lines: a removed pair between far-apart places of the layout
        # becomes a tall arc, and arcs do not hide the kept pairs along a path.
        curves = [_arc(xy[a], xy[b]) for a, b in removed.tolist()]
        cv2.polylines(image, curves, False, RED, 2 if len(removed) <= 200 else 1, cv2.LINE_AA)
    radius = 7 if len(ids) <= 200 else 4
    for k, (x, y) in enumerate(xy.tolist()):
        cv2.circle(image, (x, y), radius, node_colour[k], -1, cv2.LINE_AA)
        cv2.circle(image, (x, y), radius, BLACK, 1, cv2.LINE_AA)
    for k, (x, y) in enumerate(xy.tolist()):
        if names is not None and len(ids) <= 60:
            name = names.get(ids[k], str(ids[k]))
            (text_width, _), _ = cv2.getTextSize(name, FONT, 0.35, 1)
            left = (
                x + radius + 2
                if x + radius + 2 + text_width < width
                else x - radius - 2 - text_width
            )
            _text(image, name, (left, y - radius), 0.35)

    largest = ", ".join(str(s) for s in sizes[:6]) + (", ..." if len(sizes) > 6 else "")
    counts = f"{len(ids)} images   {len(kept)} kept pairs   "
    _text(image, counts, (margin, 25), 0.6, GREY, 2)
    (counts_width, _), _ = cv2.getTextSize(counts, FONT, 0.6, 2)
    _text(image, f"{len(removed)} removed pairs", (margin + counts_width, 25), 0.6, RED, 2)
    _text(
        image,
        f"components after filtering: {len(sizes)} (sizes {largest}); "
        f"{len(sizes) - multi} isolated (white)",
        (margin, 52),
        0.55,
    )
    return _write(image, path)


# --- the pairwise evaluation ---------------------------------------------------------------


class _Axes:
    """A plot frame inside ``image``: data -> pixel mapping, ticks and labels."""

    def __init__(self, image, left, top, right, bottom, x_range, y_range):
        self.image, self.box = image, (left, top, right, bottom)
        self.x_range, self.y_range = x_range, y_range

    def px(self, x, y) -> np.ndarray:
        left, top, right, bottom = self.box
        (x0, x1), (y0, y1) = self.x_range, self.y_range
        u = left + (np.asarray(x, float) - x0) / (x1 - x0) * (right - left)
        v = bottom - (np.asarray(y, float) - y0) / (y1 - y0) * (bottom - top)
        return np.stack([u, v], axis=-1).round().astype(np.int32)

    def frame(self, x_ticks, y_ticks, x_label, y_label, title, y_format="{:.1f}") -> None:
        left, top, right, bottom = self.box
        cv2.rectangle(self.image, (left, top), (right, bottom), BLACK, 1)
        for x in x_ticks:
            u, _ = self.px(x, self.y_range[0])
            cv2.line(self.image, (u, bottom), (u, bottom + 5), BLACK, 1)
            _text(self.image, f"{x:.1f}", (u - 11, bottom + 20), 0.4)
        for y in y_ticks:
            _, v = self.px(self.x_range[0], y)
            cv2.line(self.image, (left - 5, v), (left, v), BLACK, 1)
            cv2.line(self.image, (left, v), (right, v), (235, 235, 235), 1)
            _text(self.image, y_format.format(y), (left - 45, v + 4), 0.4)
        _text(self.image, x_label, ((left + right) // 2 - 4 * len(x_label), bottom + 42), 0.5)
        _text(self.image, y_label, (left - 45, top - 10), 0.5)
        _text(self.image, title, (left + 60, top - 10), 0.55, BLACK, 1)


def _nice_ticks(largest: int) -> np.ndarray:
    """0 up to at least ``largest`` in 1, 2 or 5 times a power of ten, about five ticks."""
    raw = max(largest / 5, 1)
    power = 10 ** np.floor(np.log10(raw))
    step = next(m * power for m in (1, 2, 5, 10) if m * power >= raw)
    return np.arange(0, largest + step, step)


def draw_pair_evaluation(
    labels: ArrayLike,
    p_match: ArrayLike,
    path: str | Path | None = None,
    *,
    tau: float | None = None,
    bins: int = 20,
    size: tuple[int, int] = (1400, 600),
) -> np.ndarray:
    """Precision-recall curve (left) and the p_match histogram by label (right), side by side.

    With ``tau`` the operating point "remove iff p < tau" is marked on both panels.
    """
    precision, recall, _ = precision_recall_curve(labels, p_match)  # validates the input
    labels = np.asarray(labels).astype(bool)
    p_match = np.asarray(p_match, dtype=np.float64)
    width, height = size
    image = np.full((height, width, 3), 255, np.uint8)
    half = width // 2
    top, bottom = 60, height - 60

    ap = float(np.sum(np.diff(recall, prepend=0.0) * precision))
    pr = _Axes(image, 70, top, half - 30, bottom, (0.0, 1.0), (0.0, 1.02))
    title = f"precision-recall   AP {ap:.3f}   ({labels.sum()} same / {(~labels).sum()} dopp.)"
    pr.frame(np.linspace(0, 1, 6), np.linspace(0, 1, 6), "recall", "precision", title)
    # A step curve: precision holds its value between recall steps (as AP integrates it).
    steps_r = np.repeat(np.r_[0.0, recall], 2)[1:-1]
    steps_p = np.repeat(precision, 2)
    cv2.polylines(image, [pr.px(steps_r, steps_p)], False, BLUE, 2, cv2.LINE_AA)

    edges = np.linspace(0.0, 1.0, bins + 1)
    same, _ = np.histogram(np.clip(p_match[labels], 0, 1), edges)
    dopp, _ = np.histogram(np.clip(p_match[~labels], 0, 1), edges)
    top_count = max(int(same.max()), int(dopp.max()), 1)
    y_ticks = _nice_ticks(top_count)
    hist = _Axes(image, half + 70, top, width - 30, bottom, (0.0, 1.0), (0.0, y_ticks[-1] * 1.05))
    hist.frame(np.linspace(0, 1, 6), y_ticks, "p_match", "pairs", "p_match by label", "{:.0f}")
    # Side by side in each bin (doppelgangers left, same surface right): no bar hides another.
    middle = (edges[:-1] + edges[1:]) / 2
    for counts, lows, colour in ((dopp, edges[:-1], RED), (same, middle, GREEN)):
        fill = tuple(int(255 - 0.45 * (255 - c)) for c in colour)
        for b, count in enumerate(counts.tolist()):
            if count:
                (x0, y0), (x1, y1) = hist.px([lows[b], lows[b] + 0.5 / bins], [count, 0])
                cv2.rectangle(image, (x0 + 1, y0), (x1, y1), fill, -1)
                cv2.rectangle(image, (x0 + 1, y0), (x1, y1), colour, 1)
    legend = hist.box[0] + 15
    _text(image, "label 1: same surface", (legend, top + 22), 0.5, GREEN, 2)
    _text(image, "label 0: doppelganger", (legend, top + 44), 0.5, RED, 2)

    if tau is not None:
        kept = p_match >= tau
        if kept.any():
            point = pr.px((kept & labels).sum() / labels.sum(), (kept & labels).sum() / kept.sum())
            cv2.circle(image, tuple(point.tolist()), 6, RED, -1, cv2.LINE_AA)
            _text(image, f"tau {tau:g}", (point[0] + 9, point[1] + 16), 0.5, RED)
        (u, v_top), (_, v_bottom) = hist.px([tau, tau], [hist.y_range[1], 0])
        for v in range(v_top, v_bottom, 12):  # dashed: cv2 has no dash style
            cv2.line(image, (u, v), (u, min(v + 6, v_bottom)), BLACK, 1)
        _text(image, f"tau {tau:g}: p < tau removed", (u + 5, v_top + 66), 0.45)
    return _write(image, path)
