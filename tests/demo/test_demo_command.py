"""`xdg-filter demo`: the whole job on the built-in scene, as the README's first command runs it."""

from __future__ import annotations

import json

import pytest
from helpers.clirun import xdg_process


@pytest.mark.slow
def test_demo_command_folds_without_filtering_and_repairs_with_it(tmp_path):
    result = xdg_process("demo", "--folder", tmp_path / "demo", "--json", timeout=600)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["scorer"] == "geometric"  # the weight-free default, not the known answer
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
    assert report["pairs"]["removed"] == 101  # every doppelganger pair of seed 0, nothing else
    assert "demo: repaired" in result.stderr
