"""The COLMAP database: open, validate, list candidate pairs.

This module and :mod:`xdg_filter.colmap.edit` are the only places that touch SQLite. They use
Python's ``sqlite3`` rather than ``pycolmap.Database`` because the undo log must restore rows
byte for byte (blobs, NULLs and all) and an edit must be able to roll back; pycolmap's
``DatabaseTransaction`` always commits. pycolmap links its own SQLite, and the two copies do
not see each other's locks inside one process (writes were silently lost; notes §1.6), so no
``pycolmap.Database`` handle may be open in this process while a connection from here is.
"""

from __future__ import annotations

import os
import sqlite3
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from xdg_filter.errors import DatabaseError, ExitCode

SQLITE_MAGIC = b"SQLite format 3\x00"

# pair_id = MAX_IMAGE_ID * min(id) + max(id) (COLMAP's database.h).
MAX_IMAGE_ID = 2147483647

# Columns an edit reads or writes. qvec/tvec (COLMAP >= 3.7) and camera1/camera2 (COLMAP 4)
# are optional: the undo log copies whatever columns the table has.
REQUIRED_COLUMNS = {
    "images": {"image_id", "name", "camera_id"},
    "cameras": {"camera_id"},
    "matches": {"pair_id", "rows", "cols", "data"},
    "two_view_geometries": {"pair_id", "rows", "cols", "data", "config", "F", "E", "H"},
}

# TwoViewGeometryConfiguration.DEGENERATE: what COLMAP itself writes for a pair that fails
# verification (rows=0, data NULL). The matchers skip a pair that has both a matches row and a
# two_view_geometries row, so such a tombstone survives a re-run matcher (notes §1.5).
CONFIG_DEGENERATE = 1


def pair_id_to_image_pair(pair_id: int) -> tuple[int, int]:
    return pair_id // MAX_IMAGE_ID, pair_id % MAX_IMAGE_ID


def image_pair_to_pair_id(image_id1: int, image_id2: int) -> int:
    a, b = sorted((image_id1, image_id2))
    return MAX_IMAGE_ID * a + b


class CandidatePair(NamedTuple):
    """A verified pair with at least ``min_inliers`` inliers: what a scorer scores.

    ``image_id1 < image_id2`` as in COLMAP's pair_id; ``config`` is the raw
    ``TwoViewGeometryConfiguration`` value. (A NamedTuple: a million of them are built in
    under a second, three times faster than a frozen dataclass.)
    """

    pair_id: int
    image_id1: int
    image_id2: int
    name1: str
    name2: str
    num_matches: int
    num_inliers: int
    config: int


@dataclass(frozen=True)
class PairListing:
    """Every pair of the database, sorted into what filtering does with it."""

    candidates: list[CandidatePair]
    below_min_inliers: int  # verified, 0 < inliers < min_inliers: counted, never scored
    unverified: int  # a two_view_geometries row with no inliers (failed, or a tombstone)
    matched_only: int  # raw matches but no two_view_geometries row


class ColmapDatabase:
    """A validated COLMAP database file, opened with ``sqlite3``.

    Open with :meth:`open`; ``writable=False`` opens it read-only (the file stays
    byte-identical), ``writable=True`` checks first that an edit can take the write lock.
    """

    def __init__(self, path: Path, connection: sqlite3.Connection, writable: bool):
        self.path = path
        self.connection = connection
        self.writable = writable
        self.columns = {
            table: table_columns(connection, table) for table in ("matches", "two_view_geometries")
        }

    @classmethod
    def open(cls, path: str | os.PathLike, *, writable: bool, lock_timeout: float = 5.0):
        path = Path(path)
        check_is_sqlite_file(path)
        if writable:
            check_can_write(path)
        connection = connect(path, writable=writable, lock_timeout=lock_timeout)
        try:
            check_schema(connection, path)
            if writable:
                check_not_locked(connection, path)
        except BaseException:
            connection.close()
            raise
        return cls(path, connection, writable)

    def close(self) -> None:
        self.connection.close()

    def __enter__(self) -> ColmapDatabase:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def image_names(self) -> dict[int, str]:
        """image_id -> name, for every image in the database."""
        return dict(self.connection.execute("SELECT image_id, name FROM images"))

    def list_pairs(self, min_inliers: int = 15) -> PairListing:
        """Candidates (``rows >= min_inliers`` in two_view_geometries), sorted by pair_id."""
        names = self.image_names()
        conn = self.connection
        rows = conn.execute(
            "SELECT t.pair_id, t.rows, t.config, coalesce(m.rows, 0) "
            "FROM two_view_geometries AS t LEFT JOIN matches AS m ON m.pair_id = t.pair_id "
            "WHERE t.rows >= ? ORDER BY t.pair_id",
            (min_inliers,),
        ).fetchall()
        candidates = []
        for pair_id, num_inliers, config, num_matches in rows:
            image_id1, image_id2 = divmod(pair_id, MAX_IMAGE_ID)
            try:
                name1, name2 = names[image_id1], names[image_id2]
            except KeyError:
                missing = [i for i in (image_id1, image_id2) if i not in names]
                raise DatabaseError(
                    f"{self.path}: two_view_geometries pair_id {pair_id} names image id(s) "
                    f"{missing} that are not in the images table; the database is inconsistent"
                ) from None
            candidates.append(
                CandidatePair(
                    pair_id, image_id1, image_id2, name1, name2, num_matches, num_inliers, config
                )
            )
        (below,) = conn.execute(
            "SELECT count(*) FROM two_view_geometries WHERE rows > 0 AND rows < ?", (min_inliers,)
        ).fetchone()
        (unverified,) = conn.execute(
            "SELECT count(*) FROM two_view_geometries WHERE rows <= 0"
        ).fetchone()
        (matched_only,) = conn.execute(
            "SELECT count(*) FROM matches WHERE pair_id NOT IN "
            "(SELECT pair_id FROM two_view_geometries)"
        ).fetchone()
        return PairListing(candidates, below, unverified, matched_only)

    def iter_two_view_geometries(
        self, pair_ids: Iterable[int] | None = None, batch: int = 10000
    ) -> Iterator[TwoViewGeometryRow]:
        """Verified inliers and stored geometry, pair by pair (all pairs with inliers if None).

        Streams in batches, so a database with 50 million inlier matches never sits in memory.
        """
        columns = set(self.columns["two_view_geometries"])
        pose = "qvec, tvec" if {"qvec", "tvec"} <= columns else "NULL, NULL"
        query = (
            f"SELECT pair_id, rows, cols, data, config, F, E, H, {pose} FROM two_view_geometries"
        )
        if pair_ids is None:
            chunks: Iterable[list[int] | None] = [None]
        else:
            ids = sorted(set(pair_ids))
            chunks = (ids[k : k + batch] for k in range(0, len(ids), batch))
        for chunk in chunks:
            if chunk is None:
                cursor = self.connection.execute(query + " WHERE rows > 0 ORDER BY pair_id")
            else:
                marks = ",".join("?" * len(chunk))
                cursor = self.connection.execute(
                    query + f" WHERE pair_id IN ({marks}) ORDER BY pair_id", chunk
                )
            while rows := cursor.fetchmany(batch):
                for pair_id, n, cols, data, config, F, E, H, qvec, tvec in rows:  # noqa: N806
                    yield TwoViewGeometryRow(
                        pair_id=pair_id,
                        inlier_matches=blob_array(data, np.uint32, (n, cols)),
                        config=config,
                        F=blob_array(F, np.float64, (3, 3)),
                        E=blob_array(E, np.float64, (3, 3)),
                        H=blob_array(H, np.float64, (3, 3)),
                        qvec=blob_array(qvec, np.float64, (4,)),
                        tvec=blob_array(tvec, np.float64, (3,)),
                    )

    def read_keypoints(self, image_ids: Iterable[int] | None = None) -> dict[int, np.ndarray]:
        """image_id -> (N, 2) float32 keypoint positions (x, y) in pixels."""
        query = "SELECT image_id, rows, cols, data FROM keypoints"
        rows = self.connection.execute(query).fetchall()
        wanted = None if image_ids is None else set(image_ids)
        keypoints = {}
        for image_id, n, cols, data in rows:
            if wanted is None or image_id in wanted:
                array = blob_array(data, np.float32, (n, cols))
                keypoints[image_id] = (
                    np.zeros((0, 2), np.float32) if array is None else array[:, :2].copy()
                )
        return keypoints

    def read_cameras(self) -> dict[int, CameraRow]:
        """camera_id -> model id, width, height, params (float64)."""
        return {
            camera_id: CameraRow(model, width, height, np.frombuffer(params, np.float64).copy())
            for camera_id, model, width, height, params in self.connection.execute(
                "SELECT camera_id, model, width, height, params FROM cameras"
            )
        }

    def image_cameras(self) -> dict[int, int]:
        """image_id -> camera_id."""
        return dict(self.connection.execute("SELECT image_id, camera_id FROM images"))


class TwoViewGeometryRow(NamedTuple):
    """One two_view_geometries row decoded; absent geometry is None."""

    pair_id: int
    inlier_matches: np.ndarray | None  # (M, 2) uint32 keypoint indices into image1, image2
    config: int
    F: np.ndarray | None  # noqa: N815 - COLMAP's names
    E: np.ndarray | None  # noqa: N815
    H: np.ndarray | None  # noqa: N815
    qvec: np.ndarray | None  # cam2_from_cam1 rotation (w, x, y, z)
    tvec: np.ndarray | None


class CameraRow(NamedTuple):
    model: int  # COLMAP CameraModelId (0 SIMPLE_PINHOLE, 1 PINHOLE, 2 SIMPLE_RADIAL, ...)
    width: int
    height: int
    params: np.ndarray


def blob_array(blob: bytes | None, dtype, shape: tuple[int, ...]) -> np.ndarray | None:
    """A COLMAP blob as a numpy array (row-major), or None for NULL / empty."""
    if blob is None or len(blob) == 0:
        return None
    return np.frombuffer(blob, dtype=dtype).reshape(shape)


def table_columns(connection: sqlite3.Connection, table: str) -> list[str]:
    return [row[1] for row in connection.execute(f"PRAGMA table_info({table})")]


def check_is_sqlite_file(path: Path) -> None:
    if not path.exists():
        raise DatabaseError(f"{path}: no such file", ExitCode.DATABASE_MISSING)
    if path.is_dir():
        raise DatabaseError(
            f"{path}: is a folder, not a COLMAP database file (pass the database.db inside it)",
            ExitCode.NOT_SQLITE,
        )
    try:
        with open(path, "rb") as handle:
            header = handle.read(len(SQLITE_MAGIC))
    except PermissionError as err:
        raise DatabaseError(
            f"{path}: cannot read the file ({err.strerror})", ExitCode.NOT_SQLITE
        ) from None
    if header != SQLITE_MAGIC:
        what = "an empty file" if not header else "not an SQLite file"
        raise DatabaseError(
            f"{path}: {what}, so not a COLMAP database (expected a database.db written by "
            "colmap feature_extractor / pycolmap)",
            ExitCode.NOT_SQLITE,
        )


def is_read_only(path: Path) -> bool:
    """Not writable by us, or without any write bit.

    The write bits are checked too: root may write anywhere, but a file someone made read-only
    (chmod a-w) is a statement we respect, as `rm` does.
    """
    return not os.access(path, os.W_OK) or not path.stat().st_mode & 0o222


def check_can_write(path: Path) -> None:
    # SQLite in WAL mode also creates database.db-wal / -shm beside the file, and the undo log
    # goes there too, so the folder must be writable as well as the file.
    if is_read_only(path):
        raise DatabaseError(
            f"{path}: the file is read-only; make it writable or use --dry-run to score and "
            "report without editing",
            ExitCode.DATABASE_READ_ONLY,
        )
    if not os.access(path.parent if str(path.parent) else Path("."), os.W_OK | os.X_OK):
        raise DatabaseError(
            f"{path.parent}: the folder is read-only, so neither SQLite's journal nor the undo "
            "log can be written beside the database; use --dry-run, or copy the database to a "
            "writable place",
            ExitCode.DATABASE_READ_ONLY,
        )


def connect(path: Path, *, writable: bool, lock_timeout: float) -> sqlite3.Connection:
    uri = path.resolve().as_uri()
    if not writable:
        # Read-only must leave no trace: in WAL mode even a read-only connection creates
        # database.db-wal and -shm and cannot remove them. With no -wal file present, no
        # process has the database open, so it is safe to read it as immutable (no locks,
        # no side files). Otherwise another process is writing: read through its WAL.
        wal = path.with_name(path.name + "-wal")
        uri += "?mode=ro" if wal.exists() else "?mode=ro&immutable=1"
    try:
        connection = sqlite3.connect(uri, uri=True, timeout=lock_timeout, isolation_level=None)
        connection.execute("SELECT count(*) FROM sqlite_master").fetchone()
    except sqlite3.DatabaseError as err:
        raise classify_sqlite_error(err, path) from err
    if writable:
        # COLMAP runs with synchronous=OFF (a per-connection setting). An edit must survive a
        # power cut once it reports success, so ours syncs the WAL on commit.
        connection.execute("PRAGMA synchronous=FULL")
    return connection


def classify_sqlite_error(err: sqlite3.Error, path: Path) -> DatabaseError:
    text = str(err)
    if "locked" in text or "busy" in text:
        return DatabaseError(
            f"{path}: the database is locked by another process (a running COLMAP matcher or "
            "mapper?); wait for it to finish and try again",
            ExitCode.DATABASE_LOCKED,
        )
    if "readonly" in text or "read-only" in text:
        return DatabaseError(
            f"{path}: cannot write to the database ({text}); use --dry-run to only score",
            ExitCode.DATABASE_READ_ONLY,
        )
    if "not a database" in text or "malformed" in text:
        return DatabaseError(f"{path}: not a valid SQLite database ({text})", ExitCode.NOT_SQLITE)
    return DatabaseError(f"{path}: SQLite error: {text}", ExitCode.NOT_COLMAP)


def check_schema(connection: sqlite3.Connection, path: Path) -> None:
    try:
        tables = {row[0] for row in connection.execute("SELECT name FROM sqlite_master")}
    except sqlite3.DatabaseError as err:
        raise classify_sqlite_error(err, path) from err
    missing_tables = sorted(set(REQUIRED_COLUMNS) - tables)
    if missing_tables:
        raise DatabaseError(
            f"{path}: an SQLite file but not a COLMAP database: missing table(s) "
            f"{', '.join(missing_tables)}",
            ExitCode.NOT_COLMAP,
        )
    problems = []
    for table, required in REQUIRED_COLUMNS.items():
        missing = required - set(table_columns(connection, table))
        if missing:
            problems.append(f"{table} lacks {', '.join(sorted(missing))}")
    if problems:
        raise DatabaseError(
            f"{path}: unexpected COLMAP schema ({'; '.join(problems)}); this tool reads "
            "databases written by COLMAP 3.6 or newer",
            ExitCode.NOT_COLMAP,
        )


def check_not_locked(connection: sqlite3.Connection, path: Path) -> None:
    """Fail now, not after an hour of scoring, when another process holds the write lock."""
    try:
        connection.execute("BEGIN IMMEDIATE")
        connection.execute("ROLLBACK")
    except sqlite3.OperationalError as err:
        raise classify_sqlite_error(err, path) from err
