"""`xdg-filter demo`: the whole job on the built-in scene, as the README's first command runs it."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import pytest
from helpers.clirun import xdg_process


@pytest.mark.slow
def test_demo_command_folds_without_filtering_and_repairs_with_it(tmp_path):
    result = xdg_process("demo", "--folder", tmp_path / "demo", "--json", timeout=600)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["scorer"] == "conflict"  # the weight-free default, not the known answer
    assert report["pairs"]["removed"] > 0
    assert [m["registered"] for m in report["mapping"]["models"]] == [24]
    assert "unfiltered mapping: FOLDED" in result.stderr
    assert "filtered mapping:   correct" in result.stderr
    assert "demo: repaired" in result.stderr
    # The user's undo works on the demo database too.
    database = tmp_path / "demo" / "database.db"
    assert xdg_process(database, "--undo", "-q").returncode == 0


@pytest.mark.slow
def test_demo_with_the_known_answer_uses_the_renderers_ground_truth(tmp_path):
    result = xdg_process(
        "demo", "--folder", tmp_path / "demo", "--known-answer", "--json", timeout=600
    )
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["scorer"] == "file"
    assert "the generator's known answer" in result.stderr  # the summary names the source
    # Every doppelganger pair that COLMAP verified is removed, and nothing else. Which pairs pass
    # verification depends on SIFT and RANSAC on the machine at hand, so the count is read from
    # the scene's own known answer and database, never written here as a number.
    doppelgangers = _known_doppelgangers(tmp_path / "demo" / "known_scores.tsv")
    removed = {frozenset((r["image1"], r["image2"])) for r in report["removed"]}
    assert removed and removed <= doppelgangers
    still_verified = _verified_pairs(tmp_path / "demo" / "database.db", report["min_inliers"])
    assert not still_verified & doppelgangers
    assert "demo: repaired" in result.stderr


def _known_doppelgangers(scores: Path) -> set[frozenset[str]]:
    rows = [line.split("\t") for line in scores.read_text().splitlines()[1:]]
    return {frozenset((a, b)) for a, b, p in rows if float(p) == 0.0}


def _verified_pairs(database: Path, min_inliers: int) -> set[frozenset[str]]:
    with sqlite3.connect(f"file:{database}?mode=ro", uri=True) as db:
        names = dict(db.execute("SELECT image_id, name FROM images"))
        pair_ids = [
            pair_id
            for (pair_id,) in db.execute(
                "SELECT pair_id FROM two_view_geometries WHERE rows >= ?", (min_inliers,)
            )
        ]
    # COLMAP's pair_id: image_id1 * 2147483647 + image_id2 with image_id1 < image_id2.
    return {frozenset((names[k // 2147483647], names[k % 2147483647])) for k in pair_ids}


def test_a_demo_left_folded_says_whether_that_is_a_known_limit_or_a_bug():
    """Only the weight-free scorer on a scene that folded has known limits (the plain-table
    symmetric box, some duplicated boxes); the known answer failing, or a scene that did not
    fold unfiltered, is a bug to report."""
    from xdg_filter.cli_extras import not_repaired_hint

    assert "known limit on some seeds" in not_repaired_hint("symmetric", False, True)
    assert "known limit on some seeds" in not_repaired_hint("duplicates", False, True)
    for scene, known, folded in [
        ("street", False, True),
        ("turntable", False, True),
        ("symmetric", True, True),
        ("duplicates", True, True),
        ("symmetric", False, False),
    ]:
        assert not_repaired_hint(scene, known, folded) == "please report this"
