"""Step 8 of the conflict scorer: each pair's inliers carried through the model (real
pycolmap cameras, numpy-built models; the rendered scenes are in test_conflict.py)."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest
from helpers.array_views import array_view

from xdg_filter.scorers.consistency import MIN_TRANSFERABLE, transferred_shares


@pytest.fixture(params=["PINHOLE", "SIMPLE_RADIAL"])
def camera(request):
    if request.param == "PINHOLE":
        return pycolmap.Camera.create_from_model_id(
            1, pycolmap.CameraModelId.PINHOLE, 500.0, 640, 480
        )
    camera = pycolmap.Camera.create_from_model_id(
        1, pycolmap.CameraModelId.SIMPLE_RADIAL, 500.0, 640, 480
    )
    camera.params = [500.0, 320.0, 240.0, -0.08]  # barrel distortion, in keypoints and model
    return camera


def test_true_matches_are_carried_onto_their_keypoints_and_a_twin_s_are_not(camera):
    rng = np.random.default_rng(0)
    points = rng.uniform(-1, 1, (200, 3))
    view = array_view(camera, [(0.0, -6.0, 1.0), (3.0, -5.0, 1.5), (-3.0, -5.0, 0.5)], points)
    true = np.stack([np.arange(200), np.arange(200)], 1).astype(np.uint32)
    # A doppelganger pair: image 0's keypoints of the points matched to image 1's keypoints of
    # other points (a copy of the scene moved aside would give such matches).
    twin = np.stack([np.arange(200), np.roll(np.arange(200), 17)], 1).astype(np.uint32)
    half = np.concatenate([true[:100], twin[100:]])
    edges = np.array([(0, 1), (0, 1), (1, 2), (0, 2)])
    shares = transferred_shares(view, edges, [true, twin, true, half], max_error=4.0)
    assert shares[0] == 1.0 and shares[2] == 1.0
    assert shares[1] < 0.05
    assert 0.45 <= shares[3] < 0.55  # the true half


def test_a_twin_along_the_baseline_fits_the_epipolar_geometry_but_is_not_carried():
    """The street's case: the copy lies along the walk, so every doppelganger match lies on
    its epipolar line; carried through the model's 3D points it still lands elsewhere."""
    camera = pycolmap.Camera.create_from_model_id(1, pycolmap.CameraModelId.PINHOLE, 500, 640, 480)
    rng = np.random.default_rng(3)
    facade = np.stack([rng.uniform(-2, 2, 150), np.full(150, 4.0), rng.uniform(-1, 1, 150)], 1)
    copy = facade + np.array([6.0, 0.0, 0.0])  # the twin building, 6 units along the street
    # Image 1, 6 units on, sees the copy exactly where image 0 sees the facade.
    view = array_view(
        camera,
        [(0.0, 0.0, 0.0), (6.0, 0.0, 0.0)],
        np.concatenate([facade, copy]),
        forward=np.array([0.0, 1.0, 0.0]),
    )
    view.keypoint_point[0][150:] = -1  # image 0 observes the facade only
    view.keypoint_point[1][:150] = -1  # image 1 the copy only
    doppelganger = np.stack([np.arange(150), 150 + np.arange(150)], 1).astype(np.uint32)
    # The premise: each match lies on its epipolar line of the two poses (x1' E x0 = 0).
    R = view.cam_from_world[1, :, :3] @ view.cam_from_world[0, :, :3].T
    t = view.cam_from_world[1, :, 3] - R @ view.cam_from_world[0, :, 3]
    E = np.cross(np.eye(3), t) @ R  # [t]x R
    x0, x1 = (
        np.c_[
            np.asarray(camera.cam_from_img(view.keypoint_source(k)[doppelganger[:, k]])),
            np.ones(150),
        ]
        for k in (0, 1)
    )
    assert np.abs(np.einsum("ni,ij,nj->n", x1, E, x0)).max() < 1e-9
    shares = transferred_shares(view, np.array([(0, 1)]), [doppelganger])
    assert shares[0] == 0.0


def test_a_pose_moved_contradicts_its_true_pairs_and_too_few_points_give_no_verdict(camera):
    rng = np.random.default_rng(1)
    points = rng.uniform(-1, 1, (150, 3))
    view = array_view(camera, [(0.0, -6.0, 1.0), (3.0, -5.0, 1.5)], points)
    true = np.stack([np.arange(150), np.arange(150)], 1).astype(np.uint32)
    # Image 1 registered elsewhere: it observes none of these points, and image 0's points
    # land away from its keypoints.
    view.cam_from_world[1, :, 3] += np.array([1.5, 0.0, 0.0])
    view.keypoint_point[1][:] = -1
    edges = np.array([(0, 1), (0, 1), (0, 1)])
    few = true[: MIN_TRANSFERABLE - 1]  # one direction only here: fewer than the minimum
    shares = transferred_shares(view, edges, [true, None, few], max_error=4.0)
    assert shares[0] < 0.05
    assert np.isnan(shares[1]) and np.isnan(shares[2])
    view.keypoint_source = None  # a view without keypoint positions judges nothing
    assert np.isnan(transferred_shares(view, edges, [true, true, true])).all()
