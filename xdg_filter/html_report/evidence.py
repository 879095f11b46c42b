"""What the geometric scorer saw of a pair, recomputed read-only for the report.

The scorer keeps no per-pair record (a million pairs would bloat the JSON report), so the
report rebuilds the cues that are cheap and speak for themselves from the graph the scorer
read (the pre-edit inliers): consistent inliers (on tracks with no two keypoints of one
image), local inliers (on tracks no longer than the 0.75 length quantile) and whether the pair
was judged at all (both images close a triangle without each other and have >= 3 effective
partners; otherwise p = 1). The neighbourhood cosine itself is what p(match) maps.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from xdg_filter.colmap.database import CandidatePair
from xdg_filter.html_report.sources import PreEditGeometries
from xdg_filter.scorers.cues import (
    consistent_inliers,
    effective_neighbours,
    local_inliers,
    triangle_evidence,
    view_graph,
)
from xdg_filter.scorers.geometric import GeometricScorer
from xdg_filter.scorers.tracks import build_tracks, read_match_graph

MAX_IMAGES = 4000  # the cues build dense (N, N) view graphs, as the scorer itself does
MAX_PAIRS = 200_000  # reading every inlier again costs about what the scorer's reading did


def geometric_evidence(
    geometries: PreEditGeometries, candidates: Sequence[CandidatePair]
) -> dict[int, str]:
    """pair_id -> one line of evidence, for every candidate ({} when too big to recompute)."""
    if not candidates or len(candidates) > MAX_PAIRS:
        return {}
    defaults = GeometricScorer()
    graph = read_match_graph(geometries, candidates)
    if graph.num_images > MAX_IMAGES:
        return {}
    tracks = build_tracks(graph)
    support = consistent_inliers(graph, tracks).astype(np.float32)
    local = local_inliers(graph, tracks, defaults.local_quantile, defaults.consistent_only)
    base = view_graph(graph.pair_images, support, graph.num_images)
    triangles = triangle_evidence(base, graph.pair_images)
    partners = effective_neighbours(base, graph.pair_images, support)
    lines = {}
    for k, pair_id in enumerate(graph.pair_ids.tolist()):
        total = int(graph.num_inliers[k])
        share = support[k] / total if total else 0.0
        if not triangles[k]:
            judged = "not judged (no triangle without each other): kept at p = 1"
        elif partners[k] < defaults.min_neighbours:
            judged = (
                f"not judged ({partners[k]:.1f} effective partners < "
                f"{defaults.min_neighbours:g}): kept at p = 1"
            )
        else:
            judged = f"judged on {partners[k]:.1f} effective partners"
        lines[pair_id] = (
            f"consistent inliers {int(support[k])}/{total} ({share:.0%}), "
            f"local {int(local[k])}; {judged}"
        )
    return lines
