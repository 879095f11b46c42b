"""What the finished model contradicts: each pair's inliers carried through the model.

Once the rounds of the conflict scorer (:mod:`xdg_filter.scorers.conflict`) have taken the
fold apart, the last mapping is the scorer's best view of the scene. A true pair's inliers are
true correspondences: where one keypoint of an inlier is a 3D point of the model, that point
projects onto the other keypoint in the other image. A doppelganger pair's inliers match the
twin's surface instead, so the point lands elsewhere (or behind the camera). Each pair gets the
share of its *transferable* inliers (one keypoint a 3D point; both directions counted) that
land within ``max_error`` pixels (4: the mapper's own ``filter_max_reproj_error``) of the
matched keypoint, when at least ``MIN_TRANSFERABLE`` of them can be carried (else no verdict).

A transfer, not an epipolar test: on a street of identical facades the twin lies along the
walk, which is along the baseline, so a doppelganger's matches satisfy the true epipolar
geometry (measured on the rendered street: the Sampson distance let its kept doppelganger pair
through, the transfer removes all 101). Measured on the correct (known-answer) models of the
rendered scenes: no pair with four fifths of its inliers true scores below 0.5, and at most 3 of
101-116 doppelganger pairs per scene reach it.

This is only as right as the model: an image the model still misplaces contradicts its true
pairs (they go) and explains its doppelganger pairs (they stay), which leaves the fold as it
was. Pairs with an image outside the model are not judged here.
"""

from __future__ import annotations

import numpy as np

from xdg_filter.scorers.model_view import ModelView
from xdg_filter.scorers.relocalise import carried_inliers, incident_edges
from xdg_filter.scorers.splits import maximum_spanning_tree

MIN_TRANSFERABLE = 15  # as many as the least a pair needs to be a candidate (--min-inliers)
# pycolmap's (and COLMAP's) abs_pose_min_num_inliers: an image whose pairs with the model hold
# fewer inliers than this is not registered through them.
JOIN_INLIERS = 30
# A pair of which the model explains at least this share of inliers is, by the model's own
# account, mostly true: a group of images that such a pair alone joins is not cut off.
JOIN_SHARE = 0.5


def transferred_shares(
    view: ModelView, edges: np.ndarray, matches: list, max_error: float = 4.0
) -> np.ndarray:
    """Per edge (image rows of ``view``): the share of its transferable inlier ``matches``
    that the model carries within ``max_error`` pixels of the matched keypoint; NaN for an
    edge with fewer than ``MIN_TRANSFERABLE`` of them, or when ``view`` has no keypoint
    positions. One projection per image, over the inliers of all its pairs."""
    within = np.zeros(len(edges))
    judged = np.zeros(len(edges))
    if view.keypoint_source is None or len(edges) == 0:
        return np.full(len(edges), np.nan)
    for row, incident in enumerate(incident_edges(view.num_images, edges)):
        target, point, owner = carried_inliers(view, row, edges, matches, incident)
        if len(point) == 0:
            continue
        keypoints = np.asarray(view.keypoint_source(row), dtype=np.float64).reshape(-1, 2)
        xy, _ = view.project(row, view.xyz[point])  # NaN behind the camera or outside
        error = np.linalg.norm(xy - keypoints[target], axis=1)
        within += np.bincount(
            owner, weights=np.nan_to_num(error, nan=np.inf) <= max_error, minlength=len(edges)
        )
        judged += np.bincount(owner, minlength=len(edges))
    return np.where(judged >= MIN_TRANSFERABLE, within / np.maximum(judged, 1), np.nan)


def rejoining(
    num_images: int, kept: np.ndarray, removed: np.ndarray, removed_order: np.ndarray
) -> list[int]:
    """Which ``removed`` edges (indices) to keep so that the removals cut no group of images
    apart: the images joined by ``kept`` and ``removed`` edges together stay joined.

    ``kept`` and ``removed`` are edges (image rows) strong enough to register an image through
    (:data:`JOIN_INLIERS`); ``removed_order`` ranks the removed ones, the first kept first
    (Kruskal over the groups the kept edges leave: the fewest edges, the best ones).
    The conflict scorer's steps 5 and 8 pass only removed pairs the model mostly explains
    (:data:`JOIN_SHARE`).
    """
    kept = kept.reshape(-1, 2)
    # One maximum spanning forest: every kept edge weighs more than any removed one, and the
    # removed ones weigh in their order (``removed_order`` is a permutation of them).
    rank = np.empty(len(removed_order), dtype=np.float64)
    rank[removed_order] = np.arange(len(removed_order), 0, -1)
    edges = np.concatenate([kept, removed.reshape(-1, 2)])
    weights = np.concatenate([np.full(len(kept), len(removed_order) + 1.0), rank])
    chosen = maximum_spanning_tree(num_images, edges, weights)
    return [int(e) - len(kept) for e in chosen.tolist() if e >= len(kept)]
