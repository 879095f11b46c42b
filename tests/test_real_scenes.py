"""The weight-free scorers on the real development photos of ../shared/data (skipped without it).

SIFT extraction and matching are cached in ~/.cache/xdg-filter/eval/ (the evaluation program's
cache), so only a fresh machine pays for them (a few minutes on 2 cores).
"""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers.examples import load_example

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def scene_or_skip(name: str) -> Path:
    scene = DATA / name
    if not (scene / "images").is_dir():
        pytest.skip(f"real photos not available: {scene} is absent")
    return scene


@pytest.fixture(scope="module")
def program():
    return load_example("evaluate_real_scenes")


def evaluate(program, name: str, tmp_path, scorers=("geometric",)) -> dict[str, dict]:
    scene = scene_or_skip(name)
    database = program.cached_database(scene, program.DEFAULT_CACHE, 1600, 8192)
    rows = program.evaluate_scene(scene, database, tmp_path, threshold=None, scorers=scorers)
    return {row["run"]: row for row in rows}


@pytest.mark.slow
def test_the_street_folds_unfiltered_and_the_geometric_scorer_unfolds_it(program, tmp_path):
    rows = evaluate(program, "street", tmp_path)
    misplaced, photos = map(int, rows["unfiltered"]["misplaced"].split("/"))
    assert misplaced > photos // 3  # the two halves of the street lie on top of each other
    misplaced, photos = map(int, rows["geometric"]["misplaced"].split("/"))
    assert misplaced == 0 and photos == 19


@pytest.mark.slow
def test_the_fountain_control_loses_no_image_and_no_accuracy(program, tmp_path):
    rows = evaluate(program, "fountain_p11", tmp_path, scorers=("geometric", "conflict"))
    for scorer in ("geometric", "conflict"):  # both weight-free scorers leave a control alone
        assert rows[scorer]["registered"] == rows["unfiltered"]["registered"] == "11"
        for t in ("3", "5", "10", "30"):
            assert float(rows[scorer][f"AUC@{t}"]) >= float(rows["unfiltered"][f"AUC@{t}"]) - 1.0
