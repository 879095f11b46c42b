"""The COLMAP database: open, validate, list candidate pairs.

This module and :mod:`xdg_filter.colmap.edit` are the only places that touch SQLite. They use
Python's ``sqlite3`` rather than ``pycolmap.Database`` because the undo log must restore rows
byte for byte (blobs, NULLs and all) and an edit must be able to roll back; pycolmap's
``DatabaseTransaction`` always commits. pycolmap links its own SQLite, and the two copies do
not see each other's locks inside one process (writes were silently lost; notes §1.6), so no
``pycolmap.Database`` handle may be open in this process while a connection from here is.
"""

from __future__ import annotations

import contextlib
import functools
import os
import sqlite3
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from xdg_filter.colmap.sqlite_files import (
    Reader,
    check_can_write,
    check_is_sqlite_file,
    classify_sqlite_error,
    connect,
    open_read_only,
)
from xdg_filter.errors import NotColmap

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

    def __init__(self, path: Path, reader: Reader, writable: bool):
        self.path = path
        self.connection = reader.connection
        self.reader = reader
        self.writable = writable
        with self.reading():
            self.columns = {
                table: table_columns(self.connection, table)
                for table in ("matches", "two_view_geometries")
            }

    @classmethod
    def open(cls, path: str | os.PathLike, *, writable: bool, lock_timeout: float = 5.0):
        """Validate and open ``path``; a read-only open changes nothing on disk.

        Raises a :class:`DatabaseError` subclass (each with its exit code) for a missing,
        special, non-SQLite, corrupt, foreign, locked or read-only file.
        """
        path = Path(path)
        check_is_sqlite_file(path)
        if writable:
            check_can_write(path)
            reader = Reader(connect(path, writable=True, lock_timeout=lock_timeout))
        else:
            reader = open_read_only(path, lock_timeout)
        try:
            check_schema(reader.connection, path, writable=writable)
            if writable:
                check_not_locked(reader.connection, path)
            return cls(path, reader, writable)
        except BaseException:
            reader.close()
            raise

    def close(self) -> None:
        self.reader.close()

    def check_unchanged(self) -> None:
        """Raise :class:`DatabaseChanged` if the file changed under a snapshot read."""
        self.reader.check_unchanged(self.path)

    def __enter__(self) -> ColmapDatabase:
        return self

    def __exit__(self, exc_type, *exc) -> None:
        try:
            if exc_type is None:
                self.check_unchanged()
        finally:
            self.close()

    @property
    def note(self) -> str:
        """How a read-only open had to read the file, when that is worth telling the user."""
        return self.reader.note

    @contextlib.contextmanager
    def reading(self):
        """Turn SQLite's errors on a corrupt file into a :class:`DatabaseError` naming it."""
        try:
            yield
        except sqlite3.DatabaseError as err:
            raise classify_sqlite_error(err, self.path) from err

    def image_names(self) -> dict[int, str]:
        """image_id -> name, for every image in the database.

        Names must be non-empty text without NUL, tab or newline, and unique: scores are
        keyed by name, so an ambiguous or unprintable name is refused here, not later.
        """
        with self.reading():
            rows = self.connection.execute("SELECT image_id, name FROM images").fetchall()
        return check_image_names(rows, self.path)

    def list_pairs(self, min_inliers: int = 15) -> PairListing:
        """Candidates (``rows >= min_inliers`` in two_view_geometries), sorted by pair_id."""
        names = self.image_names()
        conn = self.connection
        with self.reading():
            rows = conn.execute(
                "SELECT t.pair_id, t.rows, t.config, coalesce(m.rows, 0) "
                "FROM two_view_geometries AS t LEFT JOIN matches AS m ON m.pair_id = t.pair_id "
                "WHERE t.rows >= ? ORDER BY t.pair_id",
                (min_inliers,),
            ).fetchall()
            (below,) = conn.execute(
                "SELECT count(*) FROM two_view_geometries WHERE rows > 0 AND rows < ?",
                (min_inliers,),
            ).fetchone()
            (unverified,) = conn.execute(
                "SELECT count(*) FROM two_view_geometries WHERE rows <= 0"
            ).fetchone()
            (matched_only,) = conn.execute(
                "SELECT count(*) FROM matches WHERE pair_id NOT IN "
                "(SELECT pair_id FROM two_view_geometries)"
            ).fetchone()
        candidates = []
        for pair_id, num_inliers, config, num_matches in rows:
            if not all(type(v) is int for v in (pair_id, num_inliers, config, num_matches)):
                raise NotColmap(
                    f"{self.path}: two_view_geometries row {pair_id!r} holds non-integer "
                    f"pair_id / rows / config ({num_inliers!r}, {config!r}); the database is "
                    "corrupt"
                )
            image_id1, image_id2 = divmod(pair_id, MAX_IMAGE_ID)
            try:
                name1, name2 = names[image_id1], names[image_id2]
            except KeyError:
                missing = [i for i in (image_id1, image_id2) if i not in names]
                raise NotColmap(
                    f"{self.path}: two_view_geometries pair_id {pair_id} names image id(s) "
                    f"{missing} that are not in the images table; the database is inconsistent"
                ) from None
            candidates.append(
                CandidatePair(
                    pair_id, image_id1, image_id2, name1, name2, num_matches, num_inliers, config
                )
            )
        return PairListing(candidates, below, unverified, matched_only)

    def check_mappable(self) -> None:
        """Refuse (:class:`NotColmap`) rows that pycolmap's mapper would read and choke on.

        The mapper trusts each row's declared size: a keypoints row claiming 10^9 rows makes it
        allocate tens of GiB (the process is killed), and a camera whose params do not fit its
        model stops it with a CHECK failure. Only the row headers are read (SQLite's
        ``length()``, no blob is loaded), so this costs a scan, not a read of the database:
        cameras (a known model, params of its size, positive width and height), images (a
        camera that exists, a frame where the database has frames), keypoints (2, 4 or 6
        float32 columns, a blob of that size) and
        two_view_geometries (uint32 pairs; F, E, H of 9 doubles, qvec of 4, tvec of 3).
        """
        conn = self.connection
        columns = set(self.columns["two_view_geometries"])
        with self.reading():
            cameras = conn.execute(
                "SELECT camera_id, model, width, height, typeof(params), length(params) "
                "FROM cameras"
            ).fetchall()
            orphans = conn.execute(
                "SELECT image_id, camera_id FROM images WHERE camera_id NOT IN "
                "(SELECT camera_id FROM cameras) LIMIT 1"
            ).fetchall()
            tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master")}
            frameless = []
            if "frame_data" in tables and conn.execute("SELECT 1 FROM frame_data").fetchone():
                # COLMAP 4 gives every image a frame (a 3.x database has no frames yet, and
                # pycolmap makes them); an image without one stops the mapper.
                frameless = conn.execute(
                    "SELECT image_id FROM images WHERE image_id NOT IN "
                    "(SELECT data_id FROM frame_data WHERE sensor_type = 0) LIMIT 1"
                ).fetchall()
            keypoints = conn.execute(
                "SELECT image_id, rows, cols, typeof(data), length(data) FROM keypoints "
                "WHERE typeof(rows) != 'integer' OR typeof(cols) != 'integer' OR rows < 0 "
                "OR coalesce(length(data), 0) != rows * cols * 4 "
                "OR (rows > 0 AND cols NOT IN (2, 4, 6)) LIMIT 1"
            ).fetchall()
            sized = [(c, n) for c, n in (("F", 72), ("E", 72), ("H", 72), ("qvec", 32),
                                         ("tvec", 24)) if c in columns]  # fmt: skip
            blobs = " OR ".join(f"coalesce(length({c}), 0) NOT IN (0, {n})" for c, n in sized)
            lengths = ", ".join(f"coalesce(length({c}), 0)" for c, _ in sized)
            geometries = conn.execute(
                f"SELECT pair_id, rows, cols, coalesce(length(data), 0), {lengths} "
                "FROM two_view_geometries "
                "WHERE typeof(rows) != 'integer' OR typeof(cols) != 'integer' OR rows < 0 "
                "OR (rows > 0 AND cols != 2) OR coalesce(length(data), 0) != rows * cols * 4 "
                f"OR {blobs} LIMIT 1"
            ).fetchall()
        for camera_id, model, width, height, kind, size in cameras:
            params = camera_num_params(model)
            if params is None:
                raise NotColmap(f"{self.path}: camera {camera_id!r} has an unknown model {model!r}")
            if kind != "blob" or size != 8 * params:
                raise NotColmap(
                    f"{self.path}: camera {camera_id} ({camera_model_name(model)}) has a params "
                    f"blob of {size} bytes where its model needs {params} doubles "
                    f"({8 * params} bytes); the database is corrupt"
                )
            if not (type(width) is int and type(height) is int and width > 0 and height > 0):
                raise NotColmap(
                    f"{self.path}: camera {camera_id} has a size of {width!r} x {height!r}"
                )
        if orphans:
            image_id, camera_id = orphans[0]
            raise NotColmap(
                f"{self.path}: image {image_id} names camera {camera_id!r}, which is not in the "
                "cameras table; the database is inconsistent"
            )
        if frameless:
            raise NotColmap(
                f"{self.path}: image {frameless[0][0]} has no frame in frame_data (COLMAP 4 "
                "gives every image one); the database is inconsistent"
            )
        if keypoints:
            image_id, rows, cols, _, size = keypoints[0]
            raise NotColmap(
                f"{self.path}: the keypoints of image {image_id} are corrupt ({rows!r} rows x "
                f"{cols!r} columns declared, a blob of {size} bytes); the mapper would read "
                "them as they claim"
            )
        if geometries:
            pair_id, rows, cols, size, *others = geometries[0]
            wrong = [
                f"{c} is a blob of {length} bytes (needs {n})"
                for (c, n), length in zip(sized, others, strict=True)
                if length not in (0, n)
            ]
            what = "; ".join(wrong) or (
                f"{rows!r} rows x {cols!r} columns declared, an inlier blob of {size} bytes"
            )
            raise NotColmap(
                f"{self.path}: two_view_geometries pair_id {pair_id} is corrupt ({what})"
            )

    def iter_two_view_geometries(
        self, pair_ids: Iterable[int] | None = None, batch: int = 10000
    ) -> Iterator[TwoViewGeometryRow]:
        """Verified inliers and stored geometry, pair by pair (all pairs with inliers if None).

        Streams in batches, so a database with 50 million inlier matches never sits in memory.
        An inlier that names a keypoint its image does not have is a corrupt row
        (:class:`NotColmap`): a flipped byte there once sized a 22 GiB array downstream.
        """
        num_keypoints = self.keypoint_counts()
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
            with self.reading():
                if chunk is None:
                    cursor = self.connection.execute(query + " WHERE rows > 0 ORDER BY pair_id")
                else:
                    marks = ",".join("?" * len(chunk))
                    cursor = self.connection.execute(
                        query + f" WHERE pair_id IN ({marks}) ORDER BY pair_id", chunk
                    )
            while rows := self.fetch(cursor, batch):
                for pair_id, n, cols, data, config, F, E, H, qvec, tvec in rows:  # noqa: N806
                    where = f"{self.path}: two_view_geometries pair_id {pair_id}"
                    inliers = blob_array(data, np.uint32, (n, cols), where)
                    if inliers is not None:
                        check_keypoint_indices(inliers, pair_id, num_keypoints, where)
                    yield TwoViewGeometryRow(
                        pair_id=pair_id,
                        inlier_matches=inliers,
                        config=config,
                        F=blob_array(F, np.float64, (3, 3), where),
                        E=blob_array(E, np.float64, (3, 3), where),
                        H=blob_array(H, np.float64, (3, 3), where),
                        qvec=blob_array(qvec, np.float64, (4,), where),
                        tvec=blob_array(tvec, np.float64, (3,), where),
                    )

    def keypoint_counts(self) -> dict[int, int]:
        """image_id -> its number of keypoints (the keypoints row's ``rows``; 0 without one)."""
        with self.reading():
            rows = self.connection.execute("SELECT image_id, rows FROM keypoints").fetchall()
        return {image_id: n for image_id, n in rows if type(n) is int and n > 0}

    def fetch(self, cursor: sqlite3.Cursor, batch: int) -> list:
        with self.reading():
            return cursor.fetchmany(batch)

    def read_keypoints(self, image_ids: Iterable[int] | None = None) -> dict[int, np.ndarray]:
        """image_id -> (N, 2) float32 keypoint positions (x, y) in pixels."""
        query = "SELECT image_id, rows, cols, data FROM keypoints"
        with self.reading():
            rows = self.connection.execute(query).fetchall()
        wanted = None if image_ids is None else set(image_ids)
        keypoints = {}
        for image_id, n, cols, data in rows:
            if wanted is None or image_id in wanted:
                where = f"{self.path}: keypoints of image {image_id}"
                array = blob_array(data, np.float32, (n, cols), where)
                if array is not None and array.shape[1] < 2:
                    raise NotColmap(f"{where}: {array.shape[1]} column(s), expected x and y")
                keypoints[image_id] = (
                    np.zeros((0, 2), np.float32) if array is None else array[:, :2].copy()
                )
        return keypoints

    def read_cameras(self) -> dict[int, CameraRow]:
        """camera_id -> model id, width, height, params (float64)."""
        with self.reading():
            rows = self.connection.execute(
                "SELECT camera_id, model, width, height, params FROM cameras"
            ).fetchall()
        cameras = {}
        for camera_id, model, width, height, params in rows:
            if not isinstance(params, bytes) or len(params) % 8:
                raise NotColmap(f"{self.path}: camera {camera_id}: corrupt params blob")
            cameras[camera_id] = CameraRow(
                model, width, height, np.frombuffer(params, np.float64).copy()
            )
        return cameras

    def image_cameras(self) -> dict[int, int]:
        """image_id -> camera_id."""
        with self.reading():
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


def camera_num_params(model) -> int | None:
    """How many params COLMAP's camera model ``model`` (an id) has; None if it has none."""
    if type(model) is not int:
        return None
    return _camera_models().get(model, (None, None))[1]


def camera_model_name(model: int) -> str:
    return _camera_models().get(model, (str(model), None))[0]


@functools.cache
def _camera_models() -> dict[int, tuple[str, int]]:
    """id -> (name, number of params), from pycolmap itself (no pycolmap handle is opened)."""
    import pycolmap

    models = {}
    for model in pycolmap.CameraModelId.__members__.values():
        try:
            camera = pycolmap.Camera.create_from_model_id(1, model, 1.0, 1, 1)
        except (ValueError, RuntimeError):  # INVALID
            continue
        models[int(model.value)] = (model.name, len(camera.params))
    return models


def check_keypoint_indices(
    inliers: np.ndarray, pair_id: int, num_keypoints: dict[int, int], where: str
) -> None:
    """Refuse inlier matches that name keypoints beyond their images' keypoint counts."""
    if inliers.shape[0] == 0:
        return
    if inliers.shape[1] != 2:
        raise NotColmap(f"{where}: {inliers.shape[1]} inlier columns where COLMAP writes 2")
    for column, image_id in enumerate(divmod(pair_id, MAX_IMAGE_ID)):
        largest = int(inliers[:, column].max())
        have = num_keypoints.get(image_id, 0)
        if largest >= have:
            raise NotColmap(
                f"{where}: an inlier match names keypoint {largest} of image {image_id}, which "
                f"has {have} keypoints; the database is corrupt"
            )


def blob_array(
    blob: bytes | None, dtype, shape: tuple[int, ...], where: str = "blob"
) -> np.ndarray | None:
    """A COLMAP blob as a numpy array (row-major), or None for NULL / empty.

    A blob whose size does not fit its rows x cols (a corrupt or hand-edited row) is a
    :class:`NotColmap` error naming ``where``, never a numpy traceback.
    """
    if blob is None or (isinstance(blob, bytes) and len(blob) == 0):
        return None
    expected = int(np.prod(shape)) * np.dtype(dtype).itemsize if shape else 0
    if (
        not isinstance(blob, bytes)
        or not all(type(n) is int and n >= 0 for n in shape)
        or len(blob) != expected
    ):
        size = len(blob) if isinstance(blob, bytes) else type(blob).__name__
        raise NotColmap(
            f"{where}: corrupt blob ({size} bytes where shape {shape} of {np.dtype(dtype)} "
            f"needs {expected})"
        )
    return np.frombuffer(blob, dtype=dtype).reshape(shape)


def check_image_names(rows: list[tuple], path: Path) -> dict[int, str]:
    names: dict[int, str] = {}
    seen: dict[str, int] = {}
    for image_id, name in rows:
        if type(image_id) is not int:
            raise NotColmap(f"{path}: images has a non-integer image_id {image_id!r}")
        if not isinstance(name, str) or not name or any(c in name for c in "\0\t\n\r"):
            raise NotColmap(
                f"{path}: image {image_id} has the name {name!r}; image names must be "
                "non-empty text without NUL, tab or newline (scores are keyed by name)"
            )
        if name in seen:
            raise NotColmap(
                f"{path}: images {seen[name]} and {image_id} share the name {name!r}; names "
                "must be unique (COLMAP's own schema requires it)"
            )
        names[image_id], seen[name] = name, image_id
    return names


def table_columns(connection: sqlite3.Connection, table: str) -> list[str]:
    return [row[1] for row in connection.execute(f"PRAGMA table_info({table})")]


def check_schema(connection: sqlite3.Connection, path: Path, *, writable: bool = False) -> None:
    """The COLMAP tables as tables (not views), with the columns we read; to edit, no triggers
    on the tables the edit and undo write (a trigger would change rows the undo log never
    saw)."""
    try:
        objects = connection.execute("SELECT type, name, tbl_name FROM sqlite_master").fetchall()
        problems = []
        tables = {name for kind, name, _ in objects if kind == "table"}
        views = {name for kind, name, _ in objects if kind == "view"}
        missing_tables = sorted(set(REQUIRED_COLUMNS) - tables)
        if missing_tables:
            shown = [f"{t} (a view)" if t in views else t for t in missing_tables]
            raise NotColmap(
                f"{path}: an SQLite file but not a COLMAP database: missing table(s) "
                f"{', '.join(shown)}"
            )
        for table, required in REQUIRED_COLUMNS.items():
            missing = required - set(table_columns(connection, table))
            if missing:
                problems.append(f"{table} lacks {', '.join(sorted(missing))}")
    except sqlite3.DatabaseError as err:
        raise classify_sqlite_error(err, path) from err
    if problems:
        raise NotColmap(
            f"{path}: unexpected COLMAP schema ({'; '.join(problems)}); this tool reads "
            "databases written by COLMAP 3.6 or newer"
        )
    triggers = sorted(
        f"{name} (on {table})"
        for kind, name, table in objects
        if kind == "trigger" and table in ("matches", "two_view_geometries")
    )
    if writable and triggers:
        raise NotColmap(
            f"{path}: trigger(s) {', '.join(triggers)} would run during the edit or undo and "
            "change rows that the undo log cannot restore; COLMAP defines none. Drop them, or "
            "use --dry-run"
        )


def check_not_locked(connection: sqlite3.Connection, path: Path) -> None:
    """Fail now, not after an hour of scoring, when another process holds the write lock."""
    try:
        connection.execute("BEGIN IMMEDIATE")
        connection.execute("ROLLBACK")
    except sqlite3.OperationalError as err:
        raise classify_sqlite_error(err, path) from err
