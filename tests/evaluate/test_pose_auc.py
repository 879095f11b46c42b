"""Pose AUC against synthetic ground truth with known perturbations, and its error paths.

The ground truth has 6 images, so 15 pairs; each expected AUC below is worked out by hand
from the standard pose_auc formula.
"""

from pathlib import Path

import numpy as np
import pycolmap
import pytest

from xdg_filter.evaluate import (
    EvaluationError,
    evaluate_model,
    evaluate_reconstructions,
    pair_errors,
    pose_auc,
    read_models,
)

THRESHOLDS = (3.0, 5.0, 10.0, 30.0)


@pytest.fixture
def gt():
    pycolmap.set_random_seed(0)
    options = pycolmap.SyntheticDatasetOptions(
        num_rigs=1, num_cameras_per_rig=1, num_frames_per_rig=6, num_points3D=50
    )
    return pycolmap.synthesize_dataset(options)


def copy(rec):
    return pycolmap.Reconstruction(rec)


def rotate_camera_in_place(rec, image_id, degrees, axis=(0.3, -0.5, 0.8)):
    """Turn one camera by ``degrees`` about its own centre."""
    axis = np.asarray(axis) / np.linalg.norm(axis)
    turn = pycolmap.Rotation3d(axis * np.radians(degrees))
    pose = rec.image(image_id).cam_from_world()
    frame = rec.frame(rec.image(image_id).frame_id)  # trivial rig: rig_from_world is the pose
    frame.rig_from_world = pycolmap.Rigid3d(turn * pose.rotation, turn * pose.translation)


def keep_only(rec, image_ids):
    for image_id in list(rec.images):
        if image_id not in image_ids:
            rec.deregister_frame(rec.image(image_id).frame_id)
    return rec


def write(rec, folder, text=False):
    folder.mkdir(parents=True, exist_ok=True)
    (rec.write_text if text else rec.write_binary)(str(folder))
    return folder


def auc_of(gt, *models):
    return evaluate_reconstructions(gt, [(str(k), m) for k, m in enumerate(models)], THRESHOLDS)


def test_pose_auc_follows_the_standard_formula():
    # Sorted errors 1, 2, 4, inf; recall 1/4 .. 1; curve (0,0) (1,.25) (2,.5) cut at (3,.5):
    # area .125 + .375 + .5 = 1, divided by 3.
    assert pose_auc([4.0, np.inf, 1.0, 2.0], [3.0]) == pytest.approx([1 / 3])
    assert pose_auc([np.inf, np.inf], [3.0, 30.0]) == [0.0, 0.0]


def test_an_identical_model_scores_100_at_every_threshold(gt, tmp_path):
    write(gt, tmp_path / "sparse" / "0")
    result = evaluate_model(write(gt, tmp_path / "gt"), tmp_path / "sparse")
    assert result.auc == pytest.approx({3.0: 100.0, 5.0: 100.0, 10.0: 100.0, 30.0: 100.0})
    assert (result.images_total, result.registered, result.num_pairs) == (6, 6, 15)
    assert result.failed_pairs == 0


def test_one_camera_turned_by_4_degrees_gives_the_hand_computed_auc(gt):
    model = copy(gt)
    rotate_camera_in_place(model, 3, 4.0)
    errors = np.sort(pair_errors(gt, [model]))
    # The 5 pairs with image 3 have rotation error 4 and a translation error below it.
    np.testing.assert_allclose(errors, [0.0] * 10 + [4.0] * 5, atol=1e-9)
    # t < 4: recall 10/15 held from 0 to t.  t >= 4: trapezoid 0..4 from 10/15 to 11/15,
    # i.e. 4 * (21/30) = 2.8, then recall 1 from 4 to t.
    expected = {3.0: 100 * 10 / 15, 5.0: 100 * 3.8 / 5, 10.0: 100 * 8.8 / 10, 30.0: 100 * 28.8 / 30}
    assert auc_of(gt, model).auc == pytest.approx(expected)


def test_a_similarity_transformed_model_still_scores_100(gt):
    model = copy(gt)
    rotation = pycolmap.Rotation3d(np.array([0.4, -1.1, 0.7]))
    model.transform(pycolmap.Sim3d(3.7, rotation, np.array([10.0, -4.0, 2.5])))
    assert model.image(1).cam_from_world().translation != pytest.approx(
        gt.image(1).cam_from_world().translation
    )
    assert auc_of(gt, model).auc == pytest.approx({t: 100.0 for t in THRESHOLDS})


def test_pairs_across_two_models_fail(gt, tmp_path):
    write(keep_only(copy(gt), {1, 2, 3}), tmp_path / "sparse" / "0")
    write(keep_only(copy(gt), {4, 5, 6}), tmp_path / "sparse" / "1")
    result = evaluate_model(write(gt, tmp_path / "gt", text=True), tmp_path / "sparse")
    # 3 + 3 pairs inside a model are exact, the 9 cross pairs fail: recall 6/15 everywhere.
    assert result.auc == pytest.approx({t: 40.0 for t in THRESHOLDS})
    assert result.failed_pairs == 9
    assert [m.registered for m in result.models] == [3, 3]
    assert [m.path for m in result.models] == [
        str(tmp_path / "sparse" / "0"),
        str(tmp_path / "sparse" / "1"),
    ]
    assert result.registered == 6


def test_an_image_missing_from_every_model_fails_all_its_pairs(gt):
    result = auc_of(gt, keep_only(copy(gt), {1, 2, 3, 4, 5}))
    assert result.auc == pytest.approx({t: 100 * 10 / 15 for t in THRESHOLDS})
    assert (result.registered, result.images_total, result.failed_pairs) == (5, 6, 5)


def test_images_in_several_models_are_scored_in_the_larger_model(gt):
    small = copy(gt)
    rotate_camera_in_place(small, 1, 50.0)
    small = keep_only(small, {1, 2})
    # Pair (1, 2) is in both; the 6-image model, which has it right, is the one used.
    assert auc_of(gt, small, copy(gt)).auc[3.0] == pytest.approx(100.0)
    assert auc_of(gt, small).auc[30.0] == pytest.approx(0.0)  # the 50 degree pair alone


def test_model_images_unknown_to_the_ground_truth_are_ignored_and_counted(gt):
    model = copy(gt)
    model.image(6).name = "not_in_gt.png"
    result = auc_of(gt, model)
    assert result.unknown_images == 1
    assert result.models[0].registered == 6 and result.models[0].registered_in_gt == 5
    assert result.failed_pairs == 5  # the GT image renamed away is unregistered


def test_a_model_sharing_no_image_name_with_the_ground_truth_is_an_error(gt):
    model = copy(gt)
    for image in model.images.values():
        image.name = "other_" + image.name
    with pytest.raises(EvaluationError, match="no image of the model"):
        auc_of(gt, model)


def test_text_ground_truth_and_binary_model_both_read(gt, tmp_path):
    result = evaluate_model(write(gt, tmp_path / "gt", text=True), write(gt, tmp_path / "model"))
    assert (tmp_path / "gt" / "images.txt").is_file()
    assert (tmp_path / "model" / "images.bin").is_file()
    assert result.auc == pytest.approx({t: 100.0 for t in THRESHOLDS})


def test_a_folder_that_holds_no_model_is_an_error(tmp_path):
    with pytest.raises(EvaluationError, match="neither a COLMAP model"):
        read_models(tmp_path)
    with pytest.raises(EvaluationError, match="is not a folder"):
        read_models(tmp_path / "missing")


def test_a_broken_model_file_is_an_error_naming_the_folder(tmp_path):
    (tmp_path / "images.txt").write_text("garbage\n")
    with pytest.raises(EvaluationError, match="cannot read the COLMAP model"):
        read_models(tmp_path)


def test_a_folder_named_with_a_digit_that_is_not_ascii_is_not_a_model_number(gt, tmp_path):
    """'²'.isdigit() is true and int('²') a ValueError: such a folder beside the numbered
    models (here one holding a real model) is passed over, not a traceback."""
    write(gt, tmp_path / "0")
    write(gt, tmp_path / "\u00b2")
    assert [Path(path).name for path, _ in read_models(tmp_path)] == ["0"]


def test_a_ground_truth_of_several_models_is_an_error(gt, tmp_path):
    write(gt, tmp_path / "0")
    write(gt, tmp_path / "1")
    with pytest.raises(EvaluationError, match="ground truth must be one model"):
        evaluate_model(tmp_path, tmp_path)


def test_a_ground_truth_with_fewer_than_two_posed_images_is_an_error(gt):
    with pytest.raises(EvaluationError, match="no pairs to score"):
        auc_of(keep_only(copy(gt), {1}), gt)


def test_json_has_the_issue_keys(gt):
    payload = auc_of(gt, copy(gt)).to_json()
    assert set(payload["auc"]) == {"3", "5", "10", "30"}
    assert payload["registered"] == 6 and payload["images_total"] == 6
    assert payload["models"] == [{"path": "0", "registered": 6, "registered_in_gt": 6}]


def test_pair_errors_agree_with_a_pair_by_pair_computation_on_pycolmap_poses(gt):
    rng = np.random.default_rng(0)
    model = copy(gt)
    for image_id in model.images:
        rotate_camera_in_place(model, image_id, rng.uniform(0, 20), rng.normal(size=3))
        frame = model.frame(model.image(image_id).frame_id)
        pose = frame.rig_from_world
        frame.rig_from_world = pycolmap.Rigid3d(
            pose.rotation, pose.translation + rng.normal(size=3)
        )
    names = sorted(image.name for image in gt.images.values())
    expected = []
    for a in range(len(names)):
        for b in range(a + 1, len(names)):
            rel = []
            for rec in (gt, model):
                i, j = (rec.find_image_with_name(n).cam_from_world() for n in (names[a], names[b]))
                rel.append(j * i.inverse())
            cos_r = (np.trace(rel[0].rotation.matrix().T @ rel[1].rotation.matrix()) - 1) / 2
            t0, t1 = rel[0].translation, rel[1].translation
            cos_t = t0 @ t1 / np.linalg.norm(t0) / np.linalg.norm(t1)
            expected.append(np.degrees(max(np.arccos(np.clip(cos_r, -1, 1)), np.arccos(cos_t))))
    np.testing.assert_allclose(pair_errors(gt, [model]), expected, atol=1e-6)
