"""The report in a real browser: headless Chromium loads it from file:// with no console
error and every picture decoded (skipped where no Chromium is installed)."""

from __future__ import annotations

import shutil

import pytest
from helpers.browser import find_chromium, render

from xdg_filter.colmap.mapping import copy_database
from xdg_filter.html_report import write_report
from xdg_filter.pipeline import FilterOptions, run
from xdg_filter.scorers import ScorerOptions, make_scorer

pytestmark = [
    pytest.mark.slow,  # a Chromium start and a full-page screenshot: 5-30 s on 2 cores
    pytest.mark.skipif(find_chromium() is None, reason="no chromium installed"),
]


def assert_loaded_cleanly(result) -> None:
    assert result.errors == []
    assert result.images, "the page shows pictures"
    broken = [image["src"] for image in result.images if not image["naturalWidth"]]
    assert broken == []
    assert result.png.startswith(b"\x89PNG")


def test_the_report_of_a_run_loads_offline_with_every_picture(synthetic, scores_file, tmp_path):
    scorer = make_scorer("file", ScorerOptions(scores=(scores_file,)))
    report = run(FilterOptions(database=synthetic.database, progress=False), scorer)
    written = write_report(report, None, tmp_path / "report")
    result = render(written.index.as_uri())
    assert_loaded_cleanly(result)
    assert result.title == "xdg-filter: database.db"
    (tmp_path / "screenshot.png").write_bytes(result.png)

    # The check itself: a missing picture is seen as an error and as an empty image.
    (tmp_path / "report" / "pairs" / f"{report.removed[0].pair_id}.jpg").unlink()
    broken = render(written.index.as_uri())
    assert any("ERR_FILE_NOT_FOUND" in error for error in broken.errors)
    assert any(not image["naturalWidth"] for image in broken.images)


def test_the_demo_scenes_report_with_both_models_loads_from_a_copied_folder(demo_scene, tmp_path):
    database = tmp_path / "database.db"
    copy_database(demo_scene.database_path, database)
    options = FilterOptions(
        database=database,
        images=demo_scene.image_path,
        then_map=True,
        compare=True,
        num_threads=2,
        progress=False,
    )
    report = run(options, make_scorer("geometric", ScorerOptions()))
    write_report(report, demo_scene.image_path, tmp_path / "report")
    moved = shutil.copytree(tmp_path / "report", tmp_path / "elsewhere" / "copy")
    result = render((moved / "index.html").as_uri())
    assert_loaded_cleanly(result)
    sources = {image["src"] for image in result.images}
    assert {"graph-before.png", "graph-after.png", "graph-model.png"} <= sources
    assert "model-filtered-0.png" in sources and "model-unfiltered-0.png" in sources
    (tmp_path / "screenshot.png").write_bytes(result.png)
