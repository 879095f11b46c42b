"""The edit: what each remove mode does to mapping and to a re-run matcher, undo, atomicity."""

from __future__ import annotations

import sqlite3

import pycolmap
import pytest
from helpers.clirun import xdg, xdg_json, xdg_process
from helpers.synthetic import file_hash, row_hashes

from xdg_filter.colmap.database import ColmapDatabase
from xdg_filter.colmap.edit import RemoveMode, apply_edit, undo_latest, undo_log_path
from xdg_filter.errors import ExitCode, UndoError


def injected_pairs(scene, db):
    return [
        c for c in db.list_pairs().candidates if frozenset((c.name1, c.name2)) in scene.injected_set
    ]


def edit(scene, mode=RemoveMode.TOMBSTONE, delete_matches=False):
    with ColmapDatabase.open(scene.database, writable=True) as db:
        removed = injected_pairs(scene, db)
        return apply_edit(
            db, removed, {p.pair_id: 0.1 for p in removed}, mode=mode, delete_matches=delete_matches
        )


def map_models(scene, tmp_path):
    previous = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 2
    try:
        models = pycolmap.incremental_mapping(
            str(scene.database),
            str(scene.database.parent),
            str(tmp_path / "sparse"),
            options=pycolmap.IncrementalPipelineOptions(
                num_threads=2, random_seed=0, extract_colors=False
            ),
        )
    finally:
        pycolmap.logging.minloglevel = previous
    return sorted((m.num_reg_images() for m in models.values()), reverse=True)


def rematch(scene):
    previous = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 2
    try:
        pycolmap.match_exhaustive(
            str(scene.database),
            matching_options=pycolmap.FeatureMatchingOptions(num_threads=2),
            device=pycolmap.Device.cpu,
        )
    finally:
        pycolmap.logging.minloglevel = previous


def tvg_rows(scene):
    conn = sqlite3.connect(scene.database)
    try:
        return dict(conn.execute("SELECT pair_id, rows FROM two_view_geometries"))
    finally:
        conn.close()


def injected_ids(scene):
    with ColmapDatabase.open(scene.database, writable=False) as db:
        return [p.pair_id for p in injected_pairs(scene, db)]


def test_unfiltered_synthetic_scene_folds_into_one_model(synthetic, tmp_path):
    assert map_models(synthetic, tmp_path) == [16]


@pytest.mark.parametrize("mode", [RemoveMode.TOMBSTONE, RemoveMode.DELETE])
def test_each_remove_mode_splits_the_fold_in_incremental_mapping(synthetic, tmp_path, mode):
    edit(synthetic, mode)
    assert map_models(synthetic, tmp_path) == [8, 8]


def test_tombstone_survives_a_rerun_matcher(synthetic):
    ids = injected_ids(synthetic)
    edit(synthetic, RemoveMode.TOMBSTONE)
    rematch(synthetic)
    rows = tvg_rows(synthetic)
    # (The re-run also matches the cross pairs the synthetic fixture never had; only the
    # tombstoned pairs are the question here.)
    assert all(rows[i] == 0 for i in ids)


def test_tombstone_is_what_colmap_writes_for_a_failed_pair(synthetic):
    ids = injected_ids(synthetic)
    edit(synthetic, RemoveMode.TOMBSTONE)
    with pycolmap.Database.open(str(synthetic.database)) as db:
        for pair_id in ids:
            a, b = pycolmap.pair_id_to_image_pair(pair_id)
            g = db.read_two_view_geometry(a, b)
            assert g.config == pycolmap.TwoViewGeometryConfiguration.DEGENERATE
            assert len(g.inlier_matches) == 0
            assert len(db.read_matches(a, b)) > 0  # raw matches are kept


def test_delete_is_undone_by_a_rerun_matcher_as_documented(synthetic):
    ids = injected_ids(synthetic)
    edit(synthetic, RemoveMode.DELETE)
    assert not any(i in tvg_rows(synthetic) for i in ids)
    rematch(synthetic)
    assert all(tvg_rows(synthetic)[i] > 0 for i in ids)


def test_delete_matches_removes_both_rows(synthetic):
    ids = injected_ids(synthetic)
    edit(synthetic, RemoveMode.DELETE, delete_matches=True)
    hashes = row_hashes(synthetic.database)
    assert not any(i in hashes["matches"] or i in hashes["two_view_geometries"] for i in ids)


@pytest.mark.parametrize(
    "mode,delete_matches",
    [(RemoveMode.TOMBSTONE, False), (RemoveMode.DELETE, False), (RemoveMode.DELETE, True)],
)
def test_undo_restores_every_removed_pair_byte_for_byte(synthetic, mode, delete_matches):
    before = row_hashes(synthetic.database)
    edit(synthetic, mode, delete_matches)
    assert row_hashes(synthetic.database) != before
    with ColmapDatabase.open(synthetic.database, writable=True) as db:
        result = undo_latest(db)
    assert result.pairs == 4
    assert row_hashes(synthetic.database) == before


def test_repeated_runs_stack_and_undo_in_reverse_order(synthetic, scores_file):
    h0 = row_hashes(synthetic.database)
    assert xdg(synthetic.database, "--scores", scores_file, "-q").exit_code == 0
    h1 = row_hashes(synthetic.database)
    # The second run removes more (a higher threshold removes the 0.95 pairs too).
    assert xdg(synthetic.database, "--scores", scores_file, "-t", "0.99", "-q").exit_code == 0
    assert row_hashes(synthetic.database) != h1
    code, out = xdg_json(synthetic.database, "--undo")
    assert code == 0 and out["undone_run"] == 2
    assert row_hashes(synthetic.database) == h1
    code, out = xdg_json(synthetic.database, "--undo")
    assert code == 0 and out["undone_run"] == 1 and out["runs_left"] == 0
    assert row_hashes(synthetic.database) == h0
    result = xdg(synthetic.database, "--undo")
    assert result.exit_code == ExitCode.UNDO and "nothing to undo" in result.stderr


def test_undo_without_log_is_refused(synthetic):
    result = xdg(synthetic.database, "--undo")
    assert result.exit_code == ExitCode.UNDO
    assert "no undo log" in result.stderr


def test_undo_with_a_log_of_no_runs_says_so(synthetic, scores_file):
    """A log whose only run was dropped (interrupted before the edit) records no run: not
    "every run is undone"."""
    killed = xdg_process(
        synthetic.database,
        "--scores",
        scores_file,
        "-q",
        env={"XDG_FILTER_FAULT": "after-undo-log"},
    )
    assert killed.returncode == -9
    assert xdg(synthetic.database, "--undo", "--dry-run").exit_code == ExitCode.UNDO
    result = xdg(synthetic.database, "--undo")  # settles (drops) the run, then finds none
    assert result.exit_code == ExitCode.UNDO and "records no run" in result.stderr


def undo_is_refused(database, match: str) -> None:
    """``undo_latest`` raises an UndoError matching ``match`` and changes no row."""
    unchanged = row_hashes(database)
    with (
        ColmapDatabase.open(database, writable=True) as db,
        pytest.raises(UndoError, match=match),
    ):
        undo_latest(db)
    assert row_hashes(database) == unchanged


def test_undo_refuses_pairs_changed_after_the_run_unless_forced(synthetic):
    ids = injected_ids(synthetic)
    before = row_hashes(synthetic.database)
    edit(synthetic, RemoveMode.DELETE)
    rematch(synthetic)  # brings the deleted pairs back: undo must not overwrite them blindly
    undo_is_refused(synthetic.database, "changed after that run")
    with ColmapDatabase.open(synthetic.database, writable=True) as db:
        undo_latest(db, force=True)
    restored = row_hashes(synthetic.database)["two_view_geometries"]
    assert {k: restored[k] for k in before["two_view_geometries"]} == before["two_view_geometries"]
    assert all(i in tvg_rows(synthetic) for i in ids)


@pytest.mark.parametrize(
    "change", ["F = zeroblob(72)", "qvec = zeroblob(32)", "cols = 7", "config = 3"]
)
def test_undo_refuses_a_tombstone_given_a_geometry_since(synthetic, change):
    """Any column the tombstone set, not only the inliers, written since is a change that the
    undo would overwrite: refused without --force."""
    pair_id = min(injected_ids(synthetic))
    edit(synthetic)
    conn = sqlite3.connect(synthetic.database)
    conn.execute(f"UPDATE two_view_geometries SET {change} WHERE pair_id = ?", (pair_id,))
    conn.commit()
    conn.close()
    undo_is_refused(synthetic.database, "1 pair\\(s\\) of run 1 changed after that run")


@pytest.mark.parametrize(
    "column", ["extra INTEGER NOT NULL DEFAULT 5", '"order" INTEGER', '"my ""col""" TEXT']
)
def test_a_column_colmap_does_not_have_is_kept_by_the_edit_and_restored_by_undo(synthetic, column):
    """A column someone added to two_view_geometries: the tombstone leaves it (it may not even
    take NULL), names that need quoting work, and undo restores every row byte for byte."""
    conn = sqlite3.connect(synthetic.database)
    conn.execute(f"ALTER TABLE two_view_geometries ADD COLUMN {column}")
    conn.commit()
    conn.close()
    before = row_hashes(synthetic.database)
    assert edit(synthetic).pairs == 4
    with ColmapDatabase.open(synthetic.database, writable=True) as db:
        undo_latest(db)
    assert row_hashes(synthetic.database) == before


def test_a_constraint_colmap_does_not_have_is_a_clean_refusal(synthetic, scores_file):
    """A CHECK on the geometry that a tombstone breaks: exit 5 (content it will not edit),
    not a traceback, and nothing edited."""
    conn = sqlite3.connect(synthetic.database)
    conn.execute(
        "ALTER TABLE two_view_geometries ADD COLUMN guard INTEGER CHECK (guard IS NULL OR rows > 0)"
    )
    conn.execute("UPDATE two_view_geometries SET guard = 1")
    conn.commit()
    conn.close()
    before = row_hashes(synthetic.database)
    result = xdg_process(synthetic.database, "--scores", scores_file)
    assert result.returncode == ExitCode.NOT_COLMAP, result.stderr
    assert "refused the edit" in result.stderr and "Traceback" not in result.stderr
    assert row_hashes(synthetic.database) == before


def test_undo_refuses_a_different_database_at_the_same_path(synthetic, tmp_path):
    edit(synthetic)
    conn = sqlite3.connect(synthetic.database)
    conn.execute("UPDATE images SET name = 'renamed_' || name")
    conn.commit()
    conn.close()
    with (
        ColmapDatabase.open(synthetic.database, writable=True) as db,
        pytest.raises(UndoError, match="do not match the undo log"),
    ):
        undo_latest(db)


def test_dry_run_leaves_the_file_byte_identical(synthetic, scores_file):
    digest = file_hash(synthetic.database)
    code, out = xdg_json(synthetic.database, "--scores", scores_file, "--dry-run")
    assert code == 0 and out["dry_run"] is True and out["pairs"]["removed"] == 4
    assert file_hash(synthetic.database) == digest
    assert not undo_log_path(synthetic.database).exists()
    assert not synthetic.database.with_name(synthetic.database.name + "-wal").exists()


def test_dry_run_then_map_maps_a_copy_and_leaves_the_file_byte_identical(
    synthetic, scores_file, tmp_path
):
    digest = file_hash(synthetic.database)
    code, out = xdg_json(
        synthetic.database,
        "--scores",
        scores_file,
        "--dry-run",
        "--then-map",
        "--output",
        tmp_path / "m",
    )
    assert code == 0
    assert [m["registered"] for m in out["mapping"]["models"]] == [8, 8]
    assert file_hash(synthetic.database) == digest


@pytest.mark.parametrize("fault", ["after-undo-log", "mid-edit"])
def test_a_kill_before_commit_leaves_the_database_untouched(synthetic, scores_file, fault):
    before = row_hashes(synthetic.database)
    killed = xdg_process(
        synthetic.database, "--scores", scores_file, "-q", env={"XDG_FILTER_FAULT": fault}
    )
    assert killed.returncode == -9
    assert row_hashes(synthetic.database) == before
    # The interrupted run is settled (dropped) and a new run works and can be undone.
    result = xdg(synthetic.database, "--scores", scores_file, "-q")
    assert result.exit_code == 0
    code, out = xdg_json(synthetic.database, "--undo")
    assert code == 0 and out["runs_left"] == 0
    assert row_hashes(synthetic.database) == before


def test_a_kill_after_commit_keeps_the_whole_edit_and_it_can_be_undone(synthetic, scores_file):
    ids = injected_ids(synthetic)
    before = row_hashes(synthetic.database)
    killed = xdg_process(
        synthetic.database, "--scores", scores_file, "-q", env={"XDG_FILTER_FAULT": "after-edit"}
    )
    assert killed.returncode == -9
    rows = tvg_rows(synthetic)
    assert all(rows[i] == 0 for i in ids)  # all removed pairs, not some
    # The run is still pending (its owner died before marking it): the dry run says what the
    # real undo will do, and writes nothing.
    log_bytes = undo_log_path(synthetic.database).read_bytes()
    code, out = xdg_json(synthetic.database, "--undo", "--dry-run")
    assert code == 0 and out["pairs_to_restore"] == 4 and out["undone_run"] == 1
    assert undo_log_path(synthetic.database).read_bytes() == log_bytes
    code, out = xdg_json(synthetic.database, "--undo")
    assert code == 0 and out["pairs_restored"] == 4
    assert row_hashes(synthetic.database) == before


def test_a_corrupt_undo_log_stops_the_run_before_any_edit(synthetic, scores_file):
    undo_log_path(synthetic.database).write_text("this is not an undo log")
    before = row_hashes(synthetic.database)
    result = xdg(synthetic.database, "--scores", scores_file)
    assert result.exit_code == ExitCode.UNDO
    assert "undo log cannot be read" in result.stderr
    assert row_hashes(synthetic.database) == before


@pytest.mark.parametrize(
    "damage",
    [
        "UPDATE runs SET columns = 'not json'",
        "UPDATE runs SET tables = '[\"bogus\"]'",
        "UPDATE runs SET tables = 'null'",
        "UPDATE runs SET remove_mode = 'weird'",
        "DELETE FROM run_pairs",
        "INSERT INTO runs SELECT run_id + 1, created, state, remove_mode, tables, columns, "
        "pairs, info, owner FROM runs",
    ],
)
def test_a_damaged_undo_log_is_a_clean_refusal_for_undo_and_the_next_run(
    synthetic, scores_file, damage
):
    """A log edited by hand or damaged: --undo (and --undo --dry-run) and the next filter run
    refuse with exit 10 and a message naming the log, never a traceback; nothing changes."""
    assert xdg(synthetic.database, "--scores", scores_file, "-q").exit_code == 0
    conn = sqlite3.connect(undo_log_path(synthetic.database))
    conn.execute(damage)
    conn.commit()
    conn.close()
    before = row_hashes(synthetic.database)
    for args in (("--undo", "--dry-run"), ("--undo",)):
        result = xdg_process(synthetic.database, *args)
        assert result.returncode == ExitCode.UNDO, result.stderr
        assert "undo log" in result.stderr and "Traceback" not in result.stderr
        assert row_hashes(synthetic.database) == before
    # The next run either refuses the log in the same words or records a run of its own.
    result = xdg_process(synthetic.database, "--scores", scores_file, "-t", "0.99")
    assert "Traceback" not in result.stderr, result.stderr
    assert result.returncode in (0, ExitCode.UNDO), result.stderr


def test_a_read_only_undo_log_stops_the_run_before_any_edit(synthetic, scores_file):
    assert xdg(synthetic.database, "--scores", scores_file, "-t", "0.05").exit_code == 0
    edit(synthetic)
    undo_log_path(synthetic.database).chmod(0o444)
    before = row_hashes(synthetic.database)
    result = xdg(synthetic.database, "--scores", scores_file, "-t", "0.99")
    assert result.exit_code == ExitCode.UNDO and "read-only" in result.stderr
    assert row_hashes(synthetic.database) == before


def test_an_empty_database_is_reported_not_an_error(tmp_path):
    database = tmp_path / "empty.db"
    with pycolmap.Database.open(str(database)):
        pass
    scores = tmp_path / "none.tsv"
    scores.write_text("image1\timage2\tp_match\n")
    code, out = xdg_json(database, "--scores", scores)
    assert code == 0 and out["pairs"]["candidates"] == 0 and out["edit"] is None
