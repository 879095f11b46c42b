"""The command line as a script sees it: JSON schema, exit codes, score exchange, mapping."""

from __future__ import annotations

import json
import os
import sqlite3

import pytest
from colmap.test_database import hold_write_lock
from helpers.clirun import xdg, xdg_json, xdg_process
from helpers.synthetic import file_hash, known_answer_scores, lengthen_names, row_hashes

from xdg_filter.errors import ExitCode


def test_help_explains_threshold_direction_and_exit_codes():
    result = xdg("--help")
    assert result.exit_code == 0
    text = " ".join(result.stdout.split())
    assert "p(match) < --threshold" in text
    assert "a HIGHER threshold removes MORE pairs" in text
    assert "6 database, or its undo log, locked" in text


def test_json_report_has_the_documented_schema(synthetic, scores_file, tmp_path):
    code, out = xdg_json(
        synthetic.database, "--scores", scores_file, "--then-map", "--output", tmp_path / "m"
    )
    assert code == 0
    for key in (
        "database",
        "scorer",
        "threshold",
        "min_inliers",
        "dry_run",
        "remove_mode",
        "pairs",
        "removed",
        "graph",
        "mapping",
        "timings",
    ):
        assert key in out
    assert out["scorer"] == "file" and out["threshold"] == 0.8 and out["min_inliers"] == 15
    assert out["remove_mode"] == "tombstone" and out["dry_run"] is False
    assert out["pairs"] == {
        "candidates": 60,
        "scored": 60,
        "kept": 56,
        "removed": 4,
        "below_min_inliers": 0,
        "unverified": 0,
        "unscored": 0,
    }
    removed = {frozenset((r["image1"], r["image2"])) for r in out["removed"]}
    assert removed == synthetic.injected_set
    assert set(out["removed"][0]) >= {"image1", "image2", "pair_id", "inliers", "p_match"}
    assert out["graph"]["before"]["components"] == [16]
    assert out["graph"]["after"]["components"] == [8, 8]
    mapping = out["mapping"]
    assert [m["registered"] for m in mapping["models"]] == [8, 8]
    assert mapping["registered_total"] == 16 and mapping["images_total"] == 16
    assert set(mapping["models"][0]) >= {"registered", "points", "mean_reprojection_error"}


def test_summary_goes_to_stderr_and_json_alone_to_stdout(synthetic, scores_file):
    result = xdg(synthetic.database, "--scores", scores_file, "--json")
    json.loads(result.stdout)  # nothing but the object
    assert "decision" in result.stderr and "removed 4" in result.stderr
    assert "filtering splits a connected component of 16 images into 8 + 8" in result.stderr


def test_quiet_prints_no_summary(synthetic, scores_file):
    result = xdg(synthetic.database, "--scores", scores_file, "-q")
    assert result.exit_code == 0 and "decision" not in result.stderr


@pytest.mark.parametrize(
    "threshold,removed", [(0.05, 0), (0.1, 0), (0.11, 4), (0.95, 4), (0.96, 60)]
)
def test_a_pair_is_removed_iff_its_score_is_below_the_threshold(
    synthetic, scores_file, threshold, removed
):
    code, out = xdg_json(synthetic.database, "--scores", scores_file, "--dry-run", "-t", threshold)
    assert code == 0 and out["pairs"]["removed"] == removed


def test_pairs_below_min_inliers_are_counted_and_never_scored(synthetic, scores_file):
    code, out = xdg_json(
        synthetic.database, "--scores", scores_file, "--dry-run", "--min-inliers", 201
    )
    assert code == 0
    assert out["pairs"]["candidates"] == 0 and out["pairs"]["below_min_inliers"] == 60


def test_scores_out_round_trips_through_scores(synthetic, scores_file, tmp_path):
    exported = tmp_path / "exported.tsv"
    code, first = xdg_json(
        synthetic.database, "--scores", scores_file, "--dry-run", "--scores-out", exported
    )
    assert code == 0
    header, *lines = exported.read_text().splitlines()
    assert header.split("\t") == ["image1", "image2", "p_match", "inliers", "pair_id"]
    assert len(lines) == 60
    code, second = xdg_json(synthetic.database, "--scores", exported, "--dry-run")
    assert code == 0 and second["removed"] == first["removed"]


@pytest.mark.parametrize(
    "name", ["#A0.png", "A\u2028x.png", "A\x0bx.png", "A\x1cx.png", "A\x85x.png", " A.png"]
)
def test_scores_out_round_trips_image_names_that_look_like_comments_or_line_breaks(
    synthetic, scores_file, tmp_path, name
):
    """COLMAP allows any character in an image name but NUL; only tab, newline and carriage
    return cannot be written to TSV. Everything else written by --scores-out reads back."""
    conn = sqlite3.connect(synthetic.database)
    (old,) = conn.execute("SELECT name FROM images WHERE image_id = 1").fetchone()
    conn.execute("UPDATE images SET name = ? WHERE image_id = 1", (name,))
    conn.commit()
    conn.close()
    exported = tmp_path / "exported.tsv"
    code, first = xdg_json(
        synthetic.database, "--scorer", "geometric", "--dry-run", "--scores-out", exported
    )
    assert code == 0
    assert name in exported.read_text(encoding="utf-8")
    code, second = xdg_json(synthetic.database, "--scores", exported, "--dry-run")
    assert code == 0, second
    assert second["removed"] == first["removed"] and second["pairs"] == first["pairs"]


def test_an_image_name_with_a_carriage_return_cannot_reach_a_score_file(synthetic, tmp_path):
    """A CR would be dropped as a CRLF's on reading, so such a name cannot round-trip: the
    database check refuses the name before anything is scored (exit 5), and the TSV writer,
    for library callers that bypass it, refuses it too."""
    from xdg_filter.errors import ScoresError
    from xdg_filter.scorers.file import check_tsv_safe

    conn = sqlite3.connect(synthetic.database)
    conn.execute("UPDATE images SET name = 'A\rx.png' WHERE image_id = 1")
    conn.commit()
    conn.close()
    exported = tmp_path / "exported.tsv"
    result = xdg(synthetic.database, "--scorer", "geometric", "--dry-run", "--scores-out", exported)
    assert result.exit_code == ExitCode.NOT_COLMAP, result.stderr
    assert "image names must be non-empty text" in result.stderr
    assert not exported.exists()
    with pytest.raises(ScoresError, match="carriage return; cannot write TSV"):
        check_tsv_safe("A.png", "A\rx.png")


def test_a_header_naming_a_column_twice_is_an_error(synthetic, tmp_path):
    ambiguous = tmp_path / "ambiguous.tsv"
    ambiguous.write_text("image1\timage2\tp_match\tp_match\n")
    result = xdg(synthetic.database, "--scores", ambiguous, "--dry-run")
    assert result.exit_code == ExitCode.SCORES
    assert "header names column(s) p_match more than once" in result.stderr


def test_a_header_with_stray_spaces_is_read_as_the_header(synthetic, scores_file, tmp_path):
    """'p_match ' (a trailing space from a spreadsheet) made the header a data line: "p_match
    'p_match ' is not a number"."""
    lines = scores_file.read_text().splitlines()
    body = [line for line in lines if not line.startswith(("#", "image1"))]
    spaced = tmp_path / "spaced.tsv"
    spaced.write_text("image1 \t image2\tp_match \n" + "\n".join(body) + "\n")
    plain = xdg_json(synthetic.database, "--scores", scores_file, "--dry-run")
    again = xdg_json(synthetic.database, "--scores", spaced, "--dry-run")
    assert again[0] == 0 and again[1]["removed"] == plain[1]["removed"]


def test_an_unknown_image_name_is_shown_cut_short(synthetic, tmp_path):
    """A damaged score file's 5 MB "name" was echoed whole into the error message."""
    damaged = tmp_path / "damaged.tsv"
    damaged.write_text("image1\timage2\tp_match\n" + "x" * 5_000_000 + "\tA_1.png\t0.5\n")
    result = xdg(synthetic.database, "--scores", damaged, "--dry-run")
    assert result.exit_code == ExitCode.SCORES
    assert "(5,000,000 characters)" in result.stderr and len(result.stderr) < 2000


def test_pairs_out_writes_kept_and_removed_lists(synthetic, scores_file, tmp_path):
    prefix = tmp_path / "pairs"
    assert (
        xdg(
            synthetic.database, "--scores", scores_file, "--dry-run", "--pairs-out", prefix
        ).exit_code
        == 0
    )
    kept = (tmp_path / "pairs.kept.txt").read_text().splitlines()
    removed = (tmp_path / "pairs.removed.txt").read_text().splitlines()
    assert len(kept) == 56 and len(removed) == 4
    assert {frozenset(line.split(" ")) for line in removed} == synthetic.injected_set


def test_unknown_image_names_in_a_score_file_are_an_error_listing_them(synthetic, scores_file):
    with open(scores_file, "a") as f:
        f.write("ghost.png\tA_camera000001_frame000000.png\t0.5\n")
    before = file_hash(synthetic.database)
    result = xdg(synthetic.database, "--scores", scores_file)
    assert result.exit_code == ExitCode.SCORES
    assert "ghost.png" in result.stderr and "not in the database" in result.stderr
    assert file_hash(synthetic.database) == before


def test_candidates_missing_from_the_score_file_are_an_error_listing_them(synthetic, scores_file):
    lines = scores_file.read_text().splitlines()
    scores_file.write_text("\n".join(lines[:-2]) + "\n")
    result = xdg(synthetic.database, "--scores", scores_file)
    assert result.exit_code == ExitCode.SCORES
    assert "2 of 60 candidate pairs have no score" in result.stderr
    name1, name2 = lines[-1].split("\t")[:2]
    assert f"{name1} {name2}" in result.stderr or f"{name2} {name1}" in result.stderr


def test_conflicting_scores_for_one_pair_are_an_error(synthetic, scores_file):
    a, b, _ = scores_file.read_text().splitlines()[1].split("\t")
    with open(scores_file, "a") as f:
        f.write(f"{b}\t{a}\t0.01\n")
    result = xdg(synthetic.database, "--scores", scores_file)
    assert result.exit_code == ExitCode.SCORES and "scored" in result.stderr


def test_a_score_file_for_another_database_is_caught_by_its_pair_ids(
    synthetic, scores_file, tmp_path
):
    exported = tmp_path / "e.tsv"
    xdg(synthetic.database, "--scores", scores_file, "--dry-run", "--scores-out", exported)
    header, first, *rest = exported.read_text().splitlines()
    fields = first.split("\t")
    fields[4] = str(int(fields[4]) + 1)
    exported.write_text("\n".join([header, "\t".join(fields), *rest]) + "\n")
    result = xdg(synthetic.database, "--scores", exported)
    assert result.exit_code == ExitCode.SCORES and "another database" in result.stderr


@pytest.mark.parametrize("bad", ["1.5", "nan", "high"])
def test_invalid_probabilities_are_an_error_with_the_line(synthetic, scores_file, bad):
    a, b, _ = scores_file.read_text().splitlines()[1].split("\t")
    lines = scores_file.read_text().splitlines()
    lines[1] = f"{a}\t{b}\t{bad}"
    scores_file.write_text("\n".join(lines) + "\n")
    result = xdg(synthetic.database, "--scores", scores_file)
    assert result.exit_code == ExitCode.SCORES and f"{scores_file}:2" in result.stderr


def test_missing_score_file_is_an_error(synthetic, tmp_path):
    result = xdg(synthetic.database, "--scores", tmp_path / "none.tsv")
    assert result.exit_code == ExitCode.SCORES


@pytest.mark.parametrize(
    "setup,code",
    [
        ("missing", ExitCode.DATABASE_MISSING),
        ("text", ExitCode.NOT_SQLITE),
        ("other_sqlite", ExitCode.NOT_COLMAP),
        ("read_only", ExitCode.DATABASE_READ_ONLY),
    ],
)
def test_bad_databases_give_distinct_exit_codes_in_a_real_process(
    synthetic, scores_file, tmp_path, setup, code
):
    path = synthetic.database
    if setup == "missing":
        path = tmp_path / "missing.db"
    elif setup == "text":
        path = tmp_path / "t.db"
        path.write_text("hello")
    elif setup == "other_sqlite":
        path = tmp_path / "o.db"
        sqlite3.connect(path).execute("CREATE TABLE t (x)").connection.commit()
    elif setup == "read_only":
        os.chmod(path, 0o444)
    result = xdg_process(path, "--scores", scores_file)
    assert result.returncode == code, result.stderr
    assert result.stderr.startswith("xdg-filter: error: ")
    assert "Traceback" not in result.stderr


def test_read_only_database_can_still_be_dry_run(synthetic, scores_file):
    os.chmod(synthetic.database, 0o444)
    result = xdg(synthetic.database, "--scores", scores_file, "--dry-run")
    assert result.exit_code == 0


def test_a_database_in_a_read_only_folder_is_refused_and_can_still_be_dry_run(
    synthetic, scores_file, tmp_path
):
    """The file is writable but its folder is not: SQLite's journal and the undo log could not
    be written beside it, so the edit is refused before anything is scored (exit 7). Run by a
    process the folder's mode binds (root: in a user namespace without root's capabilities)."""
    import shutil

    from helpers.unprivileged import read_only_folder, run_unprivileged, why_not_unprivileged

    folder = tmp_path / "shelf"
    folder.mkdir()
    database = folder / "database.db"
    shutil.copyfile(synthetic.database, database)
    before = file_hash(database)
    read_only_folder(folder)
    try:
        if (why := why_not_unprivileged(folder)) is not None:
            pytest.skip(why)
        run = run_unprivileged(["-m", "xdg_filter", database, "--scores", scores_file])
        assert run.returncode == ExitCode.DATABASE_READ_ONLY, run.stderr
        assert f"{folder}: the folder is read-only" in run.stderr and "--dry-run" in run.stderr
        assert "Traceback" not in run.stderr
        run = run_unprivileged(["-m", "xdg_filter", database, "--scores", scores_file, "--dry-run"])
        assert run.returncode == 0, run.stderr
        assert sorted(p.name for p in folder.iterdir()) == ["database.db"]
        assert file_hash(database) == before
    finally:
        folder.chmod(0o700)


def test_locked_database_gives_its_exit_code_and_is_unchanged(synthetic, scores_file):
    before = row_hashes(synthetic.database)
    holder = hold_write_lock(synthetic.database)
    try:
        result = xdg_process(synthetic.database, "--scores", scores_file, "--lock-timeout", "0.2")
    finally:
        holder.kill()
        holder.wait()
    assert result.returncode == ExitCode.DATABASE_LOCKED
    assert "locked by another process" in result.stderr
    assert row_hashes(synthetic.database) == before


def test_a_locked_undo_log_gives_the_locked_exit_code_and_changes_nothing(synthetic, scores_file):
    """Another process inside a transaction on the undo log (an SQLite browser, a script):
    wait, then exit 6 saying so (session 19's audit: it was exit 10, "move it aside", which
    would throw away the rows of earlier runs)."""
    database = synthetic.database
    for args in (["--scores", scores_file], ["--undo"]):  # leaves a log, the pairs restored
        assert xdg_process(database, *args).returncode == 0
    log = database.with_name(database.name + ".xdg-undo.sqlite")
    before = row_hashes(database), file_hash(log)
    holder = hold_write_lock(log)
    try:
        runs = [
            xdg_process(database, *args, "--lock-timeout", "0.2")
            for args in (["--scores", scores_file], ["--undo"])
        ]
    finally:
        holder.kill()
        holder.wait()
    for run in runs:
        assert run.returncode == ExitCode.DATABASE_LOCKED, run.stderr
        assert "the undo log is locked by another process" in run.stderr
        assert "Traceback" not in run.stderr and "aside" not in run.stderr
    assert (row_hashes(database), file_hash(log)) == before


def test_missing_image_folder_is_an_error(synthetic, scores_file, tmp_path):
    result = xdg(synthetic.database, "--scores", scores_file, "--images", tmp_path / "no-images")
    assert result.exit_code == ExitCode.IMAGES and "no-images" in result.stderr


@pytest.mark.parametrize(
    "args",
    [["--delete-matches"], ["--compare"], ["--force"], ["--resolution", "500"], ["-t", "1.5"]],
)
def test_inconsistent_options_are_usage_errors(synthetic, scores_file, args):
    before = file_hash(synthetic.database)
    result = xdg(synthetic.database, "--scores", scores_file, *args)
    assert result.exit_code == ExitCode.USAGE
    assert file_hash(synthetic.database) == before


def test_compare_maps_the_unfiltered_graph_on_a_copy(synthetic, scores_file, tmp_path):
    code, out = xdg_json(
        synthetic.database,
        "--scores",
        scores_file,
        "--then-map",
        "--compare",
        "--output",
        tmp_path / "m",
    )
    assert code == 0
    assert [m["registered"] for m in out["mapping_unfiltered"]["models"]] == [16]
    assert [m["registered"] for m in out["mapping"]["models"]] == [8, 8]


def test_global_mapper_maps_the_filtered_database(synthetic, scores_file, tmp_path):
    code, out = xdg_json(
        synthetic.database,
        "--scores",
        scores_file,
        "--then-map",
        "--mapper",
        "global",
        "--output",
        tmp_path / "g",
    )
    assert code == 0 and out["mapping"]["mapper"] == "global"
    assert sorted(m["registered"] for m in out["mapping"]["models"]) == [8, 8]


def test_mapping_is_deterministic_with_a_seed(synthetic, scores_file, tmp_path):
    runs = []
    for k in range(2):
        code, out = xdg_json(
            synthetic.database,
            "--scores",
            scores_file,
            "--dry-run",
            "--then-map",
            "--seed",
            3,
            "--output",
            tmp_path / f"m{k}",
        )
        runs.append(
            [
                (m["registered"], m["points"], m["mean_reprojection_error"])
                for m in out["mapping"]["models"]
            ]
        )
    assert runs[0] == runs[1]


def test_nothing_to_remove_writes_no_undo_run(synthetic, scores_file):
    code, out = xdg_json(synthetic.database, "--scores", scores_file, "-t", "0.05")
    assert code == 0 and out["pairs"]["removed"] == 0 and out["edit"] is None


def test_paths_with_spaces_and_non_ascii_work_end_to_end(tmp_path):
    from helpers.synthetic import build_synthetic_doppelgangers

    scene = build_synthetic_doppelgangers(tmp_path / "my scans ü", name="data base ✓.db")
    scores = known_answer_scores(scene, tmp_path / "my scans ü" / "scores ü.tsv")
    before = row_hashes(scene.database)
    result = xdg_process(scene.database, "--scores", scores, "--then-map", "--json")
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    assert out["pairs"]["removed"] == 4
    assert (scene.database.parent / "sparse-xdg" / "0").is_dir()
    assert xdg_process(scene.database, "--undo").returncode == 0
    assert row_hashes(scene.database) == before


def test_pairs_out_warns_once_about_image_names_with_spaces(synthetic, tmp_path):
    conn = sqlite3.connect(synthetic.database)
    conn.execute("UPDATE images SET name = 'my photo ' || name WHERE name LIKE 'A_%'")
    conn.commit()
    conn.close()
    scores = known_answer_scores(synthetic, tmp_path / "s.tsv")
    code, out = xdg_json(
        synthetic.database, "--scores", scores, "--dry-run", "--pairs-out", tmp_path / "p"
    )
    assert code == 0
    spaced = [w for w in out["warnings"] if "contain a space" in w]
    assert len(spaced) == 1 and "8 image name(s)" in spaced[0]


def test_an_output_folder_that_cannot_be_created_is_refused_before_the_edit(
    synthetic, scores_file, tmp_path
):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    result = xdg(
        synthetic.database, "--scores", scores_file, "--then-map", "--output", blocker / "models"
    )
    assert result.exit_code == ExitCode.USAGE and "cannot create the folder" in result.stderr


def test_the_readme_exit_code_table_is_the_generated_one():
    from pathlib import Path

    from xdg_filter.errors import exit_code_table

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    assert exit_code_table(markdown=True) in readme


def test_the_readme_python_example_runs(synthetic, tmp_path, monkeypatch):
    import re
    import shutil
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    section = readme[readme.index("### From Python") :]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    shutil.copy(synthetic.database, tmp_path / "db.db")
    (tmp_path / "images").mkdir()
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "README.md", "exec"), {})
    assert (tmp_path / "db.db.xdg-undo.sqlite").exists()


def test_names_of_5000_characters_leave_the_summary_one_screen_and_the_json_whole(synthetic):
    """The summary echoed each removed pair's names whole: 41 kB of stderr for five pairs.
    Each name is now cut to its start and end with its length; the JSON keeps every name."""
    lengthen_names(synthetic.database)
    result = xdg(synthetic.database, "--scorer", "geometric", "--dry-run")
    assert result.exit_code == 0, result.stderr
    assert len(result.stderr) < 4000
    lines = [line for line in result.stderr.splitlines() if "p=" in line]
    assert lines and all("_frame0000" in line and "characters)" in line for line in lines)
    code, report = xdg_json(synthetic.database, "--scorer", "geometric", "--dry-run")
    assert code == 0 and report["pairs"]["removed"] > 0
    assert all(len(pair["image1"]) > 5_000 for pair in report["removed"])


def test_an_error_that_quotes_a_name_of_5000_characters_is_cut_short(
    synthetic, tmp_path, small_weights
):
    """An error message quotes a path whole unless a run of characters passes 1,000 (a name
    of 5,000 characters in "image not found: ..."): cut to its start and end, exit code kept."""
    lengthen_names(synthetic.database)
    images = tmp_path / "images"
    images.mkdir()
    result = xdg(synthetic.database, "--images", images, "--scorer", "xdg", "--weights",
                 small_weights, "--resolution", 56, "--no-score-cache")  # fmt: skip
    assert result.exit_code == ExitCode.IMAGES
    (line,) = [line for line in result.stderr.splitlines() if "error:" in line]
    assert "image not found" in line and "characters)" in line and len(line) < 1500
    assert str(images) in line  # the folder itself, a path under 1,000 characters, whole


def test_clip_words_cuts_only_runs_longer_than_its_limit():
    from xdg_filter.errors import clip, clip_words

    assert clip("short") == "short"
    assert clip("a" * 70 + "b" * 30, 60) == "a" * 40 + "..." + "b" * 20 + " (100 characters)"
    text = f"kept /a/path {'x' * 20}\nnext {'y' * 30}z end"
    assert (
        clip_words(text, 25)
        == f"kept /a/path {'x' * 20}\nnext {'y' * 17}...{'y' * 7}z (31 characters) end"
    )


@pytest.mark.parametrize("what", ["missing", "a file", "a pipe"])
def test_an_images_path_that_is_no_folder_is_refused_saying_what_it_is(synthetic, tmp_path, what):
    """``--images`` naming a file or a pipe said "the image folder does not exist" of a path
    that exists; now "not a folder", before anything is scored or edited."""
    path = tmp_path / "images"
    if what == "a file":
        path.write_text("x")
    elif what == "a pipe":
        os.mkfifo(path)
    before = file_hash(synthetic.database)
    result = xdg(synthetic.database, "--images", path, "--scorer", "conflict")
    assert result.exit_code == ExitCode.IMAGES
    said = "does not exist" if what == "missing" else "not a folder"
    assert f"{path}: " in result.stderr and said in result.stderr, result.stderr
    assert file_hash(synthetic.database) == before
