"""Re-localising each image against the finished model: registered where it is best explained?

The incremental mapper registers an image once, against the model as it stands at that moment,
and never moves it again (bundle adjustment only refines). An image of a doppelganger surface
that is registered before its true surroundings are reconstructed stays at its twin's place,
even when the finished model explains it far better elsewhere. A fold of one image is invisible
to the split test (:mod:`xdg_filter.scorers.conflict`): a side needs two images, and one image's
3D points are all shared with the rest, so nothing of it is unique.

For image ``j``: every inlier match of its candidate pairs to a registered image whose keypoint
is a 3D point gives a 2D-3D correspondence. The *support* of a pose is the number of them it
reprojects within ``max_error`` pixels (the mapper's own ``abs_pose_max_error``, 12). The
current pose's support is counted; pycolmap's LO-RANSAC absolute pose (then refined) finds the
best-supported pose over all of them. ``j`` is *misplaced* when that pose has at least ``ratio``
times the current support and at least the 30 correspondences the mapper registers an image on:
the same evidence the mapper weighs, only complete. A correctly placed image finds its own
pose back (support equal to within a few correspondences), so no distance threshold is needed.
Only an image whose own observations are at most ``1 / (1 + ratio)`` of its correspondences can
pass, so only those are re-localised, and only their keypoint positions are read (cheap on
large models).

The pairs given may include pairs an earlier round set aside (the conflict scorer passes every
candidate pair): a true pair of the image that a fold's split removed is still evidence of where
the image belongs. Each of the image's pairs is then told apart by the better pose
(:attr:`Relocated.fits`): most of its correspondences reprojected within ``max_error`` there
(the pairs that hold the image at its better place) or not (the pairs that placed it where it
is).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from xdg_filter.scorers.model_view import ModelView


@dataclass(frozen=True)
class Relocated:
    row: int  # image row of the model
    correspondences: int
    support: int  # correspondences within max_error at the registered pose
    elsewhere: int  # at the best pose LO-RANSAC finds
    edges: np.ndarray  # indices of the image's edges (its candidate pairs in the model)
    # Per entry of ``edges``: at least ``MIN_FIT`` of the pair's correspondences and at least
    # ``fit_share`` of them reprojected within ``max_error`` at the better pose.
    fits: np.ndarray | None = None


MIN_FIT = 15  # correspondences a pair needs for a verdict at the better pose (step 8's minimum)


def incident_edges(num_images: int, edges: np.ndarray) -> list[np.ndarray]:
    """Per image row, the indices of the edges that touch it (one sort, not one scan each)."""
    ends = np.concatenate([edges[:, 0], edges[:, 1]]).astype(np.int64)
    index = np.concatenate([np.arange(len(edges))] * 2)
    order = np.argsort(ends, kind="stable")
    bounds = np.searchsorted(ends[order], np.arange(num_images + 1))
    return [index[order[bounds[r] : bounds[r + 1]]] for r in range(num_images)]


def carried_inliers(
    view: ModelView, row: int, edges: np.ndarray, matches: list, incident: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every inlier of ``row``'s pairs (``incident``: their edge indices) whose keypoint in the
    other image is a 3D point: (keypoint of ``row``, 3D point, edge index), one entry each."""
    mine_all, points, owners = [], [], []
    for k in incident.tolist():
        m = matches[k]
        if m is None or len(m) == 0:
            continue
        a, b = edges[k]
        mine, theirs = (m[:, 0], m[:, 1]) if a == row else (m[:, 1], m[:, 0])
        their_points = view.keypoint_point[b if a == row else a]
        ok = (theirs < len(their_points)) & (mine < len(view.keypoint_point[row]))
        ids = np.full(len(theirs), -1, dtype=np.int64)
        ids[ok] = their_points[theirs[ok]]
        keep = ids >= 0
        mine_all.append(mine[keep].astype(np.int64))
        points.append(ids[keep])
        owners.append(np.full(int(keep.sum()), k, dtype=np.int64))
    if not points:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, empty
    return np.concatenate(mine_all), np.concatenate(points), np.concatenate(owners)


def correspondences(
    view: ModelView, row: int, edges: np.ndarray, matches: list, incident: np.ndarray
) -> np.ndarray:
    """(K, 2) distinct (keypoint of ``row``, 3D point) pairs from the inliers of its pairs
    (``incident``: their edge indices): every inlier whose other keypoint is a 3D point."""
    mine, points, _ = carried_inliers(view, row, edges, matches, incident)
    # One int64 key per (keypoint, point): a 1-D unique, several times faster than axis=0.
    keys = np.unique(mine * len(view.xyz) + points)
    return np.stack(np.divmod(keys, len(view.xyz)), 1).reshape(-1, 2)


def support(view: ModelView, row: int, xy: np.ndarray, xyz: np.ndarray, max_error: float) -> int:
    """How many of the correspondences the registered pose of ``row`` reprojects within
    ``max_error`` pixels."""
    projected, _ = view.project(row, xyz)
    error = np.linalg.norm(projected - xy, axis=1)
    return int(np.sum(np.nan_to_num(error, nan=np.inf) <= max_error))


def pairs_fitting(
    view: ModelView,
    row: int,
    edges: np.ndarray,
    matches: list,
    incident: np.ndarray,
    cam_from_world: np.ndarray,
    max_error: float,
    fit_share: float,
) -> np.ndarray:
    """Per entry of ``incident`` (edge indices of ``row``): do at least ``MIN_FIT`` of the
    pair's correspondences, and at least ``fit_share`` of them, reproject within ``max_error``
    pixels of ``row``'s keypoint when ``row`` stands at ``cam_from_world`` (3 x 4)?"""
    mine, points, owner = carried_inliers(view, row, edges, matches, incident)
    fits = np.zeros(len(incident), dtype=bool)
    if len(points) == 0:
        return fits
    keypoints = np.asarray(view.keypoint_source(row), dtype=np.float64).reshape(-1, 2)
    # Anywhere in front of the camera: a point just outside the image can still lie within
    # max_error of a keypoint at its border.
    xy, _ = view.project(row, view.xyz[points], cam_from_world, inside_only=False)
    error = np.nan_to_num(np.linalg.norm(xy - keypoints[mine], axis=1), nan=np.inf)
    position = np.full(len(edges), -1, dtype=np.int64)
    position[incident] = np.arange(len(incident))
    slot = position[owner]  # each correspondence's entry of ``incident``
    total = np.bincount(slot, minlength=len(incident))
    within = np.bincount(slot, weights=error <= max_error, minlength=len(incident))
    return (total >= MIN_FIT) & (within >= fit_share * np.maximum(total, 1))


def misplaced_images(
    view: ModelView,
    edges: np.ndarray,
    matches: list,
    ratio: float,
    max_error: float = 12.0,
    min_inliers: int = 30,
    fit_share: float = 0.5,
) -> list[Relocated]:
    """The images the finished model explains at least ``ratio`` times better elsewhere, by at
    least ``min_inliers`` correspondences there (the mapper's ``abs_pose_min_num_inliers``: the
    least it registers an image on); each with its pairs that fit the better pose (at least
    ``fit_share`` of their correspondences)."""
    import pycolmap

    if view.keypoint_source is None:
        return []
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = max_error
    found = []
    incident = incident_edges(view.num_images, edges)
    for row in range(view.num_images):
        pairs = correspondences(view, row, edges, matches, incident[row])
        if len(pairs) < min_inliers:
            continue
        # The correspondences the image itself observes fit its pose (the mapper made them):
        # when they alone leave no room for ratio times more elsewhere, skip the RANSAC.
        observed = int(np.sum(view.keypoint_point[row][pairs[:, 0]] == pairs[:, 1]))
        if observed * (1 + ratio) > len(pairs):
            continue
        xy, xyz = view.keypoint_source(row)[pairs[:, 0]], view.xyz[pairs[:, 1]]
        here = support(view, row, xy, xyz, max_error)
        if here * (1 + ratio) > len(pairs):
            continue
        result = pycolmap.estimate_and_refine_absolute_pose(xy, xyz, view.cameras[row], options)
        if result is None:
            continue
        elsewhere = int(result["num_inliers"])
        if elsewhere >= max(ratio * here, min_inliers):
            pose = np.asarray(result["cam_from_world"].matrix(), dtype=np.float64)
            fits = pairs_fitting(
                view, row, edges, matches, incident[row], pose, max_error, fit_share
            )
            found.append(Relocated(row, len(pairs), here, elsewhere, incident[row], fits))
    return found
