"""The built-in demo scene: a real doppelganger that folds plain COLMAP mapping."""

from __future__ import annotations

import shutil

import numpy as np
import pycolmap
import pytest

from xdg_filter.demo.build import (
    DemoScene,
    build_demo,
    neutralise_pairs,
    run_mapping,
    write_known_scores,
)
from xdg_filter.demo.fold import FoldReport, ModelFold, fold_report, similarity_from_poses
from xdg_filter.demo.scene import SceneOptions, make_scene
from xdg_filter.errors import UsageError


def _map_copy(demo: DemoScene, folder, neutralised: list[int]) -> FoldReport:
    database_path = folder / "database.db"
    shutil.copy(demo.database_path, database_path)
    neutralise_pairs(database_path, neutralised)
    return fold_report(run_mapping(database_path, demo.image_path, folder / "sparse"), demo)


@pytest.fixture(scope="module")
def plain_mapping(demo_scene, tmp_path_factory) -> FoldReport:
    return _map_copy(demo_scene, tmp_path_factory.mktemp("plain"), [])


@pytest.fixture(scope="module")
def neutralised_mapping(demo_scene, tmp_path_factory) -> FoldReport:
    folder = tmp_path_factory.mktemp("neutralised")
    return _map_copy(demo_scene, folder, demo_scene.doppelganger_pair_ids)


# Small images for the fast tests; the geometry is the same at any resolution.
SMALL = dict(width=240, height=180, focal_length=300.0, supersampling=1)


def test_same_seed_renders_identical_images():
    first, second = (
        make_scene(SceneOptions(seed=7, **SMALL)),
        make_scene(SceneOptions(seed=7, **SMALL)),
    )
    for index in (0, 6, 17):
        np.testing.assert_array_equal(
            first.render(first.cameras[index]), second.render(second.cameras[index])
        )


def test_another_seed_renders_other_textures():
    first, second = (
        make_scene(SceneOptions(seed=7, **SMALL)),
        make_scene(SceneOptions(seed=8, **SMALL)),
    )
    assert not np.array_equal(first.render(first.cameras[6]), second.render(second.cameras[6]))


def test_the_two_copies_look_the_same_from_the_same_relative_place():
    scene = make_scene(SceneOptions(**SMALL))
    camera = scene.cameras[6]  # looks at copy A
    shift = scene.copy_translation
    twin = type(camera)(
        "twin.png", camera.K, camera.R, camera.t - camera.R @ shift, camera.width, camera.height
    )
    image, twin_image = scene.render(camera), scene.render(twin)
    centre = (slice(60, 120), slice(80, 160))  # facade only; the context differs
    np.testing.assert_array_equal(image[centre], twin_image[centre])
    assert not np.array_equal(image, twin_image)


def test_similarity_from_poses_recovers_a_known_transform_from_collinear_centres():
    rng = np.random.default_rng(0)
    R_true = np.stack([np.linalg.qr(rng.standard_normal((3, 3)))[0] for _ in range(5)])
    R_true *= np.linalg.det(R_true)[:, None, None]  # proper rotations
    c_true = np.outer(np.linspace(-2, 2, 5), [1.0, 0.0, 0.0])  # all on one line
    rotation = np.linalg.qr(rng.standard_normal((3, 3)))[0]
    rotation *= np.linalg.det(rotation)
    scale, translation = 2.5, np.array([1.0, -2.0, 0.5])
    # c_true = scale * rotation @ c_est + translation, and R_est = R_true @ rotation.
    c_est = (c_true - translation) @ rotation / scale
    R_est = R_true @ rotation
    s, r, t = similarity_from_poses(R_est, c_est, R_true, c_true)
    assert s == pytest.approx(scale)
    np.testing.assert_allclose(r, rotation, atol=1e-9)
    np.testing.assert_allclose(t, translation, atol=1e-9)


def test_the_verdict_tells_a_repair_from_a_fold_taken_apart():
    def model(index, errors, copies, twin=0):
        return ModelFold(index, len(errors), copies, errors, twin, tolerance=0.6)

    right_a = model(0, {"a1": 0.01, "a2": 0.02}, {"A": 2})
    right_b = model(1, {"b1": 0.01, "b2": 0.03}, {"B": 2})
    folded = model(0, {"a1": 0.01, "b1": 5.9}, {"A": 1, "B": 1}, twin=1)
    off = model(0, {"a1": 0.01, "a2": 1.2}, {"A": 2})
    cases = {
        "correct": FoldReport([right_a], 2),
        "split": FoldReport([right_a, right_b], 4),  # every camera right, but two models
        "FOLDED": FoldReport([folded, right_b], 4),
        "misplaced": FoldReport([off], 2),
    }
    for verdict, report in cases.items():
        assert report.verdict == verdict
        assert report.summary().startswith(f"{verdict}: ")
        assert report.one_model == (verdict == "correct")
    assert cases["split"].correct  # every model right: what a repair alone does not mean
    # A second model of images the first already holds (pycolmap makes them) splits nothing.
    again = model(1, {"a2": 0.02}, {"A": 1})
    assert FoldReport([right_a, again], 2).verdict == "correct"
    assert FoldReport([right_a, right_b, again], 4).verdict == "split"
    assert not FoldReport([], 2).one_model and FoldReport([], 2).verdict == "no model"


@pytest.mark.slow
def test_build_demo_refuses_a_folder_with_anything_in_it(tmp_path):
    """The library call refuses as the command does (a second demo into the first one's folder
    raised FileExistsError), before it writes anything."""
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(UsageError, match="is not empty"):
        build_demo(tmp_path)
    assert [p.name for p in tmp_path.iterdir()] == ["notes.txt"]


def test_images_of_both_copies_are_rendered(demo_scene):
    copies = [image.copy for image in demo_scene.images.values()]
    assert copies.count("A") >= 8 and copies.count("B") >= 8


@pytest.mark.slow
def test_doppelganger_pairs_are_verified_with_at_least_15_inliers(demo_scene):
    doppelgangers = demo_scene.doppelganger_pairs
    assert len(doppelgangers) >= 50
    assert min(pair.num_inliers for pair in doppelgangers) >= 15
    for pair in doppelgangers:
        copies = {demo_scene.images[pair.name1].copy, demo_scene.images[pair.name2].copy}
        assert copies == {"A", "B"}, pair


@pytest.mark.slow
def test_pair_labels_are_clear_cut(demo_scene):
    ratios = np.array([pair.true_inlier_ratio for pair in demo_scene.pairs])
    assert ((ratios > 0.2) & (ratios < 0.8)).sum() <= 0.05 * len(ratios)


@pytest.mark.slow
def test_doppelganger_pairs_are_listed_by_pair_id_and_by_name(demo_scene):
    ids = {image.name: image.image_id for image in demo_scene.images.values()}
    by_names = [tuple(sorted((ids[a], ids[b]))) for a, b in demo_scene.doppelganger_image_pairs]
    from_ids = [pycolmap.pair_id_to_image_pair(p) for p in demo_scene.doppelganger_pair_ids]
    assert by_names == from_ids


@pytest.mark.slow
def test_known_scores_give_zero_to_doppelgangers_and_one_to_true_pairs(demo_scene, tmp_path):
    path = tmp_path / "scores.tsv"
    write_known_scores(demo_scene, path)
    header, *rows = [line.split("\t") for line in path.read_text().splitlines()]
    assert header == ["image1", "image2", "p_match"]
    scores = {(a, b): float(p) for a, b, p in rows}
    assert len(scores) == len(demo_scene.pairs)
    for pair in demo_scene.pairs:
        assert scores[pair.name1, pair.name2] == (0.0 if pair.is_doppelganger else 1.0)


@pytest.mark.slow
def test_plain_mapping_folds_copy_b_onto_copy_a(plain_mapping):
    assert plain_mapping.folded, plain_mapping.summary()
    folded = [model for model in plain_mapping.models if model.is_folded]
    assert sum(model.num_at_twin_place for model in folded) >= 5, plain_mapping.summary()


@pytest.mark.slow
def test_neutralising_the_doppelganger_pairs_gives_a_correct_reconstruction(
    neutralised_mapping,
):
    assert neutralised_mapping.correct, neutralised_mapping.summary()
    assert not neutralised_mapping.folded
    registered = sum(model.num_reg_images for model in neutralised_mapping.models)
    assert registered >= 20, neutralised_mapping.summary()
