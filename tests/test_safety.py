"""Nothing lost, whatever the input: outputs that would destroy something, model folders the
tool did not write, undo logs of other databases, honest dry runs and interrupts."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers.clirun import xdg, xdg_json, xdg_process
from helpers.synthetic import (
    build_synthetic_doppelgangers,
    file_hash,
    known_answer_scores,
    row_hashes,
)

from xdg_filter.colmap.edit import undo_log_path
from xdg_filter.errors import ExitCode


def state(database):
    """What must not change: the database's rows and the undo log's bytes."""
    log = undo_log_path(database)
    return row_hashes(database), file_hash(log) if log.exists() else None


# -- outputs that resolve to something precious ----------------------------------------------


@pytest.mark.parametrize("dry_run", [True, False])
@pytest.mark.parametrize("target", ["database", "wal", "undo_log", "score_store", "scores_in"])
def test_an_output_on_the_database_or_its_side_files_is_refused_before_scoring(
    synthetic, scores_file, target, dry_run
):
    db = synthetic.database
    assert xdg(db, "--scores", scores_file, "-q").exit_code == 0  # an undo log exists now
    paths = {
        "database": db,
        "wal": db.with_name(db.name + "-wal"),
        "undo_log": undo_log_path(db),
        "score_store": db.with_name(db.name + ".xdg-scores.sqlite"),
        "scores_in": scores_file,
    }
    before, scores_before = state(db), file_hash(scores_file)
    result = xdg(db, "--scores", scores_file, *(["--dry-run"] if dry_run else []),
                 "--scores-out", paths[target])  # fmt: skip
    assert result.exit_code == ExitCode.USAGE, result.stderr
    assert "would destroy it" in result.stderr
    assert state(db) == before and file_hash(scores_file) == scores_before


def test_symlinks_dotdot_and_hard_links_to_the_database_are_seen_through(
    synthetic, scores_file, tmp_path
):
    db = synthetic.database
    link = tmp_path / "innocent.tsv"
    link.symlink_to(db)
    hard = tmp_path / "hard.tsv"
    os.link(db, hard)
    dotted = tmp_path / "x" / ".." / db.relative_to(tmp_path)
    (tmp_path / "x").mkdir()
    dangling = tmp_path / "later.tsv"
    dangling.symlink_to(db.with_name(db.name + "-journal"))  # does not exist (yet)
    picture = tmp_path / "graph.png"
    picture.symlink_to(db)
    before = state(db)
    for option, path in [("--scores-out", p) for p in (link, hard, dotted, dangling)] + [
        ("--graph-png", picture)
    ]:
        result = xdg(db, "--scores", scores_file, "--dry-run", option, path)
        assert result.exit_code == ExitCode.USAGE, (option, path, result.stderr)
    result = xdg(db, "--scores", scores_file, "--pairs-out", tmp_path / "p", "--scores-out",
                 tmp_path / "p.kept.txt")  # fmt: skip
    assert result.exit_code == ExitCode.USAGE and "same file" in result.stderr
    assert state(db) == before


@pytest.mark.parametrize(
    "case, words",
    [
        ("missing_folder", "does not exist"),
        ("folder", "is a folder"),
        ("read_only", "read-only"),
        ("fifo", "not a regular file"),
        ("bad_picture", "unsupported file type"),
    ],
)
def test_unwritable_outputs_are_refused_before_scoring(
    synthetic, scores_file, tmp_path, case, words
):
    target = {
        "missing_folder": tmp_path / "nope" / "s.tsv",
        "folder": tmp_path,
        "read_only": tmp_path / "ro.tsv",
        "fifo": tmp_path / "fifo.tsv",
        "bad_picture": tmp_path / "graph.gif",
    }[case]
    if case == "read_only":
        target.write_text("keep me\n")
        target.chmod(0o444)
    if case == "fifo":
        os.mkfifo(target)
    option = "--graph-png" if case == "bad_picture" else "--scores-out"
    before = state(synthetic.database)
    result = xdg(synthetic.database, "--scores", scores_file, option, target)
    assert result.exit_code == ExitCode.USAGE and words in result.stderr, result.stderr
    assert state(synthetic.database) == before  # refused before the edit too
    if case == "read_only":
        assert target.read_text() == "keep me\n"


def test_a_score_cache_that_is_someone_elses_database_is_refused(synthetic, tmp_path):
    other = build_synthetic_doppelgangers(tmp_path / "other").database
    before = file_hash(other)
    result = xdg(synthetic.database, "--scorer", "geometric", "--score-cache", other, "--dry-run")
    assert result.exit_code == ExitCode.USAGE and "not a score store" in result.stderr
    assert file_hash(other) == before


def limit_file_size(limit: int):
    """In the child: files may not grow past ``limit`` bytes (EFBIG, as a full disk fails)."""

    def preexec():
        import resource

        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return preexec


def test_a_failed_output_write_is_a_clean_error_and_nothing_is_edited(
    synthetic, scores_file, tmp_path
):
    # A dry run writes nothing else, so the export is the first write to hit the limit.
    before = state(synthetic.database)
    out = tmp_path / "exported.tsv"
    out.write_text("an older export\n")
    result = subprocess.run(
        [sys.executable, "-m", "xdg_filter", str(synthetic.database), "--scores", str(scores_file),
         "--dry-run", "--scores-out", str(out)],
        capture_output=True, text=True, preexec_fn=limit_file_size(1000), timeout=120,
    )  # fmt: skip
    assert result.returncode == ExitCode.OUTPUT, result.stderr
    assert "cannot write" in result.stderr and "Traceback" not in result.stderr
    assert state(synthetic.database) == before
    assert out.read_text() == "an older export\n"  # the old file is whole
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".partial")]


# -- model folders ---------------------------------------------------------------------------


def test_then_map_never_touches_what_it_did_not_write(synthetic, scores_file, tmp_path):
    out = tmp_path / "models"
    (out / "7").mkdir(parents=True)
    (out / "7" / "cameras.txt").write_text("a user's model\n")
    (out / "README.txt").write_text("my notes\n")
    before = state(synthetic.database)
    result = xdg(synthetic.database, "--scores", scores_file, "--then-map", "--output", out)
    assert result.exit_code == ExitCode.USAGE and "--overwrite" in result.stderr
    assert state(synthetic.database) == before  # refused before scoring: nothing edited
    assert (out / "7" / "cameras.txt").read_text() == "a user's model\n"

    shutil.rmtree(out / "7")
    code, report = xdg_json(
        synthetic.database, "--scores", scores_file, "--then-map", "--output", out
    )
    assert code == 0 and len(report["mapping"]["models"]) == 2
    assert (out / "README.txt").read_text() == "my notes\n"
    assert sorted(p.name for p in out.iterdir() if p.name.isdigit()) == ["0", "1"]
    assert not [p for p in out.iterdir() if p.name.startswith(".xdg-filter-mapping")]

    # Its own models are replaced by the next run; a model the user changed is not.
    assert xdg(synthetic.database, "--undo", "-q").exit_code == 0
    code, report = xdg_json(
        synthetic.database, "--scores", scores_file, "--then-map", "--output", out
    )
    assert code == 0
    (out / "0" / "notes.txt").write_text("edited by hand\n")
    assert xdg(synthetic.database, "--undo", "-q").exit_code == 0
    result = xdg(synthetic.database, "--scores", scores_file, "--then-map", "--output", out)
    assert result.exit_code == ExitCode.USAGE and "0" in result.stderr
    result = xdg(
        synthetic.database, "--scores", scores_file, "--then-map", "--output", out, "--overwrite"
    )
    assert result.exit_code == 0 and not (out / "0" / "notes.txt").exists()
    assert (out / "README.txt").read_text() == "my notes\n"


@pytest.mark.parametrize("inside", ["database", "images", "scores_out"])
def test_overwrite_never_replaces_a_model_folder_holding_the_database_or_the_images(
    synthetic, scores_file, tmp_path, inside
):
    """--overwrite consents to replacing models: a numbered folder of --output that holds the
    database (its undo log goes with it), the image folder or another output of the run is
    refused before scoring, --overwrite or not."""
    out = tmp_path / "models"
    (out / "0").mkdir(parents=True)
    database, images, extra = synthetic.database, None, ()
    if inside == "database":
        database = out / "0" / "database.db"
        shutil.copy(synthetic.database, database)
    elif inside == "images":
        images = out / "0" / "images"
        images.mkdir()
        (images / "keep.jpg").write_bytes(b"a photo")
        extra = ("--images", images)
    else:
        extra = ("--scores-out", out / "0" / "scores.tsv")
    before = state(database)
    result = xdg(
        database, "--scores", scores_file, "--then-map", "--output", out, "--overwrite", *extra
    )
    assert result.exit_code == ExitCode.USAGE, result.stderr
    assert (
        "its model folder 0/ holds" in result.stderr and "Choose another --output" in result.stderr
    )
    assert state(database) == before
    if images is not None:
        assert (images / "keep.jpg").read_bytes() == b"a photo"


def test_the_report_folder_holds_no_other_output(synthetic, scores_file, tmp_path):
    """A report replaces its own pairs/ pictures: another output inside an earlier report's
    folder would be deleted after being written (and still listed in the JSON)."""
    report = tmp_path / "R"
    assert (
        xdg(
            synthetic.database, "--scores", scores_file, "--dry-run", "--report", report, "-q"
        ).exit_code
        == 0
    )
    for extra in (
        ("--dry-run", "--pairs-out", report / "pairs" / "mine"),
        ("--then-map", "--output", report / "pairs"),
    ):
        result = xdg(synthetic.database, "--scores", scores_file, "--report", report, *extra)
        assert result.exit_code == ExitCode.USAGE, result.stderr
        assert "choose a new folder" in result.stderr
    assert not (report / "pairs" / "mine.kept.txt").exists()
    assert not (report / "pairs" / "0").exists()


def test_a_database_reached_through_a_symlink_keeps_one_undo_log(synthetic, scores_file, tmp_path):
    """The undo log and its lock live beside the file itself: a run through a link and an
    undo through the real path (or the other way round) see the same runs."""
    link = tmp_path / "elsewhere" / "link.db"
    link.parent.mkdir()
    link.symlink_to(synthetic.database)
    before = row_hashes(synthetic.database)
    assert xdg(link, "--scores", scores_file, "-q").exit_code == 0
    assert undo_log_path(link) == undo_log_path(synthetic.database)
    assert sorted(p.name for p in link.parent.iterdir()) == ["link.db"]
    result = xdg(synthetic.database, "--undo", "-q")
    assert result.exit_code == 0, result.stderr
    assert row_hashes(synthetic.database) == before


def test_no_output_replaces_an_sqlite_file_under_another_name(synthetic, scores_file, tmp_path):
    """A hard link gives the database a second name, and with it a second undo-log name: an
    output aimed at the first name's undo log must not replace it (nor any database)."""
    hard = tmp_path / "hard.db"
    os.link(synthetic.database, hard)
    assert xdg(synthetic.database, "--scores", scores_file, "-q").exit_code == 0
    log = undo_log_path(synthetic.database)
    kept = log.read_bytes()
    for option in ("--scores-out", "--graph-png"):
        target = log if option == "--scores-out" else tmp_path / "other.png"
        if option == "--graph-png":
            shutil.copy(synthetic.database, target)  # a database with a picture's name
        result = xdg(hard, "--scores", scores_file, "--dry-run", option, target)
        assert result.exit_code == ExitCode.USAGE, result.stderr
        assert "exists and is an SQLite database" in result.stderr
    assert log.read_bytes() == kept
    assert xdg(synthetic.database, "--undo", "-q").exit_code == 0
    # A run through a name with other hard links says where its undo log is.
    result = xdg(hard, "--scores", scores_file)
    assert result.exit_code == 0
    assert "has 2 hard links" in result.stderr and "undo through this name" in result.stderr
    assert xdg(hard, "--undo", "-q").exit_code == 0


def test_file_names_near_the_file_system_limit(synthetic, scores_file, tmp_path):
    """A database whose name leaves no room for its undo log's is refused before it is
    opened (no -wal/-shm left behind); an output name just under the limit is written (its
    temporary name is shortened), one over it is refused before scoring."""
    folder = tmp_path / "long"
    folder.mkdir()
    database = folder / ("d" * 240 + ".db")
    shutil.copy(synthetic.database, database)
    result = xdg(database, "--scores", scores_file)
    assert result.exit_code == ExitCode.DATABASE_READ_ONLY, result.stderr
    assert "too long for the undo log" in result.stderr
    assert sorted(p.name for p in folder.iterdir()) == [database.name]
    assert xdg(database, "--scores", scores_file, "--dry-run", "-q").exit_code == 0

    near = tmp_path / ("s" * 250 + ".tsv")
    result = xdg(synthetic.database, "--scores", scores_file, "--dry-run", "--scores-out", near)
    assert result.exit_code == 0, result.stderr
    assert near.read_text().startswith("image1\timage2")
    over = tmp_path / ("s" * 256)
    result = xdg(synthetic.database, "--scores", scores_file, "--dry-run", "--scores-out", over)
    assert result.exit_code == ExitCode.USAGE and "too long" in result.stderr.lower()


# -- undo knows its database -----------------------------------------------------------------


def test_undo_refuses_the_undo_log_of_a_re_extracted_database_even_with_force(
    synthetic, scores_file, tmp_path
):
    db = synthetic.database
    twin = tmp_path / "twin" / "database.db"
    twin.parent.mkdir()
    shutil.copy(db, twin)
    assert xdg(db, "--scores", scores_file, "-q").exit_code == 0
    # The twin: same images, ids and names, other keypoints (as a re-extraction gives).
    conn = sqlite3.connect(twin)
    conn.execute("UPDATE keypoints SET data = substr(data, 1, length(data) - 24), rows = rows - 1")
    conn.commit()
    conn.close()
    shutil.copy(undo_log_path(db), undo_log_path(twin))
    before = row_hashes(twin)
    for extra in ((), ("--force",)):
        result = xdg(twin, "--undo", *extra)
        assert result.exit_code == ExitCode.UNDO, result.stderr
        assert "belongs to another database" in result.stderr and "keypoints" in result.stderr
    assert row_hashes(twin) == before


def test_undo_dry_run_previews_and_changes_nothing(synthetic, scores_file):
    db = synthetic.database
    assert xdg(db, "--scores", scores_file, "-q").exit_code == 0
    before, digest = state(db), file_hash(db)
    code, out = xdg_json(db, "--undo", "--dry-run")
    assert code == 0 and out["dry_run"] is True and out["pairs_to_restore"] == 4
    assert out["pairs_restored"] == 0
    assert state(db) == before and file_hash(db) == digest
    assert xdg(db, "--undo", "-q").exit_code == 0  # the real undo is still there to do


# -- honest read-only opens ------------------------------------------------------------------


def test_a_dry_run_reads_a_hot_journal_as_the_next_writer_would(tmp_path):
    scene = build_synthetic_doppelgangers(tmp_path / "scene")
    db = scene.database
    scores = known_answer_scores(scene, tmp_path / "scores.tsv")
    conn = sqlite3.connect(db)
    conn.execute("PRAGMA journal_mode=DELETE")
    conn.close()
    # A writer killed mid-transaction, with its pages already spilled into the file.
    code = (
        "import os, signal, sqlite3\n"
        f"c = sqlite3.connect({str(db)!r}, isolation_level=None)\n"
        "c.execute('PRAGMA cache_size=1'); c.execute('BEGIN')\n"
        "c.execute('DELETE FROM two_view_geometries')\n"
        "c.execute('CREATE TABLE filler (x)')\n"
        "c.executemany('INSERT INTO filler VALUES (?)', [(os.urandom(3000),)] * 400)\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    subprocess.run([sys.executable, "-c", code], check=False)
    journal = db.with_name(db.name + "-journal")
    assert journal.exists() and journal.stat().st_size > 0
    digests = file_hash(db), file_hash(journal)
    code, dry = xdg_json(db, "--scores", scores, "--dry-run")
    assert code == 0, dry
    assert (file_hash(db), file_hash(journal)) == digests  # nothing touched
    assert dry["pairs"]["candidates"] > 0 and any("hot journal" in w for w in dry["warnings"])
    code, real = xdg_json(db, "--scores", scores)
    assert code == 0 and real["pairs"] == dry["pairs"]


def test_a_writer_appearing_during_a_snapshot_read_is_detected(synthetic):
    from xdg_filter.colmap.database import ColmapDatabase
    from xdg_filter.errors import DatabaseChanged

    db = synthetic.database
    with pytest.raises(DatabaseChanged), ColmapDatabase.open(db, writable=False) as reader:
        reader.list_pairs()
        conn = sqlite3.connect(db)
        conn.execute("UPDATE images SET name = name")
        conn.commit()
        conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        conn.close()


# -- interrupts ------------------------------------------------------------------------------


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_an_interrupt_while_the_tool_is_still_loading_exits_130_with_one_line(
    synthetic, scores_file, sig
):
    """A Ctrl-C in the seconds the command takes to load (click, numpy, pycolmap, the
    scorers) used to print a KeyboardInterrupt traceback from inside an import, and a SIGTERM
    killed the process by the signal (or dumped a C++ stack once pycolmap had loaded); both
    are an interrupt like any other, before anything was read or written. (SIGTERM is held
    until loading ends, so it waits out the pause: a short one.)"""
    before = synthetic.database.read_bytes()
    for command in (
        [sys.executable, "-m", "xdg_filter"],
        [str(Path(sys.executable).with_name("xdg-filter"))],  # the console script
    ):
        proc = subprocess.Popen(
            [*command, str(synthetic.database), "--scores", str(scores_file)],
            env={**os.environ, "XDG_FILTER_PAUSE": f"loading:{60 if sig == signal.SIGINT else 5}"},
            stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        time.sleep(2.0)  # into the pause (python's start and the light package import)
        proc.send_signal(sig)
        _, stderr = proc.communicate(timeout=60)
        assert proc.returncode == ExitCode.INTERRUPTED, stderr
        assert "Traceback" not in stderr
        assert stderr.strip() == (
            "xdg-filter: interrupted while starting; nothing was read or written"
        )
    assert synthetic.database.read_bytes() == before
    assert not undo_log_path(synthetic.database).exists()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_an_interrupted_demo_exits_130_not_click_s_abort(tmp_path, sig):
    """The commands besides the filter (here the demo, while it renders) let click turn an
    interrupt into "Aborted!" and exit 1, the code of a crash."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "xdg_filter", "demo", "--folder", str(tmp_path / "demo")],
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    first = proc.stderr.readline()  # the demo has started: it renders for seconds now
    assert "rendering" in first, first
    time.sleep(0.5)
    proc.send_signal(sig)
    _, rest = proc.communicate(timeout=120)
    assert proc.returncode == ExitCode.INTERRUPTED, first + rest
    assert rest.strip() == (
        f"xdg-filter: error: interrupted; {tmp_path / 'demo'} holds a partial demo: remove it "
        "before building the demo there again"
    )
    # Run again into the same folder, as a user would: refused before anything is written,
    # not a FileExistsError traceback (exit 1) once the renderer reached the database.
    again = subprocess.run(
        [sys.executable, "-m", "xdg_filter", "demo", "--folder", str(tmp_path / "demo")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert again.returncode == ExitCode.USAGE, again.stderr
    assert "is not empty" in again.stderr and "Traceback" not in again.stderr


def test_the_demo_builds_only_into_a_new_or_empty_folder(tmp_path):
    """The demo writes images/, database.db, sparse/ and report/ into --folder: a folder with
    anything in it (a previous demo, a user's photos) or a file there is refused before any
    rendering, and left as it was; a new or empty folder is fine (checked by the demo tests)."""
    photos = tmp_path / "photos"
    (photos / "images").mkdir(parents=True)
    (photos / "images" / "street_00.png").write_bytes(b"my own photo")
    (tmp_path / "file").write_text("precious")
    for folder, why in ((photos, "is not empty (images)"), (tmp_path / "file", "not a folder")):
        before = sorted(str(p) for p in tmp_path.rglob("*"))
        result = subprocess.run(
            [sys.executable, "-m", "xdg_filter", "demo", "--folder", str(folder)],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert result.returncode == ExitCode.USAGE, result.stderr
        assert why in result.stderr and "Traceback" not in result.stderr
        assert sorted(str(p) for p in tmp_path.rglob("*")) == before
    assert (photos / "images" / "street_00.png").read_bytes() == b"my own photo"
    assert (tmp_path / "file").read_text() == "precious"
    # A seed numpy cannot take failed after the folder was made (a ValueError traceback).
    demo = [sys.executable, "-m", "xdg_filter", "demo", "--folder", str(tmp_path / "n")]
    result = subprocess.run([*demo, "--seed", "-1"], capture_output=True, text=True, timeout=120)
    assert result.returncode == ExitCode.USAGE and "--seed" in result.stderr, result.stderr
    assert not (tmp_path / "n").exists()
    # A folder name that is not UTF-8: the demo's database would be made there, and the
    # undo log's ATTACH refused it with a traceback after the whole build.
    odd = tmp_path / "demo\udcff"
    result = subprocess.run(demo[:-1] + [str(odd)], capture_output=True, text=True, timeout=120)
    assert result.returncode == ExitCode.USAGE and "not valid UTF-8" in result.stderr
    assert not odd.exists()


def conflict_run(database, images, tmp_path, pause: str | None) -> subprocess.Popen:
    """``xdg-filter DATABASE --scorer conflict`` in a child whose temporary folder is ours."""
    scratch = tmp_path / "tmp"
    scratch.mkdir(exist_ok=True)
    env = {**os.environ, "TMPDIR": str(scratch)}
    if pause:
        env["XDG_FILTER_PAUSE"] = pause
    return subprocess.Popen(
        [sys.executable, "-m", "xdg_filter", str(database), "--images", str(images),
         "--scorer", "conflict"],
        env=env, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def wait_for(condition, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "the run never got there"
        time.sleep(0.1)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_an_interrupt_after_the_conflict_scorer_edited_its_private_copy_says_unchanged(
    scene_copy, demo_scene, tmp_path, sig
):
    """The conflict scorer tombstones pairs in a private copy between its mappings, with the
    filter's own edit. An interrupt there said "interrupted after the edit committed" with an
    undo command naming the deleted copy; the user's database was never touched. SIGTERM
    (kill, timeout) also dumped a C++ stack trace and left the copy in the temporary folder."""
    before = scene_copy.read_bytes()
    proc = conflict_run(scene_copy, demo_scene.image_path, tmp_path, "conflict-next-round:60")
    copies = lambda: list((tmp_path / "tmp").glob("xdg-conflict-*/database.db"))  # noqa: E731
    wait_for(lambda: any(undo_log_path(c).exists() for c in copies()) or proc.poll() is not None)
    time.sleep(1.0)  # past the copy's commit, into the pause
    proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == ExitCode.INTERRUPTED, stderr
    assert "interrupted before the edit: the database is unchanged" in stderr
    assert "committed" not in stderr and "--undo" not in stderr
    assert "Traceback" not in stderr and "SIGTERM" not in stderr
    assert scene_copy.read_bytes() == before
    assert not undo_log_path(scene_copy).exists()
    assert list((tmp_path / "tmp").iterdir()) == []  # the private copies are gone


def test_sigterm_while_the_conflict_scorer_maps_stops_cleanly(scene_copy, demo_scene, tmp_path):
    """SIGTERM while pycolmap's mapper works (in C++): the run stops at the mapper's next
    check, says the database is unchanged, and removes its private copies; no stack dump."""
    before = scene_copy.read_bytes()
    proc = conflict_run(scene_copy, demo_scene.image_path, tmp_path, None)
    wait_for(lambda: list((tmp_path / "tmp").glob("xdg-conflict-*/s0")) or proc.poll() is not None)
    time.sleep(0.3)  # into the first mapping (a few seconds on 2 cores)
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == ExitCode.INTERRUPTED, stderr
    assert "the database is unchanged" in stderr
    assert "Traceback" not in stderr and "SIGTERM" not in stderr and "@ " not in stderr
    assert scene_copy.read_bytes() == before
    assert list((tmp_path / "tmp").iterdir()) == []


def test_ctrl_c_while_mapping_after_the_edit_says_the_edit_committed(
    synthetic, scores_file, tmp_path
):
    proc = subprocess.Popen(
        [sys.executable, "-m", "xdg_filter", str(synthetic.database), "--scores", str(scores_file),
         "--then-map", "--output", str(tmp_path / "m")],
        env={**os.environ, "XDG_FILTER_PAUSE": "before-mapping"},
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    lines = []
    for line in proc.stderr:  # the progress line comes once the edit has committed
        lines.append(line)
        if "mapping the filtered database" in line:
            break
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    _, rest = proc.communicate(timeout=120)
    stderr = "".join(lines) + rest
    assert proc.returncode == ExitCode.INTERRUPTED, stderr
    assert "after the edit committed" in stderr and "--undo" in stderr
    assert "not edited" not in stderr and "unchanged" not in stderr
    result = xdg_process(synthetic.database, "--undo")
    assert result.returncode == 0 and "restored 4 pair(s)" in result.stderr


def interrupt_at_summary(database, *args, state: str) -> subprocess.CompletedProcess:
    """Run ``xdg-filter DATABASE ARGS``; once the undo log says its run is ``state`` (the
    work committed, the process standing before its summary), Ctrl-C."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "xdg_filter", str(database), *map(str, args)],
        env={**os.environ, "XDG_FILTER_PAUSE": "before-summary:30"},
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    log = undo_log_path(Path(database))
    deadline = time.monotonic() + 60
    while proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
        with contextlib.suppress(sqlite3.Error):
            conn = sqlite3.connect(f"{log.as_uri()}?mode=ro", uri=True)
            try:
                if conn.execute("SELECT 1 FROM runs WHERE state = ?", (state,)).fetchone():
                    break
            finally:
                conn.close()
    time.sleep(0.5)  # past the commit's last bookkeeping, into the pause
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    return subprocess.CompletedProcess(proc.args, proc.returncode, "", stderr)


def test_ctrl_c_after_a_committed_edit_or_undo_says_it_committed(synthetic, scores_file):
    """An interrupt that lands after the commit (closing the database, printing the summary)
    must not claim "unchanged": a user who believed it would undo the run before."""
    result = interrupt_at_summary(synthetic.database, "--scores", scores_file, state="applied")
    assert result.returncode == ExitCode.INTERRUPTED, result.stderr
    assert "interrupted after the edit committed: 4 pair(s) removed as run 1" in result.stderr
    assert "unchanged" not in result.stderr and "--undo" in result.stderr
    result = interrupt_at_summary(synthetic.database, "--undo", state="undone")
    assert result.returncode == ExitCode.INTERRUPTED, result.stderr
    assert "interrupted after the undo committed: 4 pair(s) of run 1 restored" in result.stderr
    assert "unchanged" not in result.stderr
    result = xdg_process(synthetic.database, "--undo")
    assert result.returncode == ExitCode.UNDO and "nothing to undo" in result.stderr


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_once_the_run_has_ended_leaves_its_exit_status(synthetic, scores_file, signum):
    """Session 19's audit: SIGTERM or Ctrl-C a few milliseconds after the summary (the command
    returned, the process shutting down) gave exit 1 with click's "Aborted!", a KeyboardInterrupt
    traceback, or death by the signal (143 from a shell). The run stands: exit 0."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "xdg_filter", str(synthetic.database), "--scores", str(scores_file)],
        env={**os.environ, "XDG_FILTER_PAUSE": "after-command:4"},
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    lines = []
    for line in proc.stderr:  # the summary's edit line: the command is about to return
        lines.append(line)
        if line.lstrip().startswith("edit"):
            break
    time.sleep(1.0)  # into the pause after the command returned
    proc.send_signal(signum)
    time.sleep(0.2)
    proc.send_signal(signum)
    _, rest = proc.communicate(timeout=60)
    stderr = "".join(lines) + rest
    assert proc.returncode == 0, stderr
    assert "Traceback" not in stderr and "Aborted" not in stderr and "interrupted" not in stderr
    result = xdg_process(synthetic.database, "--undo")
    assert result.returncode == 0 and "restored 4 pair(s)" in result.stderr


def test_a_full_disk_during_the_edit_is_a_clean_error_and_nothing_is_edited(synthetic, scores_file):
    before = row_hashes(synthetic.database)
    result = subprocess.run(
        [sys.executable, "-m", "xdg_filter", str(synthetic.database), "--scores", str(scores_file)],
        capture_output=True, text=True, preexec_fn=limit_file_size(40_000), timeout=120,
    )  # fmt: skip
    assert result.returncode == ExitCode.OUTPUT, result.stderr
    assert "disk full" in result.stderr and "Traceback" not in result.stderr
    assert row_hashes(synthetic.database) == before
    assert xdg(synthetic.database, "--undo").exit_code == ExitCode.UNDO  # nothing to undo
    assert xdg(synthetic.database, "--scores", scores_file, "-q").exit_code == 0  # room again
