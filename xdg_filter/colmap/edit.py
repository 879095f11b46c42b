"""The edit: neutralise or delete pairs, atomically, with an undo log written first.

The undo log is an SQLite file beside the database (``database.db.xdg-undo.sqlite``). One run
of the filter is one *run* in the log: its pairs, the scores that condemned them, and a copy of
every row it changes, column for column (blobs and NULLs as stored). A run goes through three
steps, each its own transaction:

1. the log records the run as ``pending`` with the rows as they are, and is synced to disk;
2. the database edit commits as one transaction (SQLite's WAL makes it all-or-nothing, also
   under ``kill -9``);
3. the log marks the run ``applied``.

A crash between 1 and 3 leaves a ``pending`` run; the next run or undo looks at the database
to see whether step 2 happened, and marks the run ``applied`` or drops it.
"""

from __future__ import annotations

import contextlib
import json
import os
import sqlite3
import time
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

from xdg_filter.colmap.database import (
    CONFIG_DEGENERATE,
    CandidatePair,
    ColmapDatabase,
    classify_sqlite_error,
    is_read_only,
)
from xdg_filter.errors import DatabaseError, UndoError
from xdg_filter.faults import fault_point

UNDO_SUFFIX = ".xdg-undo.sqlite"
EDITED_TABLES = ("two_view_geometries", "matches")


class RemoveMode(str, Enum):
    TOMBSTONE = "tombstone"  # empty the two-view geometry, mark it DEGENERATE, keep matches
    DELETE = "delete"  # delete the two_view_geometries row (as the Doppelgangers tools do)


@dataclass(frozen=True)
class EditResult:
    run_id: int
    undo_log: Path
    pairs: int
    seconds_undo_log: float = 0.0  # step 1: rows copied into the log and synced
    seconds_edit: float = 0.0  # step 2: the database transaction


@dataclass(frozen=True)
class UndoResult:
    run_id: int
    undo_log: Path
    pairs: int
    remove_mode: str
    runs_left: int


def undo_log_path(database: Path) -> Path:
    return database.with_name(database.name + UNDO_SUFFIX)


def apply_edit(
    db: ColmapDatabase,
    removed: Sequence[CandidatePair],
    p_match: dict[int, float],
    *,
    mode: RemoveMode = RemoveMode.TOMBSTONE,
    delete_matches: bool = False,
    run_info: dict | None = None,
) -> EditResult | None:
    """Remove ``removed`` from the database; returns None when there is nothing to remove."""
    if not removed:
        return None
    if delete_matches and mode is not RemoveMode.DELETE:
        raise ValueError("delete_matches only applies to RemoveMode.DELETE")
    tables = ("two_view_geometries", "matches") if delete_matches else ("two_view_geometries",)
    log = UndoLog.attach(db)
    try:
        log.resolve_pending()
        conn = db.connection
        conn.execute("CREATE TEMP TABLE IF NOT EXISTS edit_pairs (pair_id INTEGER PRIMARY KEY)")
        conn.execute("DELETE FROM temp.edit_pairs")
        conn.executemany("INSERT INTO temp.edit_pairs VALUES (?)", ((p.pair_id,) for p in removed))
        clock = time.perf_counter()
        run_id = log.record_run(removed, p_match, mode, tables, run_info or {})
        seconds_undo_log = time.perf_counter() - clock
        fault_point("after-undo-log")
        try:
            with write_transaction(db):
                changed = log.rows_changed_since_saved(run_id, "two_view_geometries")
                if changed:
                    raise DatabaseError(
                        f"{db.path}: {changed} pair(s) changed while the filter was running "
                        "(another process wrote to the database); nothing was edited, run again"
                    )
                edit_rows(conn, mode, tables, db.columns["two_view_geometries"])
                fault_point("mid-edit")
        except BaseException:
            log.drop_run(run_id)
            raise
        fault_point("after-edit")
        log.set_state(run_id, "applied")
        seconds_edit = time.perf_counter() - clock - seconds_undo_log
        return EditResult(run_id, log.path, len(removed), seconds_undo_log, seconds_edit)
    except sqlite3.OperationalError as err:
        raise classify_sqlite_error(err, db.path) from err
    finally:
        log.detach()


def edit_rows(
    conn: sqlite3.Connection, mode: RemoveMode, tables: Sequence[str], tvg_columns: list[str]
) -> None:
    selected = "pair_id IN (SELECT pair_id FROM temp.edit_pairs)"
    if mode is RemoveMode.TOMBSTONE:
        # Exactly what COLMAP writes for a pair that failed verification: no inliers, no
        # geometry. Neither mapper uses it, and a matcher re-run skips it (notes §1.5).
        cleared = [c for c in tvg_columns if c not in ("pair_id", "rows", "cols", "config")]
        sets = ", ".join(["rows = 0", "cols = 2", f"config = {CONFIG_DEGENERATE}"])
        sets += "".join(f", {c} = NULL" for c in cleared)
        conn.execute(f"UPDATE main.two_view_geometries SET {sets} WHERE {selected}")
    else:
        for table in tables:
            conn.execute(f"DELETE FROM main.{table} WHERE {selected}")


def undo_latest(db: ColmapDatabase, *, force: bool = False) -> UndoResult:
    """Restore the rows of the latest applied run, byte for byte."""
    log_path = undo_log_path(db.path)
    if not log_path.exists():
        raise UndoError(f"{db.path}: nothing to undo (no undo log at {log_path})")
    log = UndoLog.attach(db)
    try:
        log.resolve_pending()
        run = log.latest_applied()
        if run is None:
            raise UndoError(f"{db.path}: nothing to undo (every run in {log_path} is undone)")
        run_id, mode, tables = run["run_id"], run["remove_mode"], json.loads(run["tables"])
        log.check_same_images(run_id)
        drifted = log.pairs_not_in_edited_state(run_id, RemoveMode(mode), tables)
        if drifted and not force:
            shown = ", ".join(f"{a} {b}" for a, b in drifted[:10])
            raise UndoError(
                f"{db.path}: {len(drifted)} pair(s) of run {run_id} changed after that run "
                f"(re-matched or edited since?): {shown}{' ...' if len(drifted) > 10 else ''}. "
                "Nothing was restored; --force restores them anyway, overwriting those changes"
            )
        conn = db.connection
        with write_transaction(db):
            for table in tables:
                columns = json.loads(run["columns"])[table]
                names = ", ".join(columns)
                conn.execute(
                    f"DELETE FROM main.{table} WHERE pair_id IN "
                    "(SELECT pair_id FROM undo.run_pairs WHERE run_id = ?)",
                    (run_id,),
                )
                conn.execute(
                    f"INSERT INTO main.{table} ({names}) SELECT {names} FROM undo.saved_{table} "
                    "WHERE run_id = ?",
                    (run_id,),
                )
        log.set_state(run_id, "undone")
        return UndoResult(run_id, log.path, run["pairs"], mode, log.count_applied())
    except sqlite3.OperationalError as err:
        raise classify_sqlite_error(err, db.path) from err
    finally:
        log.detach()


class write_transaction:  # noqa: N801 - used like a function: `with write_transaction(db):`
    """BEGIN IMMEDIATE ... COMMIT, or ROLLBACK on any exception (unlike pycolmap's).

    ``immediate=False`` (a deferred BEGIN) is for transactions that write only the undo log:
    they must not wait for, or take, the database's write lock.
    """

    def __init__(self, db: ColmapDatabase, immediate: bool = True):
        self.conn, self.immediate = db.connection, immediate

    def __enter__(self) -> None:
        self.conn.execute("BEGIN IMMEDIATE" if self.immediate else "BEGIN")

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.conn.execute("COMMIT")
        else:
            self.conn.execute("ROLLBACK")


class UndoLog:
    """The undo log, attached to the database connection as schema ``undo``."""

    def __init__(self, db: ColmapDatabase, path: Path):
        self.db, self.conn, self.path = db, db.connection, path

    @classmethod
    def attach(cls, db: ColmapDatabase) -> UndoLog:
        path = undo_log_path(db.path)
        existed = path.exists()
        if path.exists() and is_read_only(path):
            raise UndoError(
                f"{path}: the undo log is read-only; nothing was edited (make it writable: it "
                "is what lets --undo restore this database)"
            )
        log = cls(db, path)
        try:
            db.connection.execute("ATTACH DATABASE ? AS undo", (str(path),))
            log.conn.execute("PRAGMA undo.synchronous=FULL")
            log.create_tables()
        except sqlite3.DatabaseError as err:
            log.detach()
            raise UndoError(
                f"{path}: the undo log cannot be read ({err}); nothing was edited. Move it "
                "aside to start a new one (it holds the rows of earlier runs)"
            ) from err
        except BaseException:
            log.detach()
            raise
        if not existed:
            sync_folder(path.parent)
        return log

    def detach(self) -> None:
        # Already detached, or never readable: then nothing is held.
        with contextlib.suppress(sqlite3.Error):
            self.conn.execute("DETACH DATABASE undo")

    def create_tables(self) -> None:
        self.conn.executescript(
            """
            CREATE TABLE IF NOT EXISTS undo.runs (
                run_id INTEGER PRIMARY KEY, created TEXT NOT NULL, state TEXT NOT NULL,
                remove_mode TEXT NOT NULL, tables TEXT NOT NULL, columns TEXT NOT NULL,
                pairs INTEGER NOT NULL, info TEXT NOT NULL);
            CREATE TABLE IF NOT EXISTS undo.run_pairs (
                run_id INTEGER NOT NULL, pair_id INTEGER NOT NULL, image1 TEXT NOT NULL,
                image2 TEXT NOT NULL, inliers INTEGER NOT NULL, p_match REAL,
                PRIMARY KEY (run_id, pair_id));
            """
        )
        for table in EDITED_TABLES:
            saved = f"saved_{table}"
            have = {r[1] for r in self.conn.execute(f"PRAGMA undo.table_info({saved})")}
            wanted = self.db.columns[table]
            if not have:
                # Untyped columns (no affinity) store each value exactly as it was read.
                self.conn.execute(
                    f"CREATE TABLE undo.{saved} (run_id INTEGER NOT NULL, {', '.join(wanted)})"
                )
                self.conn.execute(f"CREATE INDEX undo.{saved}_run ON {saved} (run_id, pair_id)")
            for column in wanted:
                if column not in have and have:
                    self.conn.execute(f"ALTER TABLE undo.{saved} ADD COLUMN {column}")

    def record_run(self, removed, p_match, mode, tables, info) -> int:
        columns = {t: self.db.columns[t] for t in tables}
        with write_transaction(self.db, immediate=False):
            cursor = self.conn.execute(
                "INSERT INTO undo.runs (created, state, remove_mode, tables, columns, pairs, info)"
                " VALUES (?, 'pending', ?, ?, ?, ?, ?)",
                (
                    time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                    mode.value,
                    json.dumps(list(tables)),
                    json.dumps(columns),
                    len(removed),
                    json.dumps(info),
                ),
            )
            run_id = cursor.lastrowid
            self.conn.executemany(
                "INSERT INTO undo.run_pairs VALUES (?, ?, ?, ?, ?, ?)",
                (
                    (run_id, p.pair_id, p.name1, p.name2, p.num_inliers, p_match.get(p.pair_id))
                    for p in removed
                ),
            )
            for table, names in columns.items():
                self.conn.execute(
                    f"INSERT INTO undo.saved_{table} (run_id, {', '.join(names)}) "
                    f"SELECT ?, {', '.join(names)} FROM main.{table} "
                    "WHERE pair_id IN (SELECT pair_id FROM temp.edit_pairs)",
                    (run_id,),
                )
        return run_id

    def rows_changed_since_saved(self, run_id: int, table: str) -> int:
        """How many of the run's pairs differ (in any column) from their saved copy."""
        columns = self.db.columns[table]
        differs = " OR ".join(f"t.{c} IS NOT s.{c}" for c in columns)
        (count,) = self.conn.execute(
            f"SELECT count(*) FROM undo.saved_{table} AS s LEFT JOIN main.{table} AS t "
            f"ON t.pair_id = s.pair_id WHERE s.run_id = ? AND (t.pair_id IS NULL OR {differs})",
            (run_id,),
        ).fetchone()
        return count

    def pairs_not_in_edited_state(
        self, run_id: int, mode: RemoveMode, tables: Sequence[str]
    ) -> list[tuple[str, str]]:
        """The run's pairs whose rows are no longer what the run left behind."""
        if mode is RemoveMode.TOMBSTONE:
            condition = (
                "t.pair_id IS NULL OR t.rows != 0 OR t.data IS NOT NULL "
                f"OR t.config != {CONFIG_DEGENERATE}"
            )
            query = (
                "SELECT p.image1, p.image2 FROM undo.run_pairs AS p LEFT JOIN "
                "main.two_view_geometries AS t ON t.pair_id = p.pair_id "
                f"WHERE p.run_id = ? AND ({condition}) ORDER BY p.pair_id"
            )
            return list(self.conn.execute(query, (run_id,)))
        present = " OR ".join(f"p.pair_id IN (SELECT pair_id FROM main.{t})" for t in tables)
        query = (
            "SELECT p.image1, p.image2 FROM undo.run_pairs AS p "
            f"WHERE p.run_id = ? AND ({present}) ORDER BY p.pair_id"
        )
        return list(self.conn.execute(query, (run_id,)))

    def check_same_images(self, run_id: int) -> None:
        """Refuse to restore into a different database that happens to sit at the same path."""
        mismatched = self.conn.execute(
            "SELECT p.pair_id, p.image1, p.image2 FROM undo.run_pairs AS p "
            "LEFT JOIN main.images AS a ON a.image_id = p.pair_id / 2147483647 "
            "LEFT JOIN main.images AS b ON b.image_id = p.pair_id % 2147483647 "
            "WHERE p.run_id = ? AND (a.name IS NOT p.image1 OR b.name IS NOT p.image2) LIMIT 5",
            (run_id,),
        ).fetchall()
        if mismatched:
            shown = "; ".join(f"pair {pid} was {a} / {b}" for pid, a, b in mismatched)
            raise UndoError(
                f"{self.db.path}: its images do not match the undo log {self.path} ({shown}); "
                "is this the database the filter ran on? Nothing was restored"
            )

    def latest_applied(self) -> sqlite3.Row | None:
        self.conn.row_factory = sqlite3.Row
        try:
            return self.conn.execute(
                "SELECT * FROM undo.runs WHERE state = 'applied' ORDER BY run_id DESC LIMIT 1"
            ).fetchone()
        finally:
            self.conn.row_factory = None

    def count_applied(self) -> int:
        (count,) = self.conn.execute(
            "SELECT count(*) FROM undo.runs WHERE state = 'applied'"
        ).fetchone()
        return count

    def set_state(self, run_id: int, state: str) -> None:
        self.conn.execute("UPDATE undo.runs SET state = ? WHERE run_id = ?", (state, run_id))

    def resolve_pending(self) -> None:
        """Settle runs that a crash left between logging and marking them applied."""
        pending = self.conn.execute(
            "SELECT run_id, remove_mode, tables FROM undo.runs WHERE state = 'pending'"
        ).fetchall()
        for run_id, mode, tables in pending:
            tables = json.loads(tables)
            untouched = all(self.rows_changed_since_saved(run_id, t) == 0 for t in tables)
            if untouched:
                self.drop_run(run_id)
            elif not self.pairs_not_in_edited_state(run_id, RemoveMode(mode), tables):
                self.set_state(run_id, "applied")
            else:
                raise UndoError(
                    f"{self.path}: run {run_id} was interrupted and the database matches neither "
                    "its state before nor after that run; restore from a backup or inspect the "
                    "undo log by hand"
                )

    def drop_run(self, run_id: int) -> None:
        with write_transaction(self.db, immediate=False):
            for table in ("runs", "run_pairs", *(f"saved_{t}" for t in EDITED_TABLES)):
                self.conn.execute(f"DELETE FROM undo.{table} WHERE run_id = ?", (run_id,))


def sync_folder(folder: Path) -> None:
    """fsync a folder so that a newly created file in it survives a power cut."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
