"""Opening and validating a COLMAP database, and listing candidate pairs."""

from __future__ import annotations

import os
import sqlite3
import subprocess
import sys
import time

import pycolmap
import pytest

from xdg_filter.colmap.database import ColmapDatabase, image_pair_to_pair_id
from xdg_filter.errors import DatabaseError, ExitCode


def set_inliers(database, pair_id: int, rows: int) -> None:
    conn = sqlite3.connect(database)
    conn.execute("UPDATE two_view_geometries SET rows = ? WHERE pair_id = ?", (rows, pair_id))
    conn.commit()
    conn.close()


def test_candidates_are_verified_pairs_with_at_least_min_inliers(synthetic):
    with ColmapDatabase.open(synthetic.database, writable=False) as db:
        listing = db.list_pairs(min_inliers=15)
        pair = listing.candidates[0]
    set_inliers(synthetic.database, pair.pair_id, 14)
    with ColmapDatabase.open(synthetic.database, writable=False) as db:
        after = db.list_pairs(min_inliers=15)
        assert pair.pair_id not in {c.pair_id for c in after.candidates}
        assert after.below_min_inliers == 1
        assert len(after.candidates) == len(listing.candidates) - 1
        assert pair.pair_id in {c.pair_id for c in db.list_pairs(min_inliers=14).candidates}


def test_candidate_carries_ids_names_matches_inliers_and_config(synthetic):
    with ColmapDatabase.open(synthetic.database, writable=False) as db:
        listing = db.list_pairs()
    with pycolmap.Database.open(str(synthetic.database)) as db:
        for c in listing.candidates[:5]:
            assert c.image_id1 < c.image_id2
            assert c.pair_id == pycolmap.image_pair_to_pair_id(c.image_id1, c.image_id2)
            assert c.name1 == db.read_image(c.image_id1).name
            assert c.num_matches == len(db.read_matches(c.image_id1, c.image_id2))
            g = db.read_two_view_geometry(c.image_id1, c.image_id2)
            assert c.num_inliers == len(g.inlier_matches)
            assert c.config == int(g.config)


def test_pairs_without_inliers_are_counted_as_unverified(synthetic):
    with ColmapDatabase.open(synthetic.database, writable=False) as db:
        first = db.list_pairs().candidates[0]
    set_inliers(synthetic.database, first.pair_id, 0)
    with ColmapDatabase.open(synthetic.database, writable=False) as db:
        assert db.list_pairs().unverified == 1


def test_pair_id_formula_matches_pycolmap():
    for a, b in [(1, 2), (7, 3), (100, 2147483646)]:
        assert image_pair_to_pair_id(a, b) == pycolmap.image_pair_to_pair_id(a, b)


def expect_refusal(path, code, writable=True, words=()):
    with pytest.raises(DatabaseError) as info:
        ColmapDatabase.open(path, writable=writable)
    assert info.value.code == code
    for word in words:
        assert word in str(info.value)
    return info.value


def test_missing_file_is_refused(tmp_path):
    expect_refusal(tmp_path / "nope.db", ExitCode.DATABASE_MISSING, words=["no such file"])
    assert not (tmp_path / "nope.db").exists()  # never created, unlike pycolmap's open


def test_folder_is_refused(tmp_path):
    expect_refusal(tmp_path, ExitCode.NOT_SQLITE, words=["folder"])


def test_text_file_is_refused_as_not_sqlite(tmp_path):
    path = tmp_path / "database.db"
    path.write_text("not a database at all\n")
    expect_refusal(path, ExitCode.NOT_SQLITE, words=["not an SQLite file"])


def test_empty_file_is_refused(tmp_path):
    path = tmp_path / "database.db"
    path.write_bytes(b"")
    expect_refusal(path, ExitCode.NOT_SQLITE, words=["empty"])


def test_sqlite_file_without_colmap_tables_is_refused(tmp_path):
    path = tmp_path / "other.db"
    conn = sqlite3.connect(path)
    conn.execute("CREATE TABLE songs (id INTEGER, title TEXT)")
    conn.commit()
    conn.close()
    expect_refusal(
        path, ExitCode.NOT_COLMAP, words=["not a COLMAP database", "two_view_geometries"]
    )


def test_colmap_database_with_wrong_schema_is_refused(synthetic):
    conn = sqlite3.connect(synthetic.database)
    conn.execute("ALTER TABLE two_view_geometries DROP COLUMN config")
    conn.commit()
    conn.close()
    expect_refusal(synthetic.database, ExitCode.NOT_COLMAP, words=["config"])


def test_pair_naming_an_unknown_image_is_an_error(synthetic):
    conn = sqlite3.connect(synthetic.database)
    conn.execute("DELETE FROM images WHERE image_id = 1")
    conn.commit()
    conn.close()
    with (
        ColmapDatabase.open(synthetic.database, writable=False) as db,
        pytest.raises(DatabaseError),
    ):
        db.list_pairs()


def test_read_only_file_is_refused_unless_reading(synthetic):
    os.chmod(synthetic.database, 0o444)
    expect_refusal(synthetic.database, ExitCode.DATABASE_READ_ONLY, words=["--dry-run"])
    with ColmapDatabase.open(synthetic.database, writable=False) as db:
        assert db.list_pairs().candidates


def hold_write_lock(database):
    """A separate process that holds the database's write lock until killed."""
    code = (
        "import sqlite3, sys, time\n"
        f"c = sqlite3.connect({str(database)!r}, isolation_level=None)\n"
        "c.execute('BEGIN IMMEDIATE')\n"
        "print('locked', flush=True)\n"
        "time.sleep(60)\n"
    )
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "locked"
    return holder


def test_database_locked_by_another_process_is_refused(synthetic):
    holder = hold_write_lock(synthetic.database)
    try:
        start = time.perf_counter()
        with pytest.raises(DatabaseError) as info:
            ColmapDatabase.open(synthetic.database, writable=True, lock_timeout=0.2)
        assert info.value.code == ExitCode.DATABASE_LOCKED
        assert "locked by another process" in str(info.value)
        assert time.perf_counter() - start < 5
        # Reading (a dry run) still works while COLMAP writes.
        with ColmapDatabase.open(synthetic.database, writable=False) as db:
            assert db.list_pairs().candidates
    finally:
        holder.kill()
        holder.wait()


@pytest.mark.parametrize("folder", ["with space", "ünïcødé ✓"])
def test_paths_with_spaces_and_non_ascii_open(tmp_path, folder):
    from helpers.synthetic import build_synthetic_doppelgangers

    scene = build_synthetic_doppelgangers(tmp_path / folder, name="my data base.db")
    with ColmapDatabase.open(scene.database, writable=True) as db:
        assert len(db.list_pairs().candidates) == 60


def test_geometry_keypoint_and_camera_readers_agree_with_pycolmap(synthetic):
    import numpy as np

    with ColmapDatabase.open(synthetic.database, writable=False) as db:
        rows = list(db.iter_two_view_geometries())
        some = list(db.iter_two_view_geometries([r.pair_id for r in rows[:5]], batch=2))
        keypoints = db.read_keypoints()
        cameras = db.read_cameras()
        image_cameras = db.image_cameras()
    assert [r.pair_id for r in some] == [r.pair_id for r in rows[:5]]
    with pycolmap.Database.open(str(synthetic.database)) as pdb:
        for row in rows[:5]:
            g = pdb.read_two_view_geometry(*pycolmap.pair_id_to_image_pair(row.pair_id))
            assert np.array_equal(g.inlier_matches, row.inlier_matches)
            assert np.allclose(g.F, row.F) and row.config == int(g.config)
        for image in pdb.read_all_images():
            assert np.array_equal(
                pdb.read_keypoints(image.image_id)[:, :2], keypoints[image.image_id]
            )
            camera = pdb.read_camera(image.camera_id)
            assert image_cameras[image.image_id] == image.camera_id
            assert np.allclose(cameras[image.camera_id].params, camera.params)


MAPPER_CORRUPTIONS = {
    # what the mapper would trust: 10^9 keypoints is tens of GiB allocated, then killed
    "keypoint rows": ("UPDATE keypoints SET rows = 1000000000 WHERE image_id = 1", "keypoints"),
    "keypoint columns": ("UPDATE keypoints SET cols = 1000 WHERE image_id = 1", "keypoints"),
    "keypoint rows as text": ("UPDATE keypoints SET rows = 'many' WHERE image_id = 1", "keypoints"),
    "camera params": ("UPDATE cameras SET params = x'00' WHERE camera_id = 1", "params blob"),
    "camera model": ("UPDATE cameras SET model = 99 WHERE camera_id = 1", "unknown model"),
    "camera size": ("UPDATE cameras SET width = 0 WHERE camera_id = 1", "a size of 0"),
    "image camera": ("UPDATE images SET camera_id = 99 WHERE image_id = 1", "camera 99"),
    "image frame": ("UPDATE frame_data SET data_id = 999 WHERE data_id = 1", "no frame"),
    "inlier rows": (
        "UPDATE two_view_geometries SET rows = 1000000000 WHERE pair_id = "
        "(SELECT min(pair_id) FROM two_view_geometries WHERE rows > 0)",
        "1000000000 rows",
    ),
    "F blob": (
        "UPDATE two_view_geometries SET F = x'00' WHERE pair_id = "
        "(SELECT min(pair_id) FROM two_view_geometries WHERE rows > 0)",
        "F is a blob of 1 bytes",
    ),
}


def test_a_healthy_database_is_mappable(synthetic):
    with ColmapDatabase.open(synthetic.database, writable=False) as db:
        db.check_mappable()


@pytest.mark.parametrize("case", sorted(MAPPER_CORRUPTIONS))
def test_rows_the_mapper_would_choke_on_are_refused_by_name(synthetic, case):
    statement, message = MAPPER_CORRUPTIONS[case]
    conn = sqlite3.connect(synthetic.database)
    conn.execute(statement)
    conn.commit()
    conn.close()
    with ColmapDatabase.open(synthetic.database, writable=False) as db:
        db.list_pairs()  # what a filter run reads itself is still fine
        with pytest.raises(DatabaseError, match=message) as refused:
            db.check_mappable()
    assert refused.value.code == ExitCode.NOT_COLMAP
    assert str(synthetic.database) in str(refused.value)


@pytest.mark.parametrize("column", [0, 1])
def test_an_inlier_naming_a_keypoint_its_image_lacks_is_refused_on_read(synthetic, column):
    """A flipped byte there once sized a 22 GiB array in the geometric scorer."""
    import numpy as np

    conn = sqlite3.connect(synthetic.database)
    pair_id, rows, cols, data = conn.execute(
        "SELECT pair_id, rows, cols, data FROM two_view_geometries WHERE rows > 0 "
        "ORDER BY pair_id LIMIT 1"
    ).fetchone()
    inliers = np.frombuffer(data, np.uint32).reshape(rows, cols).copy()
    inliers[0, column] = 3_000_000_000
    conn.execute(
        "UPDATE two_view_geometries SET data = ? WHERE pair_id = ?", (inliers.tobytes(), pair_id)
    )
    conn.commit()
    conn.close()
    image_id = divmod(pair_id, 2147483647)[column]
    refused = pytest.raises(DatabaseError, match=f"keypoint 3000000000 of image {image_id}")
    with ColmapDatabase.open(synthetic.database, writable=False) as db, refused:
        list(db.iter_two_view_geometries())
    result = subprocess.run(
        [sys.executable, "-m", "xdg_filter", str(synthetic.database), "--scorer", "geometric"],
        capture_output=True,
        text=True,
    )
    assert result.returncode == ExitCode.NOT_COLMAP, result.stderr
    assert "Traceback" not in result.stderr
