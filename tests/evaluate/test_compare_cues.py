"""The loop-constraint cues of examples/compare_cues.py, on exact poses and on the demo scene.

The README's comparison of the classical cues rests on these functions; here they are checked
where the answer is known: exact relative poses close every loop, one corrupted pair fails its
loops, and a translated twin (right rotation, wrong direction) fails the triangles but not the
rotation loops, which is the claim the README makes about rigid twins.
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers.examples import load_example


@pytest.fixture(scope="module")
def cues():
    return load_example("compare_cues")


def rotation_about(axis, degrees: float) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = np.radians(degrees)
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def ring_poses(num: int = 10, reach: int = 3) -> dict[tuple[int, int], tuple]:
    """Cameras on a circle looking at its centre; every pair within ``reach`` steps gets its
    exact relative pose (x2 = R x1 + t, t unit), keyed (smaller id, larger id)."""
    rotations, centres = {}, {}
    for i in range(num):
        angle = 2 * np.pi * i / num
        centre = np.array([4 * np.cos(angle), 4 * np.sin(angle), 1.0 + 0.2 * (i % 3)])
        forward = -centre / np.linalg.norm(centre)
        right = np.cross(forward, [0, 0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        rotations[i + 1] = np.stack([right, down, forward])  # cam_from_world rows
        centres[i + 1] = centre
    poses = {}
    for a in range(1, num + 1):
        for b in range(a + 1, num + 1):
            if min(b - a, num - (b - a)) > reach:
                continue
            R = rotations[b] @ rotations[a].T
            t = -rotations[b] @ centres[b] + R @ (rotations[a] @ centres[a])
            poses[(a, b)] = (R, t / np.linalg.norm(t))
    return poses


def test_directed_gives_the_other_centre_in_either_order(cues):
    poses = ring_poses()
    for (a, b), (R, t) in poses.items():
        R_ba, d_ab = cues.directed(poses, a, b)
        R_ab, d_ba = cues.directed(poses, b, a)
        assert np.allclose(R_ba, R) and np.allclose(d_ab, -R.T @ t)
        assert np.allclose(R_ba @ R_ab, np.eye(3))
        # The direction from a to b, seen from b, is minus the direction from b to a.
        assert np.allclose(R_ba @ d_ab, -d_ba)
    assert cues.directed(poses, 1, 6) is None  # not a pair


def test_exact_poses_close_every_loop_and_triangle(cues):
    poses = ring_poses()
    loops = cues.rotation_loops(poses, trees=20, max_error=1.0, seed=0)
    triangles = cues.translation_triplets(poses, max_error=1.0)
    assert set(loops) == set(poses) == set(triangles)
    assert min(loops.values()) == 1.0
    assert min(triangles.values()) == 1.0


def test_a_wrong_rotation_fails_its_loops_and_triangles(cues):
    poses = ring_poses()
    R, t = poses[(3, 4)]
    poses[(3, 4)] = (rotation_about([0, 1, 0], 30) @ R, t)
    loops = cues.rotation_loops(poses, trees=50, max_error=5.0, seed=0)
    triangles = cues.translation_triplets(poses, max_error=5.0)
    assert loops[(3, 4)] == 0.0
    assert min(v for e, v in loops.items() if e != (3, 4)) > 0.0  # the rest close elsewhere
    assert triangles[(3, 4)] == 0.0
    assert triangles[(1, 2)] == 1.0  # far from the corrupted pair


def test_a_translated_twin_fails_the_triangles_not_the_rotation_loops(cues):
    poses = ring_poses()
    R, t = poses[(3, 4)]
    poses[(3, 4)] = (R, -t)  # the twin stands on the other side: same rotation
    loops = cues.rotation_loops(poses, trees=20, max_error=1.0, seed=0)
    triangles = cues.translation_triplets(poses, max_error=5.0)
    assert loops[(3, 4)] == 1.0
    assert triangles[(3, 4)] == 0.0


def test_cone_error_is_zero_inside_and_positive_outside(cues):
    u, w = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    inside = np.array([1.0, 1.0, 0]) / np.sqrt(2)
    assert cues.cone_error(inside, u, w) == pytest.approx(0.0, abs=1e-6)
    assert cues.cone_error(-inside, u, w) == pytest.approx(135.0)  # nearest edge: u or w
    above = np.array([1.0, 1.0, 1.0]) / np.sqrt(3)
    assert cues.cone_error(above, u, w) == pytest.approx(np.degrees(np.arcsin(1 / np.sqrt(3))))


def test_ranking_measures(cues):
    true, dg = np.array([0.9, 0.8, 0.7, 0.2]), np.array([0.1, 0.75])
    assert cues.roc_auc(true, dg) == pytest.approx(6 / 8)
    assert cues.kept_at(true, dg, 0.75) == 1  # keeping 3 of 4 true pairs (>= 0.7) keeps 0.75
    assert cues.kept_at(true, dg, 1.0) == 1  # every true pair: threshold 0.2
    assert cues.kept_at(true, dg, 0.25) == 0  # at least a quarter: threshold 0.8
    assert np.isnan(cues.roc_auc(true, np.array([])))


def test_relative_poses_of_the_demo_match_the_renderer(cues, demo_scene):
    """The poses recovered from the demo database's stored geometry (no relative pose is
    stored there) against the renderer's: the comparison's inputs are what it says."""
    poses = cues.relative_poses(demo_scene.database_path)
    by_id = {truth.image_id: truth for truth in demo_scene.images.values()}
    true_pairs = {p.pair_id for p in demo_scene.pairs if p.true_inlier_ratio >= cues.TRUE_SHARE}
    errors, directions = [], []
    for pair_id, (a, b, R, t) in poses.items():
        if pair_id not in true_pairs:
            continue
        ra = by_id[a].cam_from_world.rotation.matrix()
        rb = by_id[b].cam_from_world.rotation.matrix()
        errors.append(cues.angle_deg(R @ (rb @ ra.T).T))
        expected = ra @ (by_id[b].center - by_id[a].center)
        expected /= np.linalg.norm(expected)
        directions.append(np.degrees(np.arccos(np.clip(-R.T @ t @ expected, -1, 1))))
    assert len(errors) > 0.9 * len(true_pairs)
    assert np.median(errors) < 1.0
    assert np.median(directions) < 2.0
