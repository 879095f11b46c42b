"""Read-only queries for the report: inliers, keypoints, the undo log's runs, the score store.

Every connection here is opened read-only (``mode=ro``, immutable when no writer is active:
:func:`xdg_filter.colmap.database.connect`), so writing a report never changes, locks or
leaves a side file beside the database. No ``pycolmap.Database`` handle may be open in this
process meanwhile (notes §1.6); the report reads models from their folders only.

After an edit the removed pairs' inliers are gone from the database (a tombstone has 0 rows);
the undo log still holds every edited row as it was (``saved_two_view_geometries``), so the
inliers of a removed pair are read from there.
"""

from __future__ import annotations

import contextlib
import json
import sqlite3
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from xdg_filter.colmap.database import MAX_IMAGE_ID, TwoViewGeometryRow, blob_array
from xdg_filter.colmap.sqlite_files import Reader, open_read_only

BATCH = 500  # pair ids per IN (...) query: well under SQLite's 32766 host parameters


@contextlib.contextmanager
def read_only(path: Path) -> Iterator[sqlite3.Connection]:
    reader = open_read_only(Path(path), lock_timeout=5.0)
    try:
        yield reader.connection
    finally:
        reader.close()


def _batches(ids: Iterable[int]) -> Iterator[list[int]]:
    ids = sorted(set(int(i) for i in ids))
    for start in range(0, len(ids), BATCH):
        yield ids[start : start + BATCH]


def _tables(connection: sqlite3.Connection) -> set[str]:
    return {row[0] for row in connection.execute("SELECT name FROM sqlite_master")}


@dataclass(frozen=True)
class Run:
    """One run of the undo log: what it removed, and with which scores."""

    run_id: int
    created: str
    state: str  # 'pending', 'applied' or 'undone'
    remove_mode: str
    tables: tuple[str, ...]
    info: dict
    removed: dict[int, tuple[str, str, int, float | None]]  # pair_id -> names, inliers, p
    kept: dict[int, float] | None = None  # p of the scored pairs it kept; None: not recorded


def latest_applied_run(undo_log: Path) -> Run | None:
    """The newest run still applied (what the database shows now), or None."""
    if not Path(undo_log).is_file():
        return None
    with read_only(undo_log) as conn:
        if not {"runs", "run_pairs"} <= _tables(conn):
            return None
        row = conn.execute(
            "SELECT run_id, created, state, remove_mode, tables, info FROM runs "
            "WHERE state = 'applied' ORDER BY run_id DESC LIMIT 1"
        ).fetchone()
        if row is None:
            return None
        run_id, created, state, mode, tables, info = row
        removed = {
            pair_id: (image1, image2, inliers, p_match)
            for pair_id, image1, image2, inliers, p_match in conn.execute(
                "SELECT pair_id, image1, image2, inliers, p_match FROM run_pairs "
                "WHERE run_id = ? ORDER BY pair_id",
                (run_id,),
            )
        }
        info = json.loads(info)
        kept = None
        # A run logged before the kept scores were recorded has no count in its info.
        if "kept_scores" in info and "run_kept" in _tables(conn):
            kept = dict(
                conn.execute("SELECT pair_id, p_match FROM run_kept WHERE run_id = ?", (run_id,))
            )
    return Run(run_id, created, state, mode, tuple(json.loads(tables)), info, removed, kept)


def count_runs(undo_log: Path) -> dict[str, int]:
    """Runs per state ({} without an undo log)."""
    if not Path(undo_log).is_file():
        return {}
    with read_only(undo_log) as conn:
        if "runs" not in _tables(conn):
            return {}
        return dict(conn.execute("SELECT state, count(*) FROM runs GROUP BY state"))


def saved_geometries(undo_log: Path, run_id: int, pair_ids: Iterable[int]) -> dict[int, dict]:
    """The two_view_geometries rows that run ``run_id`` changed, as they were before it."""
    rows: dict[int, dict] = {}
    with read_only(undo_log) as conn:
        columns = [r[1] for r in conn.execute("PRAGMA table_info(saved_two_view_geometries)")]
        if not columns:
            return rows
        for chunk in _batches(pair_ids):
            marks = ",".join("?" * len(chunk))
            cursor = conn.execute(
                f"SELECT * FROM saved_two_view_geometries WHERE run_id = ? "
                f"AND pair_id IN ({marks})",
                [run_id, *chunk],
            )
            for values in cursor:
                row = dict(zip(columns, values, strict=True))
                rows[row["pair_id"]] = row
    return rows


def _decode(row: dict) -> TwoViewGeometryRow:
    def matrix(name, shape):
        return blob_array(row.get(name), np.float64, shape)

    return TwoViewGeometryRow(
        pair_id=row["pair_id"],
        inlier_matches=blob_array(row["data"], np.uint32, (row["rows"], row["cols"])),
        config=row["config"],
        F=matrix("F", (3, 3)),
        E=matrix("E", (3, 3)),
        H=matrix("H", (3, 3)),
        qvec=matrix("qvec", (4,)),
        tvec=matrix("tvec", (3,)),
    )


class PreEditGeometries:
    """The two-view geometries as they were before the run's edit, read-only.

    Rows the run changed come from the undo log; every other row from the database. It has
    the ``iter_two_view_geometries`` of :class:`~xdg_filter.colmap.database.ColmapDatabase`,
    so :func:`xdg_filter.scorers.tracks.read_match_graph` can read the graph the scorer saw.
    """

    def __init__(self, database: Path, undo_log: Path | None = None, run_id: int | None = None):
        self.database, self.undo_log, self.run_id = Path(database), undo_log, run_id

    def iter_two_view_geometries(self, pair_ids: Iterable[int]) -> Iterator[TwoViewGeometryRow]:
        wanted = sorted(set(int(p) for p in pair_ids))
        for chunk in _batches(wanted):
            saved = {}
            if self.undo_log is not None and self.run_id is not None:
                saved = saved_geometries(self.undo_log, self.run_id, chunk)
            rest = [p for p in chunk if p not in saved]
            current = {}
            if rest:
                with read_only(self.database) as conn:
                    columns = [r[1] for r in conn.execute("PRAGMA table_info(two_view_geometries)")]
                    marks = ",".join("?" * len(rest))
                    for values in conn.execute(
                        f"SELECT * FROM two_view_geometries WHERE pair_id IN ({marks})", rest
                    ):
                        row = dict(zip(columns, values, strict=True))
                        current[row["pair_id"]] = row
            for pair_id in chunk:
                row = saved.get(pair_id) or current.get(pair_id)
                if row is not None:
                    yield _decode(row)

    def inlier_matches(self, pair_ids: Iterable[int]) -> dict[int, np.ndarray]:
        """pair_id -> (M, 2) uint32 keypoint indices (image_id1, image_id2); empty if none."""
        found = {}
        for row in self.iter_two_view_geometries(pair_ids):
            matches = row.inlier_matches
            found[row.pair_id] = (
                np.zeros((0, 2), np.uint32) if matches is None else matches[:, :2].copy()
            )
        return found


class Keypoints:
    """Keypoint positions of one image at a time, read on demand, a few images cached."""

    def __init__(self, database: Path, cache_images: int = 64):
        self.database, self.cache_images = Path(database), cache_images
        self._cache: dict[int, np.ndarray] = {}
        self._conn: sqlite3.Connection | None = None
        self._reader: Reader | None = None

    def __enter__(self) -> Keypoints:
        self._reader = open_read_only(self.database, lock_timeout=5.0)
        self._conn = self._reader.connection
        return self

    def __exit__(self, *exc) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = self._conn = None

    def __getitem__(self, image_id: int) -> np.ndarray:
        """(N, 2) float32 x, y in pixels (COLMAP's convention: pixel centres at +0.5)."""
        if image_id not in self._cache:
            if len(self._cache) >= self.cache_images:
                self._cache.pop(next(iter(self._cache)))
            row = self._conn.execute(
                "SELECT rows, cols, data FROM keypoints WHERE image_id = ?", (image_id,)
            ).fetchone()
            array = None if row is None else blob_array(row[2], np.float32, (row[0], row[1]))
            self._cache[image_id] = (
                np.zeros((0, 2), np.float32) if array is None else array[:, :2].copy()
            )
        return self._cache[image_id]


def camera_sizes(database: Path) -> dict[int, tuple[int, int]]:
    """image_id -> (width, height) of its camera: the frame keypoints are measured in."""
    with read_only(database) as conn:
        return {
            image_id: (width, height)
            for image_id, width, height in conn.execute(
                "SELECT i.image_id, c.width, c.height FROM images AS i "
                "JOIN cameras AS c ON c.camera_id = i.camera_id"
            )
        }


@dataclass(frozen=True)
class StoredScores:
    """The score store's p(match) for one (model, resolution), keyed by pair_id."""

    p_match: dict[int, float]
    model: str
    resolution: int
    others: int  # further (model, resolution) sets in the store, not used


def stored_scores(
    store: Path,
    image_ids: dict[str, int],
    fingerprints: dict[str, str] | None = None,
    expected: dict[int, float] | None = None,
) -> StoredScores | None:
    """The XDG score store's p(match) for the database's pairs, or None.

    The store keys a score by image names and content fingerprints, the model fingerprint and
    the resolution, not by run. Of the (model, resolution) sets in it, the one that agrees
    with ``expected`` (the p(match) the undo log recorded for the removed pairs) on most pairs
    is taken, then the one covering most pairs. With ``fingerprints`` (image name -> current
    content fingerprint) rows for other image contents are ignored.
    """
    if not Path(store).is_file():
        return None
    with read_only(store) as conn:
        if "scores" not in _tables(conn):
            return None
        sets: dict[tuple[str, int], dict[int, float]] = {}
        for a, b, fa, fb, model, resolution, p in conn.execute(
            "SELECT image1, image2, fingerprint1, fingerprint2, model, resolution, p_match "
            "FROM scores"
        ):
            ia, ib = image_ids.get(a), image_ids.get(b)
            if ia is None or ib is None:
                continue
            if fingerprints is not None and (fingerprints.get(a), fingerprints.get(b)) != (fa, fb):
                continue
            low, high = min(ia, ib), max(ia, ib)
            sets.setdefault((model, resolution), {})[MAX_IMAGE_ID * low + high] = p
    if not sets:
        return None
    expected = expected or {}

    def agreement(item):
        scores = item[1]
        agree = sum(
            1 for k, p in expected.items() if p is not None and abs(scores.get(k, -1) - p) < 1e-6
        )
        return agree, len(scores)

    (model, resolution), p_match = max(sets.items(), key=agreement)
    return StoredScores(p_match, model, resolution, len(sets) - 1)
