"""The edit: neutralise or delete pairs, atomically, with an undo log written first.

One run of the filter goes through three steps, each its own transaction (the log itself is
described in :mod:`xdg_filter.colmap.undo_log`):

1. the log records the run as ``pending`` with the rows as they are, and is synced to disk;
   the run's OS lock says its owner is alive;
2. the database edit commits as one transaction (SQLite's WAL makes it all-or-nothing, also
   under ``kill -9``), after checking that no other process changed those rows meanwhile;
3. the log marks the run ``applied`` and the lock is released.

A crash between 1 and 3 leaves a ``pending`` run whose lock died with its process; the next
run or undo looks at the database to see whether step 2 happened, and marks the run
``applied`` or drops it. An interrupt (Ctrl-C) does the same at once, so the message can say
exactly what was committed.
"""

from __future__ import annotations

import os
import sqlite3
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from xdg_filter.colmap.database import CONFIG_DEGENERATE, CandidatePair, ColmapDatabase
from xdg_filter.colmap.sqlite_files import classify_sqlite_error
from xdg_filter.colmap.undo_log import (
    EDITED_TABLES,
    GEOMETRY_COLUMNS,
    UNDO_SUFFIX,
    RemoveMode,
    UndoLog,
    column_list,
    lock_path,
    quoted,
    undo_log_path,
)
from xdg_filter.errors import DatabaseChanged, Interrupted, NotColmap, UndoError
from xdg_filter.faults import fault_point, pause_point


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
    dry_run: bool = False  # nothing was restored: what --undo would restore
    note: str = ""


@dataclass(frozen=True)
class Committed:
    """One change this process committed to a database (``kind``: "edit" or "undo")."""

    kind: str
    database: Path
    run_id: int
    pairs: int

    def interrupted(self) -> str:
        """What a Ctrl-C after this commit must say (it is in the database)."""
        if self.kind == "edit":
            return (
                f"interrupted after the edit committed: {self.pairs} pair(s) removed as run "
                f"{self.run_id}; undo with: {undo_command(self.database)}"
            )
        return (
            f"interrupted after the undo committed: {self.pairs} pair(s) of run "
            f"{self.run_id} restored (do not undo again unless you mean the run before it)"
        )


# Every commit of this process, so that a Ctrl-C that lands after one (closing the database,
# writing the report, printing the summary) reports it instead of "unchanged".
_COMMITTED: list[Committed] = []


def commit_mark() -> int:
    """A mark to pass to :func:`committed_here`: only commits after it count."""
    return len(_COMMITTED)


def committed_here(since: int = 0, database: Path | None = None) -> Committed | None:
    """The last change this process committed since ``since`` (a :func:`commit_mark`), to
    ``database`` when given: the conflict scorer edits private copies of the database in the
    same process, and a Ctrl-C after one of those must not report an edit of the user's file
    (with an undo command that names a deleted temporary copy)."""
    for change in reversed(_COMMITTED[since:]):
        if database is None or same_file(change.database, Path(database)):
            return change
    return None


def interrupted_after(since: int, database: Path, otherwise: str) -> str:
    """What a Ctrl-C leaves: the last change this process committed to ``database`` since
    ``since`` (its kind, pairs and the undo command), else ``otherwise``."""
    last = committed_here(since, database)
    return otherwise if last is None else last.interrupted()


def same_file(a: Path, b: Path) -> bool:
    """Whether two paths name one file (a hard link or a symlink too); by path once gone."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.abspath(a) == os.path.abspath(b)


def _record(kind: str, database: Path, run_id: int, pairs: int) -> None:
    _COMMITTED.append(Committed(kind, Path(database), run_id, pairs))


class EditInterrupted(Interrupted):
    """Ctrl-C during the edit or undo, after finding out exactly what had committed."""

    def __init__(self, message: str, edit: EditResult | None = None):
        super().__init__(message)
        self.edit = edit


def apply_edit(
    db: ColmapDatabase,
    removed: Sequence[CandidatePair],
    p_match: dict[int, float],
    *,
    mode: RemoveMode = RemoveMode.TOMBSTONE,
    delete_matches: bool = False,
    run_info: dict | None = None,
) -> EditResult | None:
    """Remove ``removed`` from the database; returns None when there is nothing to remove.

    Raises :class:`DatabaseChanged` (nothing edited) when another process changed these
    pairs after they were listed, and :class:`EditInterrupted` on Ctrl-C, saying whether the
    edit had committed.
    """
    if not removed:
        return None
    if delete_matches and mode is not RemoveMode.DELETE:
        raise ValueError("delete_matches only applies to RemoveMode.DELETE")
    tables = ("two_view_geometries", "matches") if delete_matches else ("two_view_geometries",)
    log = UndoLog.attach(db)
    run_id = None
    try:
        log.resolve_pending()
        conn = db.connection
        conn.execute(
            "CREATE TEMP TABLE IF NOT EXISTS edit_pairs "
            "(pair_id INTEGER PRIMARY KEY, inliers INTEGER NOT NULL)"
        )
        conn.execute("DELETE FROM temp.edit_pairs")
        conn.executemany(
            "INSERT INTO temp.edit_pairs VALUES (?, ?)",
            ((p.pair_id, p.num_inliers) for p in removed),
        )
        clock = time.perf_counter()
        run_id = log.record_run(removed, p_match, mode, tables, run_info or {})
        seconds_undo_log = time.perf_counter() - clock
        fault_point("after-undo-log")
        pause_point("after-undo-log")
        began = False
        try:
            conn.execute("BEGIN IMMEDIATE")
            began = True
            changed = log.rows_changed_since_saved(run_id, "two_view_geometries")
            changed = changed or count_relisted(conn)
            if changed:
                raise DatabaseChanged(
                    f"{db.path}: {changed} pair(s) changed while the filter was running "
                    "(another process wrote to the database); nothing was edited, run again"
                )
            edit_rows(conn, mode, tables, db.columns["two_view_geometries"])
            fault_point("mid-edit")
            conn.execute("COMMIT")
            _record("edit", db.path, run_id, len(removed))
            fault_point("after-edit")
            log.set_state(run_id, "applied")
        except BaseException as err:
            # Leave the log saying exactly what happened: an open transaction is rolled back
            # (nothing committed); where that is not certain (an interrupt at the COMMIT, a
            # failure after it), the database itself says whether the edit is there.
            if conn.in_transaction:
                conn.execute("ROLLBACK")
                log.drop_run(run_id)
                state = "dropped"
            elif not began:
                log.drop_run(run_id)
                state = "dropped"
            else:
                state = log.settle(run_id)
            result = EditResult(run_id, log.path, len(removed), seconds_undo_log)
            if state == "applied" and not (
                _COMMITTED and _COMMITTED[-1].kind == "edit" and _COMMITTED[-1].run_id == run_id
            ):
                _record("edit", db.path, run_id, len(removed))
            if isinstance(err, KeyboardInterrupt):
                raise interrupted_edit(db.path, result if state == "applied" else None) from None
            if state == "applied":
                return result  # the commit happened; only the bookkeeping after it failed
            raise
        seconds_edit = time.perf_counter() - clock - seconds_undo_log
        return EditResult(run_id, log.path, len(removed), seconds_undo_log, seconds_edit)
    except KeyboardInterrupt:
        raise interrupted_edit(db.path, None) from None
    except sqlite3.OperationalError as err:
        raise classify_sqlite_error(err, db.path) from err
    except sqlite3.IntegrityError as err:
        # A constraint or trigger of a schema that is not COLMAP's refused the edit, which
        # rolled back (nothing edited).
        raise NotColmap(
            f"{db.path}: the database refused the edit ({err}): its two_view_geometries or "
            "matches table carries a constraint or trigger COLMAP's schema does not have. "
            "Nothing was edited"
        ) from None
    finally:
        if run_id is not None:
            log.locks.release(run_id)
        log.detach()


def neutralise_pairs(database: Path, pair_ids) -> EditResult | None:
    """Tombstone ``pair_ids`` of the database at ``database`` (with an undo record), outside a
    filter run: the demo's known answer and the conflict scorer's private copies use this."""
    wanted = set(pair_ids)
    with ColmapDatabase.open(database, writable=True) as db:
        removed = [c for c in db.list_pairs(1).candidates if c.pair_id in wanted]
        return apply_edit(db, removed, {c.pair_id: 0.0 for c in removed})


def count_relisted(conn: sqlite3.Connection) -> int:
    """Pairs whose inlier count is no longer what the run listed and scored."""
    (count,) = conn.execute(
        "SELECT count(*) FROM temp.edit_pairs AS e LEFT JOIN main.two_view_geometries AS t "
        "ON t.pair_id = e.pair_id WHERE t.pair_id IS NULL OR t.rows IS NOT e.inliers"
    ).fetchone()
    return count


def interrupted_edit(database: Path, edit: EditResult | None) -> EditInterrupted:
    if edit is None:
        return EditInterrupted("interrupted before the edit committed: the database is unchanged")
    return EditInterrupted(
        f"interrupted after the edit committed: {edit.pairs} pair(s) removed as run "
        f"{edit.run_id}; undo with: {undo_command(database)}",
        edit,
    )


def undo_command(database: Path) -> str:
    """The command that undoes the latest run, quoted for a POSIX shell."""
    import shlex

    return f"xdg-filter {shlex.quote(str(database))} --undo"


def edit_rows(
    conn: sqlite3.Connection, mode: RemoveMode, tables: Sequence[str], tvg_columns: list[str]
) -> None:
    selected = "pair_id IN (SELECT pair_id FROM temp.edit_pairs)"
    if mode is RemoveMode.TOMBSTONE:
        # Exactly what COLMAP writes for a pair that failed verification: no inliers, no
        # geometry. Neither mapper uses it, and a matcher re-run skips it (notes §1.5).
        # Only COLMAP's own geometry columns are cleared: a column someone added stays as
        # it is (it may not even take NULL); the undo log holds every column all the same.
        cleared = [c for c in tvg_columns if c in GEOMETRY_COLUMNS]
        sets = ", ".join(["rows = 0", "cols = 2", f"config = {CONFIG_DEGENERATE}"])
        sets += "".join(f", {quoted(c)} = NULL" for c in cleared)
        conn.execute(f"UPDATE main.two_view_geometries SET {sets} WHERE {selected}")
    else:
        for table in tables:
            conn.execute(f"DELETE FROM main.{table} WHERE {selected}")


def undo_latest(db: ColmapDatabase, *, force: bool = False) -> UndoResult:
    """Restore the rows of the latest applied run, byte for byte.

    On a read-only ``db`` (``--undo --dry-run``) every check runs and nothing is written: the
    result says what would be restored. Everything from choosing the run to marking it undone
    happens under the database's write lock, so two undos, or an undo and an edit, cannot
    interleave.
    """
    log_path = undo_log_path(db.path)
    if not log_path.exists():
        raise UndoError(f"{db.path}: nothing to undo (no undo log at {log_path})")
    log = UndoLog.attach(db, writable=db.writable)
    try:
        if not log.has_tables():
            raise UndoError(f"{db.path}: nothing to undo ({log_path} records no run)")
        if not db.writable:
            return check_undo(db, log, force, dry_run=True)
        alive = log.resolve_pending()
        if alive:
            ids = ", ".join(map(str, alive))
            note = f"run(s) {ids} of another live process are pending and were left alone"
        else:
            note = ""
        result = None
        try:
            with write_transaction(db):
                result = check_undo(db, log, force, dry_run=False)
                if not result.note:
                    restore_rows(db.connection, log, result.run_id)
                log.set_state(result.run_id, "undone")
            _record("undo", db.path, result.run_id, result.pairs)
        except KeyboardInterrupt:
            # At the COMMIT itself the transaction may have gone through: the log says.
            if result is not None and log.state(result.run_id) == "undone":
                _record("undo", db.path, result.run_id, result.pairs)
                raise EditInterrupted(_COMMITTED[-1].interrupted()) from None
            raise EditInterrupted(
                "interrupted: the undo had not committed; the database is unchanged"
            ) from None
        runs_left = log.count_applied()
        return UndoResult(
            result.run_id,
            log.path,
            result.pairs,
            result.remove_mode,
            runs_left,
            note="; ".join(n for n in (result.note, note) if n),
        )
    except sqlite3.OperationalError as err:
        raise classify_sqlite_error(err, db.path) from err
    except sqlite3.IntegrityError as err:  # the restore rolled back: nothing was written
        raise UndoError(
            f"{db.path}: the undo log {log_path} does not fit the database ({err}); nothing "
            "was restored. Inspect the log: it may be damaged or edited by hand"
        ) from None
    finally:
        log.detach()


def check_undo(db: ColmapDatabase, log: UndoLog, force: bool, *, dry_run: bool) -> UndoResult:
    """Choose the run to undo and check that it may be restored into this database."""
    run, settled = log.latest_applied(), ""
    if dry_run:
        # A run whose owner died right after its edit committed is still pending: the real
        # undo settles it as applied first (and restores it), so the dry run must say so.
        committed = log.pending_that_committed()
        if committed and (run is None or max(committed) > run["run_id"]):
            run = log.run_row(max(committed))
            settled = (
                f"run {run['run_id']} was interrupted after its edit committed (its process "
                "is gone); --undo marks it applied and restores it"
            )
    if run is None:
        if log.count_runs() == 0:
            raise UndoError(f"{db.path}: nothing to undo ({log.path} records no run)")
        raise UndoError(
            f"{db.path}: nothing to undo (no run in {log.path} has an edit left to undo: "
            "each is undone, or was interrupted before its edit)"
        )
    run_id = run["run_id"]
    remove_mode, tables, _ = log.run_fields(run_id)
    mode = remove_mode.value
    log.check_complete(run_id)
    log.check_same_database(run_id)
    runs_left = log.count_applied() - (0 if dry_run else 1) + (1 if settled else 0)
    if log.is_restored(run_id, tables):
        # An undo interrupted between its commit and marking the run undone.
        note = f"run {run_id} was already restored (an interrupted undo); marked undone"
        return UndoResult(run_id, log.path, run["pairs"], mode, runs_left, dry_run, note)
    drifted = log.pairs_not_in_edited_state(run_id, remove_mode, tables)
    if drifted and not force:
        shown = ", ".join(f"{a} {b}" for a, b in drifted[:10])
        raise UndoError(
            f"{db.path}: {len(drifted)} pair(s) of run {run_id} changed after that run "
            f"(re-matched or edited since?): {shown}{' ...' if len(drifted) > 10 else ''}. "
            "Nothing was restored; --force restores them anyway, overwriting those changes"
        )
    return UndoResult(run_id, log.path, run["pairs"], mode, runs_left, dry_run, settled)


def restore_rows(conn: sqlite3.Connection, log: UndoLog, run_id: int) -> None:
    _, tables, columns = log.run_fields(run_id)
    for table in tables:
        names = column_list(columns[table])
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


class write_transaction:  # noqa: N801 - used like a function: `with write_transaction(db):`
    """BEGIN IMMEDIATE ... COMMIT, or ROLLBACK on any exception (unlike pycolmap's)."""

    def __init__(self, db: ColmapDatabase):
        self.conn = db.connection

    def __enter__(self) -> None:
        self.conn.execute("BEGIN IMMEDIATE")

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.conn.execute("COMMIT")
        elif self.conn.in_transaction:
            self.conn.execute("ROLLBACK")


__all__ = [
    "Committed",
    "EDITED_TABLES",
    "UNDO_SUFFIX",
    "EditInterrupted",
    "EditResult",
    "RemoveMode",
    "UndoResult",
    "apply_edit",
    "commit_mark",
    "committed_here",
    "interrupted_after",
    "lock_path",
    "neutralise_pairs",
    "undo_command",
    "undo_latest",
    "undo_log_path",
]
