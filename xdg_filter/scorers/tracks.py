"""Feature tracks from verified inlier matches, in numpy, linear in the number of matches.

A *feature* is an (image, keypoint) node; a verified inlier match is an edge; a *track* is a
connected component of that graph (Yan et al. CVPR 2017 §3 build tracks from the RANSAC-verified
matches, as here). Unlike the breadth-first search of Yan's code, union-find does not depend on
the visiting order, so a track may hold two keypoints of one image (a *conflicting* track); the
observation list below counts such an image once.

No image x image x keypoint table is ever built: features get a dense id from a per-image
offset (the largest keypoint index that any match uses), so memory is O(matched features +
matches).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from xdg_filter.colmap.database import CandidatePair, ColmapDatabase
from xdg_filter.graph import node_labels


@dataclass(frozen=True)
class MatchGraph:
    """The verified inliers of the candidate pairs, flattened.

    ``pair_index[m]`` is the position (in ``pair_ids``) of the pair that match ``m`` belongs
    to; ``feature1/feature2`` are dense feature ids; ``image_index`` are 0-based image rows.
    """

    pair_ids: np.ndarray  # (P,) int64, sorted
    pair_images: np.ndarray  # (P, 2) int64 image rows (image_id1 < image_id2)
    num_inliers: np.ndarray  # (P,) int64 inliers actually stored
    pair_index: np.ndarray  # (M,) int32
    feature1: np.ndarray  # (M,) int64
    feature2: np.ndarray  # (M,) int64
    feature_image: np.ndarray  # (F,) int32: the image row of every dense feature id
    image_ids: np.ndarray  # (N,) int64 image id of every image row

    @property
    def num_images(self) -> int:
        return int(self.image_ids.size)


def read_match_graph(database: ColmapDatabase, candidates: Sequence[CandidatePair]) -> MatchGraph:
    """Stream the inliers of ``candidates`` once and give every matched keypoint a dense id."""
    ordered = sorted(candidates, key=lambda c: c.pair_id)
    pair_ids = np.array([c.pair_id for c in ordered], dtype=np.int64)
    image_ids = np.unique(
        np.array([[c.image_id1, c.image_id2] for c in ordered], dtype=np.int64).reshape(-1, 2)
    )
    row_of = {int(i): k for k, i in enumerate(image_ids.tolist())}
    pair_images = np.array(
        [[row_of[c.image_id1], row_of[c.image_id2]] for c in ordered], dtype=np.int64
    ).reshape(-1, 2)
    position = {int(p): k for k, p in enumerate(pair_ids.tolist())}

    # Pass 1 keeps the blobs as read-only views and finds every image's largest keypoint
    # index; pass 2 writes dense feature ids into preallocated arrays. No (M,) temporaries
    # beyond the outputs: 50 million matches stay under 2 GiB.
    views: list[tuple[int, np.ndarray]] = []
    counts = np.zeros(len(ordered), dtype=np.int64)
    size = np.zeros(image_ids.size, dtype=np.int64)
    for row in database.iter_two_view_geometries(pair_ids.tolist()):
        matches = row.inlier_matches
        if matches is None or matches.shape[0] == 0:  # two columns: checked on read
            continue
        k = position[row.pair_id]
        counts[k] = matches.shape[0]
        i, j = pair_images[k]
        size[i] = max(size[i], int(matches[:, 0].max()) + 1)
        size[j] = max(size[j], int(matches[:, 1].max()) + 1)
        views.append((k, matches))
    offset = np.concatenate([[0], np.cumsum(size)])
    total = int(counts.sum())
    feature1 = np.empty(total, dtype=np.int64)
    feature2 = np.empty(total, dtype=np.int64)
    pair_index = np.empty(total, dtype=np.int32)
    start = 0
    for k, matches in views:
        end = start + matches.shape[0]
        i, j = pair_images[k]
        np.add(matches[:, 0], offset[i], out=feature1[start:end], casting="unsafe")
        np.add(matches[:, 1], offset[j], out=feature2[start:end], casting="unsafe")
        pair_index[start:end] = k
        start = end
    del views
    return MatchGraph(
        pair_ids=pair_ids,
        pair_images=pair_images,
        num_inliers=counts,
        pair_index=pair_index,
        feature1=feature1,
        feature2=feature2,
        feature_image=np.repeat(np.arange(image_ids.size, dtype=np.int32), size),
        image_ids=image_ids,
    )


@dataclass(frozen=True)
class Tracks:
    """Tracks and who sees them: ``track_of_match`` and (image, track) observations."""

    track_of_match: np.ndarray  # (M,) int64 track index per inlier match
    length: np.ndarray  # (T,) int64 distinct images per track
    obs_image: np.ndarray  # (O,) int64 image rows, sorted by (track, image), deduplicated
    obs_track: np.ndarray  # (O,) int64
    conflicting: np.ndarray  # (T,) bool: two keypoints of one image in the track


def build_tracks(graph: MatchGraph) -> Tracks:
    num_features = graph.feature_image.size
    label = node_labels(num_features, graph.feature1, graph.feature2)
    used = np.zeros(num_features, dtype=bool)
    used[graph.feature1] = True
    used[graph.feature2] = True
    features = np.flatnonzero(used)
    roots, track_of_feature = np.unique(label[features], return_inverse=True)
    dense = np.full(num_features, -1, dtype=np.int64)
    dense[features] = track_of_feature
    num_tracks = roots.size
    image = graph.feature_image[features].astype(np.int64)
    key = track_of_feature.astype(np.int64) * max(graph.num_images, 1) + image
    unique_key, per_key = np.unique(key, return_counts=True)
    obs_track, obs_image = np.divmod(unique_key, max(graph.num_images, 1))
    conflicting = np.zeros(num_tracks, dtype=bool)
    conflicting[obs_track[per_key > 1]] = True
    return Tracks(
        track_of_match=dense[graph.feature1],
        length=np.bincount(obs_track, minlength=num_tracks),
        obs_image=obs_image,
        obs_track=obs_track,
        conflicting=conflicting,
    )
