"""The options of the two evaluation programs (examples/evaluate_dev_scenes.py and
examples/evaluate_real_scenes.py) that change the conflict scorer's settings: a setting that is
not one, has no value or is out of range, and ``--vary`` without ``--sensitivity``, are usage
errors (exit 2) before any scene is rendered, matched or mapped."""

from __future__ import annotations

import argparse

import pytest
from helpers.examples import load_example


@pytest.fixture(scope="module")
def dev():
    return load_example("evaluate_dev_scenes")


@pytest.fixture(scope="module")
def real():
    return load_example("evaluate_real_scenes")


def test_conflict_settings_are_read_as_python_literals_or_words(dev):
    parser = argparse.ArgumentParser()
    texts = ["break_inliers=None", "break_share=0.2", "max_rounds=3", "verify_splits=all"]
    assert dev.conflict_settings(parser, texts) == {
        "break_inliers": None,
        "break_share": 0.2,
        "max_rounds": 3,
        "verify_splits": "all",
    }
    assert dev.conflict_settings(parser, []) == {}


WRONG_SETTINGS = [
    ("no_such_setting=1", "NAME=VALUE of a ConflictScorer setting"),
    ("break_share=", "NAME=VALUE of a ConflictScorer setting"),
    ("break_share", "NAME=VALUE of a ConflictScorer setting"),
    ("break_share=2", "break_share must be in (0, 1)"),
    ("break_inliers=0", "break_inliers must be >= 1"),
]


@pytest.mark.parametrize(("text", "message"), WRONG_SETTINGS)
def test_a_wrong_conflict_setting_is_a_usage_error_before_any_scene(
    dev, real, tmp_path, capsys, text, message
):
    cache = tmp_path / "cache"
    with pytest.raises(SystemExit) as stop:
        dev.main(["--scene", "street", "--seed", "0", "--cache", str(cache), "--conflict-setting",
                  text])  # fmt: skip
    assert stop.value.code == 2 and message in capsys.readouterr().err
    scene = tmp_path / "scene"
    (scene / "images").mkdir(parents=True)
    with pytest.raises(SystemExit) as stop:
        real.main([str(scene), "--cache", str(cache), "--conflict-setting", text])
    assert stop.value.code == 2 and message in capsys.readouterr().err
    assert not cache.exists()  # nothing rendered, extracted or matched


def test_vary_is_only_read_with_sensitivity_and_only_for_a_setting_of_its_table(
    dev, tmp_path, capsys
):
    cache = tmp_path / "cache"
    with pytest.raises(SystemExit) as stop:
        dev.main(["--scene", "street", "--cache", str(cache), "--vary", "break_share"])
    assert stop.value.code == 2 and "--vary: only with --sensitivity" in capsys.readouterr().err
    with pytest.raises(SystemExit) as stop:
        dev.main(["--sensitivity", "--cache", str(cache), "--vary", "no_such_setting"])
    assert stop.value.code == 2 and "invalid choice" in capsys.readouterr().err
    assert not cache.exists()
    assert {"break_inliers", "break_share"} <= set(dev.SENSITIVITY)


def test_the_grid_varies_each_setting_away_from_its_base_and_every_cell_builds_a_scorer(dev):
    """sensitivity_cells: each value but the base's, one setting at a time; a rule switched
    off for the whole grid (``--conflict-setting repair_breaks=False``, as session 24's grid
    was run) gets its "on" cell and every other cell keeps it off."""
    cells = dict(dev.sensitivity_cells({}))
    assert "min_conflict=0.2" in cells and "min_conflict=0.4" not in cells
    assert cells["repair_breaks=False"] == {"repair_breaks": False}
    assert cells["seam_share=0.35"] == {"seam_share": 0.35}
    assert cells["break_inliers=None"] == {"break_inliers": None}
    assert len(cells) == sum(len(values) - 1 for values in dev.SENSITIVITY.values())
    off = dict(dev.sensitivity_cells({"repair_breaks": False}))
    assert off["repair_breaks=True"] == {"repair_breaks": True}
    assert "repair_breaks=False" not in off and len(off) == len(cells)
    assert all(
        settings["repair_breaks"] is False
        for label, settings in off.items()
        if not label.startswith("repair_breaks=")
    )
    for settings in (*cells.values(), *off.values()):
        dev.ConflictScorer(**settings)  # a value out of range raises here
    assert [label for label, _ in dev.sensitivity_cells({}, ["seam_share"])] == [
        "seam_share=0.35",
        "seam_share=0.85",
    ]


@pytest.mark.slow
def test_the_scene_rows_count_the_breaks_the_conflict_scorers_last_model_leaves(
    dev, demo_scene, tmp_path
):
    """``evaluate_dev_scenes.scene_rows`` prints, for the conflict scorer only, how many
    breaks its last model leaves (step 9's warning): none on the demo street it repairs; the
    unfiltered and geometric rows have no such column. Where step 10 ran, how many stretches
    it mapped again, the pairs cut by the one taken and how much more than the model before
    it carries, against step 10's margin (none taken: the most any attempt carries more),
    for each of its rounds."""
    from xdg_filter.scorers.conflict import ConflictScorer
    from xdg_filter.scorers.geometric import GeometricScorer

    class Repaired(ConflictScorer):
        """As if step 10 had mapped two stretches again in each of ``taken``'s rounds and
        taken the one it says in each."""

        def __init__(self, *taken):
            super().__init__()
            self.taken = taken

        def score(self, inputs):
            scores = super().score(inputs)
            attempt = {"pairs_cut": 7, "breaks_left": 0, "models": 1, "registered": 24}
            attempts = [attempt | {"carried": 1020.0}, attempt | {"carried": 1104.6}]
            self.details["break_repair"] = {
                "margin": 70.0,
                "rounds": [
                    {"carried_before": 1000.0, "attempts": attempts, "taken": taken}
                    for taken in self.taken
                ],
            }
            return scores

    scorers = (GeometricScorer(), ConflictScorer(), Repaired(1), Repaired(None), Repaired(1, 0))
    rows = dev.scene_rows(demo_scene, tmp_path, scorers)
    assert [row["run"] for row in rows] == ["unfiltered", "geometric"] + ["conflict"] * 4
    assert "breaks left" not in rows[0] and "breaks left" not in rows[1]
    assert rows[2]["breaks left"] == 0 and rows[2]["verdict"] == "correct"
    assert "step 10" not in rows[2]  # no break: step 10 never ran
    # The demo street's 24 photos are named in the order they were taken: trusted ("no" not).
    assert rows[2]["order"] == "23/23" and "order" not in rows[0] and "order" not in rows[1]
    assert rows[3]["step 10"] == "2 tried, 7 cut, +105 carried (margin 70)"
    assert rows[4]["step 10"] == "2 tried, none taken, the most +105 carried (margin 70)"
    assert rows[5]["step 10"] == (
        "2 tried, 7 cut, +105 carried | 2 tried, 7 cut, +20 carried (margin 70)"
    )


def test_shuffled_names_give_each_image_anothers_name_with_its_truth_and_its_picture(
    dev, demo_scene, tmp_path
):
    """``evaluate_dev_scenes.shuffle_names`` (``--shuffle-names SEED``): in a copy of the
    scene's database every image has another image's name (a permutation, the same for the
    same seed), the link under its new name is its own rendered picture, its truth moved with
    it, a pair's names are its images' new names; ids, pairs and the cached database are
    untouched."""
    import hashlib
    import sqlite3

    digest = hashlib.sha256(demo_scene.database_path.read_bytes()).hexdigest()
    scene = dev.shuffle_names(demo_scene, 3, tmp_path)

    def names(database):
        with sqlite3.connect(f"{database.resolve().as_uri()}?mode=ro", uri=True) as con:
            return dict(con.execute("SELECT image_id, name FROM images").fetchall())

    before, after = names(demo_scene.database_path), names(scene.database_path)
    assert sorted(before) == sorted(after) and sorted(before.values()) == sorted(after.values())
    assert sum(before[i] != after[i] for i in before) >= len(before) // 2  # mostly moved
    for image_id, name in after.items():
        old = before[image_id]
        assert scene.images[name] == demo_scene.images[old]
        assert (scene.image_path / name).read_bytes() == (demo_scene.image_path / old).read_bytes()
    assert [p.pair_id for p in scene.pairs] == [p.pair_id for p in demo_scene.pairs]
    moved = {before[i]: after[i] for i in before}
    assert all(
        (p.name1, p.name2) == (moved[q.name1], moved[q.name2])
        for p, q in zip(scene.pairs, demo_scene.pairs, strict=True)
    )
    assert names(dev.shuffle_names(demo_scene, 3, tmp_path).database_path) == after
    assert hashlib.sha256(demo_scene.database_path.read_bytes()).hexdigest() == digest


def test_shuffled_names_refuse_a_scene_whose_database_names_an_image_without_truth(
    dev, demo_scene, tmp_path
):
    """``--shuffle-names`` on a scene whose database holds an image its truth does not know
    (a stale cache, a database from elsewhere) stops with the image's name and writes no
    links, rather than renaming it to nothing."""
    import dataclasses

    missing = sorted(demo_scene.images)[3]
    scene = dataclasses.replace(
        demo_scene, images={n: t for n, t in demo_scene.images.items() if n != missing}
    )
    with pytest.raises(SystemExit, match=f"no truth for {missing}"):
        dev.shuffle_names(scene, 1, tmp_path)
    assert not list(tmp_path.rglob("images"))


def test_finer_detail_is_a_variant_of_the_tabletop_kinds_only(dev, tmp_path, capsys):
    """``--fine-detail K``: the tabletop kinds rendered with K finer octaves of texture and
    SIFT's 8192 features (COLMAP's default), cached under their own name; the street has no
    such variant, and K past 3 or below 0 is a usage error before anything is rendered."""
    variant = dev.Variant(image_scale=3.0, fine_detail=2)
    assert variant.name("duplicates", 4) == "duplicates_4_scale3_fine2"
    options = variant.options("duplicates", 4)
    assert (options.fine_detail, options.max_features, options.width) == (2, 8192, 1200)
    assert dev.Variant().options("duplicates", 4).max_features == 4096
    assert variant.name("street", 4) == "street_4_scale3"
    cache = tmp_path / "cache"
    for argv, message in (
        (["--scene", "street", "--fine-detail", "1"], "only the tabletop kinds"),
        (["--scene", "turntable", "--fine-detail", "4"], "--fine-detail: from 0 to 3"),
        (["--scene", "turntable", "--fine-detail", "-1"], "--fine-detail: from 0 to 3"),
    ):
        with pytest.raises(SystemExit) as stop:
            dev.main([*argv, "--cache", str(cache)])
        assert stop.value.code == 2 and message in capsys.readouterr().err
    assert not cache.exists()
