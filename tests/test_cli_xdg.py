"""The filter command with the XDG scorer on the demo scene: image failures as a user meets them."""

from __future__ import annotations

import shutil

import pytest
from helpers.clirun import xdg, xdg_json
from helpers.synthetic import file_hash

from xdg_filter.errors import ExitCode

RESOLUTION = 56


@pytest.fixture
def scene(demo_scene, scene_copy, tmp_path):
    """A private copy of the demo database and images."""
    images = tmp_path / "images"
    shutil.copytree(demo_scene.image_path, images)
    return scene_copy, images


def run(scene, weights, *args):
    database, images = scene
    return xdg_json(
        database, "--images", images, "--scorer", "xdg", "--weights", weights,
        "--resolution", RESOLUTION, "--no-score-cache", *args,
    )  # fmt: skip


def test_a_missing_image_stops_the_run_naming_it_and_nothing_is_edited(scene, small_weights):
    database, images = scene
    (images / "street_05.png").unlink()
    before = file_hash(database)
    code, _ = run(scene, small_weights)
    assert code == ExitCode.IMAGES
    assert file_hash(database) == before
    result = xdg(database, "--images", images, "--scorer", "xdg", "--weights", small_weights,
                 "--resolution", RESOLUTION, "--no-score-cache")  # fmt: skip
    assert "street_05.png" in result.stderr


def test_skip_unreadable_keeps_and_lists_the_pairs_of_a_broken_image(scene, small_weights):
    database, images = scene
    (images / "street_05.png").write_bytes(b"\x89PNG broken")
    code, out = run(scene, small_weights, "--skip-unreadable", "--dry-run")
    assert code == 0
    unscored = out["unscored"]
    assert unscored and all("street_05.png" in (u["image1"], u["image2"]) for u in unscored)
    assert all("street_05.png" in u["reason"] for u in unscored)
    assert out["pairs"]["unscored"] == len(unscored)
    assert out["pairs"]["scored"] + len(unscored) == out["pairs"]["candidates"]
    removed = {(r["image1"], r["image2"]) for r in out["removed"]}
    assert not removed & {(u["image1"], u["image2"]) for u in unscored}


def test_the_xdg_scorer_needs_the_image_folder(scene, small_weights):
    database, _ = scene
    result = xdg(
        database, "--scorer", "xdg", "--weights", small_weights, "--resolution", RESOLUTION
    )
    assert result.exit_code == ExitCode.IMAGES and "--images" in result.stderr


def test_missing_weights_for_the_xdg_scorer_is_the_weights_exit_code(scene, tmp_path):
    database, images = scene
    result = xdg(database, "--images", images, "--scorer", "xdg", "--weights", tmp_path / "no.pth")
    assert result.exit_code == ExitCode.WEIGHTS and "no.pth" in result.stderr
