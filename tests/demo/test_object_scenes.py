"""The tabletop development scenes: known doppelgangers that fold plain COLMAP mapping."""

from __future__ import annotations

import shutil
import sqlite3

import numpy as np
import pytest

from xdg_filter.demo.build import build_demo, neutralise_pairs, run_mapping
from xdg_filter.demo.fold import fold_report
from xdg_filter.demo.objects import OBJECT_KINDS, ObjectSceneOptions, make_object_scene
from xdg_filter.demo.scene import Camera

SMALL = dict(width=200, height=150, focal_length=210.0, supersampling=1)


def _twin_camera(scene, camera: Camera) -> Camera:
    """The camera moved with the twin transform: it sees copy B as ``camera`` sees copy A."""
    R, t = scene.copy_transform
    center = R @ camera.center + t
    rotation = camera.R @ R.T
    return Camera("twin.png", camera.K, rotation, -rotation @ center, camera.width, camera.height)


@pytest.mark.parametrize("kind", ["turntable", "duplicates"])
def test_the_twin_camera_sees_the_same_object_and_other_context(kind):
    scene = make_object_scene(ObjectSceneOptions(kind=kind, **SMALL))
    camera = max(
        scene.cameras, key=lambda c: scene.copy_fractions(c)[0] - scene.copy_fractions(c)[1]
    )
    twin = _twin_camera(scene, camera)
    image, twin_image = scene.render(camera), scene.render(twin)
    _, quads = scene.cast(camera, np.array([[100.0, 75.0]]))
    assert scene.quads[int(quads[0])].copy == 0  # the image centre is on copy A
    # The same texture; the turntable's back face is lit 10 % darker than its front.
    patch, twin_patch = (x[70:80, 95:105].astype(float).ravel() for x in (image, twin_image))
    assert np.corrcoef(patch, twin_patch)[0, 1] > 0.99
    assert not np.array_equal(image, twin_image)  # the table differs


def test_the_same_seed_renders_the_same_images_and_another_seed_other_ones():
    first, again, other = (
        make_object_scene(ObjectSceneOptions(seed=s, **SMALL)) for s in (3, 3, 4)
    )
    assert np.array_equal(first.render(first.cameras[5]), again.render(again.cameras[5]))
    assert not np.array_equal(first.render(first.cameras[5]), other.render(other.cameras[5]))


def test_an_unknown_kind_is_refused():
    with pytest.raises(ValueError, match="kind must be one of"):
        ObjectSceneOptions(kind="castle")


@pytest.mark.slow
@pytest.mark.parametrize("kind", OBJECT_KINDS)
def test_each_kind_folds_unfiltered_and_maps_correctly_without_its_doppelganger_pairs(
    kind, tmp_path
):
    demo = build_demo(tmp_path / "scene", ObjectSceneOptions(kind=kind))
    assert demo.doppelganger_pairs
    reports = {}
    for label, removed in (("plain", []), ("known", demo.doppelganger_pair_ids)):
        folder = tmp_path / label
        folder.mkdir()
        shutil.copy(demo.database_path, folder / "database.db")
        neutralise_pairs(folder / "database.db", removed)
        reports[label] = fold_report(
            run_mapping(folder / "database.db", demo.image_path, folder / "sparse"), demo
        )
    assert reports["plain"].folded
    assert reports["known"].one_model, reports["known"].summary()


def test_the_symmetric_kind_stands_on_a_plain_table_and_the_others_on_a_textured_one():
    """The near-symmetric box has no context round it (until session 14 it stood on the
    turntable's textured table by mistake); the table rows of an image show it."""
    spread = {}
    for kind in ("symmetric", "turntable"):
        scene = make_object_scene(ObjectSceneOptions(kind=kind, **SMALL))
        assert scene.options.table_contrast == (0.0 if kind == "symmetric" else 1.0)
        image = scene.render(scene.cameras[0]).astype(float)
        spread[kind] = float(image[-12:].std())  # the bottom rows: the table before the box
    assert spread["symmetric"] < 1e-3 < 0.03 < spread["turntable"]
    textured = make_object_scene(ObjectSceneOptions(kind="symmetric", table_contrast=1.0, **SMALL))
    assert textured.render(textured.cameras[0])[-12:].astype(float).std() > 0.03


def test_more_unique_patches_leave_the_rest_of_the_scene_as_it_was():
    one = make_object_scene(ObjectSceneOptions(kind="symmetric", seed=2, **SMALL))
    five = make_object_scene(
        ObjectSceneOptions(kind="symmetric", seed=2, unique_patches=5, **SMALL)
    )
    for a, b in zip(one.cameras, five.cameras, strict=True):
        np.testing.assert_array_equal(a.R, b.R)
        np.testing.assert_array_equal(a.t, b.t)
    extra = five.quads[len(one.quads) - 1 : -1]  # the table comes last in both
    assert len(five.quads) == len(one.quads) + 4 and len(extra) == 4
    faces = five.quads[:4]
    for patch in extra:
        face = next(f for f in faces if np.allclose(f.normal, patch.normal))
        # On its face: 1 mm proud, inside its edges, and of the face's copy.
        offset = patch.origin - face.origin
        assert 1.5e-3 < np.dot(offset, face.normal) < 6e-3
        for corner in (offset, offset + patch.edge_u, offset + patch.edge_v):
            for edge in (face.edge_u, face.edge_v):
                assert 0 <= np.dot(corner, edge) / np.dot(edge, edge) <= 1
        assert patch.copy == face.copy
    heights = [round(float(np.dot(p.origin - f.origin, f.normal)), 6) for p, f in _on_faces(five)]
    assert len(set(heights)) == len(heights)  # no two patches tie in depth where they overlap
    with pytest.raises(ValueError, match="unique_patches must be >= 1"):
        ObjectSceneOptions(kind="symmetric", unique_patches=0)
    with pytest.raises(ValueError, match="only the symmetric kind"):
        ObjectSceneOptions(kind="turntable", unique_patches=3)


def _on_faces(scene):
    """(patch, its face) of every unique patch of a symmetric scene."""
    faces = scene.quads[:4]
    return [
        (q, next(f for f in faces if np.allclose(f.normal, q.normal))) for q in scene.quads[5:-1]
    ]


def test_finer_detail_adds_fine_texture_and_leaves_the_rest_of_the_scene_as_it_was():
    """``fine_detail`` (the evaluation's ``--fine-detail``, for renders as large as a photo):
    the cameras and each texture's coarser octaves are the seed's as without it (the finer
    ones come from a generator of their own), each texture has twice the resolution per
    octave and more of its variation at the finest scale."""
    base = make_object_scene(ObjectSceneOptions(kind="duplicates", seed=5, **SMALL))
    fine = make_object_scene(
        ObjectSceneOptions(kind="duplicates", seed=5, fine_detail=2, max_features=8192, **SMALL)
    )
    for a, b in zip(base.cameras, fine.cameras, strict=True):
        np.testing.assert_array_equal(a.R, b.R)
        np.testing.assert_array_equal(a.t, b.t)
    assert len(base.textures) == len(fine.textures)
    for coarse, detailed in zip(base.textures, fine.textures, strict=True):
        assert detailed.shape == (4 * coarse.shape[0], 4 * coarse.shape[1])
        shrunk = detailed.reshape(coarse.shape[0], 4, coarse.shape[1], 4).mean(axis=(1, 3))
        # the same coarse look: 6 of its 8 octaves of equal weight, about sqrt(6 / 8) = 0.87
        assert np.corrcoef(shrunk.ravel(), coarse.ravel())[0, 1] > 0.75

        def finest(texture, step):  # the variation between neighbours `step` texels apart
            return float(np.abs(np.diff(texture[::step, ::step], axis=1)).mean())

        assert finest(detailed, 1) > 2 * finest(coarse, 1) / 4  # per world unit: finer grain
    again = make_object_scene(ObjectSceneOptions(kind="duplicates", seed=5, fine_detail=2, **SMALL))
    for a, b in zip(fine.textures, again.textures, strict=True):
        np.testing.assert_array_equal(a, b)  # deterministic given the seed


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"fine_detail": 4}, "fine_detail must be from 0 to 3"),
        ({"fine_detail": -1}, "fine_detail must be from 0 to 3"),
        ({"max_features": 0}, "max_features must be >= 1"),
    ],
)
def test_finer_detail_or_features_out_of_range_are_refused(change, message):
    with pytest.raises(ValueError, match=message):
        ObjectSceneOptions(kind="turntable", **change)


def test_the_scene_sets_how_many_features_sift_keeps_per_image(tmp_path):
    """``max_features`` reaches the feature extraction (COLMAP's SIFT): with 60, no image of
    a real render holds twice that (SIFT keeps a feature's other orientations past the
    limit: 71-91 measured); with the default 4096, each holds more."""
    small = dict(SMALL, num_images=4)
    few = build_demo(
        tmp_path / "few", ObjectSceneOptions(kind="turntable", max_features=60, **small)
    )
    many = build_demo(tmp_path / "many", ObjectSceneOptions(kind="turntable", **small))
    counts = {}
    for name, demo in (("few", few), ("many", many)):
        with sqlite3.connect(demo.database_path) as connection:
            counts[name] = [row[0] for row in connection.execute("SELECT rows FROM keypoints")]
    assert len(counts["few"]) == len(counts["many"]) == 4
    assert max(counts["few"]) < 2 * 60 < min(counts["many"]), counts
