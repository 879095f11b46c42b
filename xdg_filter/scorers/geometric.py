"""The weight-free scorer: p(match) from the COLMAP match graph alone (no images, no weights).

What it reads: the verified inliers of the candidate pairs (``two_view_geometries``), nothing
else. What it computes, per candidate pair (i, j):

1. **Tracks and consistent support.** Tracks are built from the verified inliers, as Yan et
   al. (CVPR 2017) build theirs (:mod:`xdg_filter.scorers.tracks`). A track holding two
   keypoints of one image is *conflicting*: composing matches around some cycle lands on
   another keypoint of the start image, which repeated structure does and a true surface
   does not. A pair's *support* is its inliers on non-conflicting tracks; doppelganger pairs,
   made of repeated structure, lose most of theirs (street: true pairs 73-86 %, far pairs
   40-70 % consistent).
2. **Local support.** Repeated structure also lengthens its tracks: one facade track runs
   through the images of both copies, while the context around each copy is seen only by the
   photos near it. Only inliers on tracks no longer than ``local_quantile`` (0.75) of all
   tracks count as a pair's *local* support (:func:`~xdg_filter.scorers.cues.local_inliers`;
   demo scene: facade tracks median length 17, context tracks 5).
3. **Neighbourhood agreement, a few hops deep.** Two images that see the same surface also
   agree on which *other* images they reach through local support; a doppelganger pair joins
   two images whose neighbourhoods lie on two different copies. This is the image-level form
   of the missing-correspondence argument (Zach et al. CVPR 2008, Cui & Tan ICCV 2015) and of
   judging repeated structure by its local context (Wilson & Snavely ICCV 2013). Measured as
   the cosine, over third images only, of the rows of ``S + S^2 + S^3`` (``hops`` = 3, ``S``
   the normalised local view graph, :func:`~xdg_filter.scorers.cues.diffuse`): two photos of
   one copy taken far apart share no local inliers but are linked through the photos between
   them; a pair cannot vouch for itself. Then **reweighting**: doppelganger edges pollute the
   rows they are compared with (in the demo every photo of copy A matches every photo of copy
   B), so each round weighs every edge by how far its last score is from a removal
   (``min(1, p / 0.8)``) and recomputes, ``rounds`` (5) times; the scores settle by round 3
   and stay put to round 20 (measured on four demo seeds). Without reweighting the demo
   keeps every doppelganger pair.
4. **Silence without evidence.** A cosine needs neighbourhoods: a pair is judged only when
   both images close a triangle of the view graph without each other (a chain of sequential
   matches closes none) and both have at least ``min_neighbours`` (3) *effective* other
   partners (participation ratio of the row). Otherwise p = 1: the scorer keeps what it
   cannot judge. (Measured: on the sparse temple ring, 2-4 partners per image, judging gave
   0.03 to a true pair and 1.0 to a symmetric one and broke the model, 13 -> 4 images.)
5. **Yan 2017 unique tracks** (``use_unique_tracks=True``, off by default): an iconic set
   chosen greedily with the paper's objective, and the fraction of a pair's tracks that are
   unique, mapped like the cosine and multiplied in. Off by default: on the street the
   fraction did not separate consecutive from far pairs (0.0-0.6 either way), and its greedy
   cover costs 7x the rest of the scorer at 50 M matches.

The cosine becomes p(match) by a fixed monotone map with ``p(agreement) = 0.8``: the pipeline's
tau = 0.8 removes exactly the pairs whose rows agree less than ``agreement`` (default 0.5,
rows at more than 60 degrees: "more unlike than alike"), and p is piecewise linear on either
side (p(0) = 0, p(1) = 1). The constant was chosen from that reading, not fitted to a scene.

How sensitive the defaults are (measured; the README has the table): ``hops`` 3 and
``local_quantile`` 0.75 repair the demo (seeds 0-3) and the street and keep the fountain and
the temple; ``hops`` 2 leaves the demo folded (it also removes true wide-baseline pairs inside a
copy), ``hops`` 4 leaves the demo and the street folded (rows spread over both copies), and
``local_quantile`` 0.9 lets the facade tracks count as local. ``local_quantile=None, hops=1``
compares direct neighbours over all consistent inliers, as the first version of this scorer did
(which left the demo folded).
"""

from __future__ import annotations

import numpy as np

from xdg_filter.colmap.database import ColmapDatabase
from xdg_filter.defaults import DEFAULT_THRESHOLD
from xdg_filter.scorers.base import PairScores, ScoringInputs
from xdg_filter.scorers.cues import (
    consistent_inliers,
    diffuse,
    effective_neighbours,
    local_inliers,
    neighbourhood_agreement,
    triangle_evidence,
    unique_track_fraction,
    view_graph,
)
from xdg_filter.scorers.tracks import build_tracks, read_match_graph

KEEP_THRESHOLD = DEFAULT_THRESHOLD  # p(agreement) lands exactly on the pipeline's tau


def agreement_to_p(cosine: np.ndarray, agreement: float) -> np.ndarray:
    """Piecewise linear, monotone: 0 -> 0, ``agreement`` -> 0.8, 1 -> 1."""
    low = KEEP_THRESHOLD * cosine / agreement
    high = KEEP_THRESHOLD + (1.0 - KEEP_THRESHOLD) * (cosine - agreement) / (1.0 - agreement)
    return np.clip(np.where(cosine < agreement, low, high), 0.0, 1.0)


class GeometricScorer:
    """p(match) from the view graph's neighbourhood agreement (see the module docstring).

    ``agreement``: the cosine at which p = 0.8 (default 0.5). ``rounds``: reweighting rounds
    (default 5; 1 = no reweighting). ``local_quantile``: tracks up to this quantile of track
    length are local support (default 0.75; None: every inlier). ``hops``: how many steps of
    the local view graph a neighbourhood spans (default 3). ``use_unique_tracks``: multiply in
    Yan 2017's unique-track cue with ``min_track_length`` (3, as the paper) and ``alpha`` (1.0:
    an image joins the iconic set while it sees more new tracks than covered ones).
    """

    name = "geometric"
    per_pair = False  # judges each pair from the whole graph: cannot be split across workers

    def __init__(
        self,
        *,
        agreement: float = 0.5,
        rounds: int = 5,
        use_unique_tracks: bool = False,
        min_track_length: int = 3,
        alpha: float = 1.0,
        consistent_only: bool = True,
        min_neighbours: float = 3.0,
        local_quantile: float | None = 0.75,
        hops: int = 3,
    ):
        if not 0.0 < agreement < 1.0:
            raise ValueError(f"agreement must be in (0, 1), got {agreement}")
        if rounds < 1:
            raise ValueError(f"rounds must be >= 1, got {rounds}")
        if hops < 1:
            raise ValueError(f"hops must be >= 1, got {hops}")
        if local_quantile is not None and not 0.0 < local_quantile <= 1.0:
            raise ValueError(f"local_quantile must be in (0, 1], got {local_quantile}")
        self.agreement = agreement
        self.rounds = rounds
        self.use_unique_tracks = use_unique_tracks
        self.min_track_length = min_track_length
        self.alpha = alpha
        self.consistent_only = consistent_only
        self.min_neighbours = min_neighbours
        self.local_quantile = local_quantile
        self.hops = hops
        self.note = (
            f"weight-free neighbourhood agreement of the view graph: p = 0.8 at cosine "
            f"{agreement:g} (tau 0.8 keeps its meaning), "
            + (
                "all inliers"
                if local_quantile is None
                else f"inliers on tracks up to the {local_quantile:g} length quantile"
            )
            + f", {hops} hop(s), {rounds} reweighting rounds"
            + (", times Yan 2017 unique-track fraction" if use_unique_tracks else "")
        )

    def score(self, inputs: ScoringInputs) -> PairScores:
        if not inputs.candidates:
            return PairScores(p_match={})
        with ColmapDatabase.open(inputs.database, writable=False) as db:
            graph = read_match_graph(db, inputs.candidates)
        p = self.score_graph(graph)
        return PairScores(
            p_match={int(pid): float(v) for pid, v in zip(graph.pair_ids, p, strict=True)}
        )

    def score_graph(self, graph) -> np.ndarray:
        """p(match) per pair of ``graph`` (aligned with ``graph.pair_ids``)."""
        pairs = graph.pair_images
        tracks = build_tracks(graph)
        support = consistent_inliers(graph, tracks) if self.consistent_only else graph.num_inliers
        support = support.astype(np.float32)
        base = view_graph(graph.pair_images, support, graph.num_images)
        judged = triangle_evidence(base, pairs) & (
            effective_neighbours(base, pairs, support) >= self.min_neighbours
        )
        if self.local_quantile is None:
            local = support
        else:
            local = local_inliers(graph, tracks, self.local_quantile, self.consistent_only)
        local = local.astype(np.float32)
        scale = np.ones(pairs.shape[0], dtype=np.float32)
        for _ in range(self.rounds):
            reach = diffuse(view_graph(pairs, local * scale, graph.num_images), self.hops)
            cosine = neighbourhood_agreement(reach, pairs, reach[pairs[:, 0], pairs[:, 1]])
            p = np.where(judged, agreement_to_p(cosine, self.agreement), 1.0)
            scale = np.minimum(1.0, p / KEEP_THRESHOLD).astype(np.float32)
        if self.use_unique_tracks:
            unique, counted = unique_track_fraction(
                graph, tracks, min_track_length=self.min_track_length, alpha=self.alpha
            )
            fraction = np.where(counted > 0, unique / np.maximum(counted, 1), 1.0)
            p = p * agreement_to_p(fraction, self.agreement)
        return p
