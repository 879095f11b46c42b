"""The HTML report: what it shows, where it reads from, what it refuses to overwrite."""

from __future__ import annotations

import json
import re
import sqlite3
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers.clirun import xdg, xdg_process
from helpers.synthetic import file_hash, row_hashes

from xdg_filter.colmap.database import ColmapDatabase
from xdg_filter.colmap.mapping import copy_database
from xdg_filter.engine.score_store import store_path_for
from xdg_filter.html_report import rebuild_report, report_dir_problem, write_report
from xdg_filter.html_report.sources import PreEditGeometries
from xdg_filter.image_files import read_image, write_image
from xdg_filter.pipeline import FilterOptions, run
from xdg_filter.scorers import ScorerOptions, make_scorer


def filter_run(database: Path, scores: Path, **options):
    scorer = make_scorer("file", ScorerOptions(scores=(scores,)))
    return run(FilterOptions(database=database, progress=False, **options), scorer)


def linked_files(page: Path) -> list[str]:
    text = page.read_text(encoding="utf-8")
    return re.findall(r'(?:src|href)="([^"#][^"]*)"', text)


def test_every_link_of_every_page_is_a_relative_file_in_the_report_folder(
    synthetic, scores_file, tmp_path
):
    report = filter_run(synthetic.database, scores_file)
    written = write_report(report, None, tmp_path / "report", page_size=3)
    pages = sorted((tmp_path / "report").glob("*.html"))
    assert [p.name for p in pages] == ["index.html", "removed-2.html", "removed-list.html"]
    for page in pages:
        links = linked_files(page)
        assert links, f"{page.name} links somewhere"
        for link in links:
            assert "://" not in link and not link.startswith("/"), link
            assert (tmp_path / "report" / link).is_file(), link
    assert 'href="removed-2.html"' in written.index.read_text(encoding="utf-8")


def test_every_removed_pair_is_drawn_lowest_p_first_with_its_pair_id(
    synthetic, scores_file, tmp_path
):
    report = filter_run(synthetic.database, scores_file)
    written = write_report(report, None, tmp_path / "report")
    html = written.index.read_text(encoding="utf-8")
    assert len(report.removed) == 4
    for pair in report.removed:
        assert f"pairs/{pair.pair_id}.jpg" in html
        assert f"{pair.pair_id}</span>" in html
        assert (tmp_path / "report" / "pairs" / f"{pair.pair_id}.jpg").is_file()
    shown = [int(k) for k in re.findall(r'src="pairs/(\d+)\.jpg"', html)]
    p = [report.p_match[k] for k in shown[:4]]
    assert p == sorted(p)


def test_the_removed_pairs_inliers_come_from_the_undo_log_after_the_edit(
    synthetic, scores_file, tmp_path
):
    before = tmp_path / "before.db"
    copy_database(synthetic.database, before)
    report = filter_run(synthetic.database, scores_file)
    ids = [p.pair_id for p in report.removed]
    after = PreEditGeometries(report.database, report.edit.undo_log, report.edit.run_id)
    with ColmapDatabase.open(before, writable=False) as db:
        original = {r.pair_id: r.inlier_matches for r in db.iter_two_view_geometries(ids)}
    recovered = after.inlier_matches(ids)
    for pair_id in ids:
        assert len(recovered[pair_id]) > 0
        np.testing.assert_array_equal(recovered[pair_id], original[pair_id])


def test_report_json_beside_the_page_is_the_runs_json_report(synthetic, scores_file, tmp_path):
    report = filter_run(synthetic.database, scores_file)
    write_report(report, None, tmp_path / "report")
    written = json.loads((tmp_path / "report" / "report.json").read_text(encoding="utf-8"))
    assert written == json.loads(json.dumps(report.to_json()))


def test_writing_the_report_of_a_dry_run_leaves_the_database_byte_identical(
    synthetic, scores_file, tmp_path
):
    digest = file_hash(synthetic.database)
    report = filter_run(synthetic.database, scores_file, dry_run=True)
    write_report(report, None, tmp_path / "report")
    assert file_hash(synthetic.database) == digest
    side = [p.name for p in synthetic.database.parent.iterdir() if p.name != "database.db"]
    assert side == []


def test_past_the_cap_an_even_sample_is_drawn_and_the_page_says_so(
    synthetic, scores_file, tmp_path
):
    report = filter_run(synthetic.database, scores_file)
    written = write_report(report, None, tmp_path / "report", max_pictured=2)
    html = written.index.read_text(encoding="utf-8")
    assert "4 pairs were removed: 2 of them are drawn" in html
    assert len(list((tmp_path / "report" / "pairs").glob("*.jpg"))) == written.pictured
    listed = (tmp_path / "report" / "removed-list.html").read_text(encoding="utf-8")
    for pair in report.removed:
        assert str(pair.pair_id) in listed


def images_for(database: Path, folder: Path) -> Path:
    """Random-texture PNGs of the camera's size for every image of ``database``."""
    folder.mkdir()
    rng = np.random.default_rng(0)
    with ColmapDatabase.open(database, writable=False) as db:
        cameras, of_image = db.read_cameras(), db.image_cameras()
        for image_id, name in db.image_names().items():
            camera = cameras[of_image[image_id]]
            noise = rng.integers(0, 255, (camera.height // 16, camera.width // 16, 3), np.uint8)
            big = cv2.resize(noise, (camera.width, camera.height), interpolation=cv2.INTER_LINEAR)
            assert write_image(folder / name, big)
    return folder


def test_thumbnails_are_at_most_640_pixels_and_made_once_per_image_content(
    synthetic, scores_file, tmp_path
):
    images = images_for(synthetic.database, tmp_path / "images")
    report = filter_run(synthetic.database, scores_file, images=images)
    first = write_report(report, images, tmp_path / "report")
    thumbs = list((tmp_path / "report" / "thumbs").iterdir())
    assert first.thumbnails_made == len(thumbs) > 0  # one per image, however many pairs
    for thumb in thumbs:
        assert max(cv2.imread(str(thumb)).shape[:2]) <= 640
    again = write_report(report, images, tmp_path / "report")
    assert again.thumbnails_made == 0 and again.thumbnails_reused == first.thumbnails_made


def test_an_image_past_pillows_pixel_limit_gets_its_thumbnail(tmp_path, monkeypatch):
    """Session 19's audit: a 20000 x 20000 PNG (small on disk) made Pillow's header read raise
    DecompressionBombError, which is no OSError: exit 1, after the edit had committed. Pillow's
    own limit, lowered here so that a 400 x 300 image passes it twice over."""
    from PIL import Image

    from xdg_filter.html_report.pictures import Thumbnails

    images = tmp_path / "images"
    images.mkdir()
    assert write_image(images / "a.png", np.full((300, 400, 3), 90, np.uint8))
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 20_000)
    thumb = Thumbnails(images, tmp_path / "report" / "thumbs")["a.png"]
    assert thumb.file is not None, thumb.problem


@pytest.mark.skipif(not Path("/proc/self/mem").is_file(), reason="needs Linux /proc")
def test_an_image_that_cannot_be_read_gets_a_placeholder_not_a_lost_report(tmp_path):
    """Session 19's audit: an unreadable image (no permission; here an I/O error: a link to
    /proc/self/mem, whose first page is unmapped) dropped the whole report, and `xdg-filter
    report` blamed its output (exit 15)."""
    from xdg_filter.html_report.pictures import Thumbnails

    images = tmp_path / "images"
    images.mkdir()
    (images / "a.png").symlink_to("/proc/self/mem")
    thumb = Thumbnails(images, tmp_path / "report" / "thumbs")["a.png"]
    assert thumb.file is None and "cannot be read" in thumb.problem


def test_a_folder_or_a_pipe_under_an_image_name_gets_a_placeholder_saying_what_it_is(tmp_path):
    """It said "not found" for something that is there; a pipe is never opened (it blocks)."""
    import os

    from xdg_filter.html_report.pictures import Thumbnails

    images = tmp_path / "images"
    (images / "a.png").mkdir(parents=True)
    os.mkfifo(images / "b.png")
    thumbs = Thumbnails(images, tmp_path / "report" / "thumbs")
    assert thumbs["a.png"].file is None and thumbs["a.png"].problem.endswith("is a folder")
    assert thumbs["b.png"].file is None and "not a regular file" in thumbs["b.png"].problem
    assert "not found" in thumbs["c.png"].problem


def test_an_image_file_larger_than_the_memory_is_unreadable_not_a_crash(tmp_path):
    """Session 19's audit: a 30 GB (sparse) file under an image's name: numpy's MemoryError
    escaped read_image (exit 1 for the XDG scorer and the report). A child whose address
    space is capped at 3 GiB reads a 16 GiB sparse file."""
    big = tmp_path / "big.png"
    with open(big, "wb") as file:
        file.truncate(16 << 30)  # sparse: no disk space used
    script = (
        "import resource, sys\n"
        "from xdg_filter.image_files import read_image\n"
        "resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30))\n"
        "print(read_image(sys.argv[1]))\n"
    )
    run = subprocess.run(
        [sys.executable, "-c", script, str(big)], capture_output=True, text=True, timeout=120
    )
    assert run.returncode == 0 and run.stdout.strip() == "None", run.stdout + run.stderr


def test_a_thumbnail_that_cannot_be_written_leaves_no_temporary_behind(tmp_path):
    """Session 19's audit: on a full disk the report's thumbnails left zero-size or partial
    ``*.part.jpg`` files in the report folder. A child process whose files may not grow past
    2 kB (EFBIG, as a full disk fails) makes one: an OSError, and nothing left."""
    images = tmp_path / "images"
    images.mkdir()
    noise = np.random.default_rng(0).integers(0, 255, (300, 400, 3), dtype=np.uint8)
    assert write_image(images / "a.png", noise)
    script = (
        "import resource, signal, sys\n"
        "from pathlib import Path\n"
        "from xdg_filter.html_report.pictures import Thumbnails\n"
        "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
        "resource.setrlimit(resource.RLIMIT_FSIZE, (2000, 2000))\n"
        "thumbs = Thumbnails(Path(sys.argv[1]), Path(sys.argv[2]))\n"
        "try:\n"
        "    thumbs['a.png']\n"
        "except OSError as err:\n"
        "    print('failed:', err)\n"
    )
    folder = tmp_path / "report" / "thumbs"
    run = subprocess.run(
        [sys.executable, "-c", script, str(images), str(folder)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert run.returncode == 0 and run.stdout.startswith("failed:"), run.stdout + run.stderr
    assert sorted(p.name for p in folder.iterdir()) == []


@pytest.mark.parametrize("side", ["", "-wal", "-shm", "-journal", ".xdg-undo.sqlite"])
def test_the_report_folder_may_not_be_the_database_or_a_side_file(synthetic, side):
    database = synthetic.database
    target = database.with_name(database.name + side)
    assert "choose a new folder" in report_dir_problem(target, database)


def test_the_report_folder_may_not_be_the_score_store_or_inside_the_images(synthetic, tmp_path):
    database = synthetic.database
    assert report_dir_problem(store_path_for(database), database)
    images = tmp_path / "images"
    images.mkdir()
    assert "inside the image folder" in report_dir_problem(images / "report", database, images)
    assert "holds" in report_dir_problem(database.parent, database)
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine", encoding="utf-8")
    assert "not empty" in report_dir_problem(other, database)
    assert report_dir_problem(tmp_path / "new", database, images) is None


def test_an_earlier_report_folder_may_be_written_again(synthetic, scores_file, tmp_path):
    report = filter_run(synthetic.database, scores_file)
    write_report(report, None, tmp_path / "report")
    assert report_dir_problem(tmp_path / "report", synthetic.database) is None


def test_the_writer_itself_never_writes_into_a_foreign_folder(synthetic, scores_file, tmp_path):
    report = filter_run(synthetic.database, scores_file)
    (tmp_path / "mine" / "pairs").mkdir(parents=True)
    (tmp_path / "mine" / "pairs" / "keep.txt").write_text("mine", encoding="utf-8")
    with pytest.raises(FileExistsError, match="not an earlier xdg-filter report"):
        write_report(report, None, tmp_path / "mine")
    assert (tmp_path / "mine" / "pairs" / "keep.txt").read_text(encoding="utf-8") == "mine"


def test_the_report_command_refuses_the_database_as_output_with_exit_2(synthetic):
    result = xdg("report", synthetic.database, "--out", synthetic.database)
    assert result.exit_code == 2
    assert "choose a new folder" in result.stderr
    undo_log = synthetic.database.with_name("database.db.xdg-undo.sqlite")
    assert xdg("report", synthetic.database, "--out", undo_log).exit_code == 2


def forget_kept_scores(database: Path) -> None:
    """Make the undo log look like one written before the kept pairs' scores were recorded."""
    undo_log = database.with_name(database.name + ".xdg-undo.sqlite")
    with sqlite3.connect(undo_log) as conn:
        conn.execute("DROP TABLE run_kept")
        for run_id, info in conn.execute("SELECT run_id, info FROM runs").fetchall():
            info = json.loads(info)
            del info["kept_scores"]
            conn.execute("UPDATE runs SET info = ? WHERE run_id = ?", (json.dumps(info), run_id))
    conn.close()


def test_the_report_command_rebuilds_the_run_with_every_score_from_the_undo_log(
    synthetic, scores_file, tmp_path
):
    """Not only XDG's: the file scorer keeps no score store, yet the rebuilt page has the kept
    pairs' scores (from the run's undo-log record), so its histogram and sweep are whole."""
    report = filter_run(synthetic.database, scores_file)
    hashes = row_hashes(synthetic.database)
    result = xdg("report", synthetic.database, "--out", tmp_path / "again")
    assert result.exit_code == 0, result.stderr
    assert row_hashes(synthetic.database) == hashes
    rebuilt = rebuild_report(synthetic.database)
    assert rebuilt.report.to_json()["removed"] == report.to_json()["removed"]
    assert rebuilt.report.components_before == report.components_before
    assert rebuilt.report.components_after == report.components_after
    assert rebuilt.report.threshold == report.threshold and rebuilt.report.scorer == "file"
    assert rebuilt.report.p_match == pytest.approx(report.p_match)
    assert f"p(match) of {report.kept} of {report.kept} kept pairs from run" in " ".join(
        rebuilt.notes
    )
    html = (tmp_path / "again" / "index.html").read_text(encoding="utf-8")
    assert "not recorded" not in html
    assert "\u03c4 sweep" in html and "Kept pairs closest to \u03c4" in html
    for pair in report.removed:
        assert (tmp_path / "again" / "pairs" / f"{pair.pair_id}.jpg").is_file()


def test_a_run_logged_before_kept_scores_were_recorded_says_they_are_not_known(
    synthetic, scores_file, tmp_path
):
    report = filter_run(synthetic.database, scores_file)
    forget_kept_scores(synthetic.database)
    result = xdg("report", synthetic.database, "--out", tmp_path / "again")
    assert result.exit_code == 0, result.stderr
    html = (tmp_path / "again" / "index.html").read_text(encoding="utf-8")
    assert f"p(match) of {report.kept} kept pair(s) is not recorded" in html
    assert rebuild_report(synthetic.database).report.p_match == pytest.approx(
        {pair.pair_id: report.p_match[pair.pair_id] for pair in report.removed}
    )
    # The next run on this older log records its kept scores again (the table comes back).
    assert xdg("--undo", synthetic.database).exit_code == 0
    again = filter_run(synthetic.database, scores_file)
    assert rebuild_report(synthetic.database).report.p_match == pytest.approx(again.p_match)


def test_the_report_command_says_when_no_run_is_applied(synthetic, tmp_path):
    result = xdg("report", synthetic.database, "--out", tmp_path / "report")
    assert result.exit_code == 0, result.stderr
    assert "no applied run" in result.stderr


def test_the_report_command_takes_the_kept_pairs_scores_from_the_score_store(
    synthetic, scores_file, tmp_path
):
    from xdg_filter.engine.score_store import ScoreStore

    report = filter_run(synthetic.database, scores_file)
    forget_kept_scores(synthetic.database)  # else the run's own record gives them
    names = {c.pair_id: (c.name1, c.name2) for c in report.listing.candidates}
    fingerprints = {name: "f" + name for pair in names.values() for name in pair}
    with ScoreStore(store_path_for(synthetic.database), "model", 560) as store:
        store.add([(*names[k], p) for k, p in report.p_match.items()], fingerprints)
    rebuilt = rebuild_report(synthetic.database)
    assert rebuilt.report.p_match == pytest.approx(report.p_match)
    assert any("from the score store" in note for note in rebuilt.notes)
    written = write_report(rebuilt.report, None, tmp_path / "again", notes=rebuilt.notes)
    html = written.index.read_text(encoding="utf-8")
    assert "\u03c4 sweep" in html and "Kept pairs closest to \u03c4 (24)" in html


def test_a_dry_run_with_both_mappings_shows_both_models_and_edits_nothing(
    synthetic, scores_file, tmp_path
):
    digest = file_hash(synthetic.database)
    report = filter_run(
        synthetic.database,
        scores_file,
        dry_run=True,
        then_map=True,
        compare=True,
        output=tmp_path / "sparse",
        num_threads=1,
    )
    written = write_report(report, None, tmp_path / "report")
    assert file_hash(synthetic.database) == digest
    html = written.index.read_text(encoding="utf-8")
    assert "would remove" in html and 'id="models"' in html
    for label in ("unfiltered", "filtered"):
        assert (tmp_path / "report" / f"model-{label}-0.png").is_file()
    assert (tmp_path / "report" / "graph-model.png").is_file()


def test_the_reports_sweep_is_the_sweep_of_the_same_scores(synthetic, scores_file):
    from xdg_filter.evaluate.sweep import DEFAULT_TAUS
    from xdg_filter.html_report import sweep_of_report
    from xdg_filter.pipeline import sweep

    report = filter_run(synthetic.database, scores_file, dry_run=True)
    scorer = make_scorer("file", ScorerOptions(scores=(scores_file,)))
    _, expected = sweep(FilterOptions(database=synthetic.database), scorer, taus=DEFAULT_TAUS)
    assert sweep_of_report(report) == expected


def test_image_and_report_folders_whose_names_are_not_utf8_are_read_and_written(
    synthetic, scores_file, tmp_path
):
    """OpenCV's imread/imwrite take a C string: a folder name with a byte that is not UTF-8
    (Python holds it as a surrogate) crashed the process with a segmentation fault while it
    made the thumbnails. Run in a child process, so that a crash is an exit status here."""
    images = images_for(synthetic.database, tmp_path / "photos\udcff")
    out = tmp_path / "report\udcff"
    applied = xdg_process(synthetic.database, "--scores", scores_file, "-q")
    assert applied.returncode == 0, applied.stderr
    result = xdg_process("report", synthetic.database, "--images", images, "--out", out, "-q")
    assert result.returncode == 0, result.stderr
    thumbs = list((out / "thumbs").iterdir())
    assert thumbs and all(max(read_image(t).shape[:2]) <= 640 for t in thumbs)
