"""The undo log: an SQLite file beside the database that can restore every edited row exactly.

``database.db.xdg-undo.sqlite`` holds one *run* per filter run that edited the database:

- ``runs``: state (``pending`` -> ``applied`` -> ``undone``), remove mode, the tables and
  columns copied, the owner (pid@host) and free-form info;
- ``run_pairs``: the removed pairs with their names, inliers and p(match);
- ``run_kept``: the p(match) of every pair the run scored and kept (what the report rebuilt
  later shows for any scorer: only XDG keeps a score store of its own); not needed to undo;
- ``saved_<table>``: every row the run changes, column for column (blobs and NULLs as stored);
- ``run_images``: the *fingerprint* of the database the run belongs to: for each image of a
  removed pair, its name, keypoint count and a hash of its keypoints blob. A database
  re-extracted from the same photos has the same names and ids but other keypoints, and an
  undo into it would write inlier indices that point nowhere; the fingerprint refuses that.
- ``meta``: the next run id. Run ids only grow, so a dropped run's id is never given again.

Concurrency: a run is ``pending`` from the moment its rows are logged until its edit commits
(or is abandoned). Its process holds an OS byte-range lock on byte ``run_id`` of
``database.db.xdg-undo.lock`` for exactly that time, so another process settles a pending
run only when it can take that lock: when the owner has died (the kernel drops the locks of a
dead process, ``kill -9`` included).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import socket
import sqlite3
import stat
import time
from collections.abc import Iterable, Sequence
from enum import Enum
from pathlib import Path

from xdg_filter.colmap.database import CONFIG_DEGENERATE, MAX_IMAGE_ID, ColmapDatabase
from xdg_filter.colmap.sqlite_files import is_read_only
from xdg_filter.errors import DatabaseLocked, DiskFull, UndoError

UNDO_SUFFIX = ".xdg-undo.sqlite"
LOCK_SUFFIX = ".xdg-undo.lock"
EDITED_TABLES = ("two_view_geometries", "matches")


class RemoveMode(str, Enum):
    TOMBSTONE = "tombstone"  # empty the two-view geometry, mark it DEGENERATE, keep matches
    DELETE = "delete"  # delete the two_view_geometries row (as the Doppelgangers tools do)


# What COLMAP stores of a verified geometry besides its counts and config: a tombstone clears
# these (and leaves any column someone added as it was).
GEOMETRY_COLUMNS = ("data", "F", "E", "H", "qvec", "tvec")


def quoted(name: str) -> str:
    """An SQL identifier, quoted: a column of the user's schema may be named ``order``."""
    return '"' + name.replace('"', '""') + '"'


def column_list(names: Sequence[str]) -> str:
    return ", ".join(map(quoted, names))


def beside_database(database: Path, suffix: str) -> Path:
    """Beside the file itself: a database reached through a symlink keeps one undo log (and
    one lock) whichever name reaches it."""
    real = Path(os.path.realpath(database))
    return real.with_name(real.name + suffix)


def undo_log_path(database: Path) -> Path:
    return beside_database(database, UNDO_SUFFIX)


def lock_path(database: Path) -> Path:
    return beside_database(database, LOCK_SUFFIX)


class RunLocks:
    """Byte-range locks that say a pending run's owner is alive.

    POSIX record locks belong to a process, and closing *any* descriptor of the file drops
    all of that process's locks on it, so each process keeps one descriptor per lock file for
    its lifetime, and remembers which bytes it holds itself.
    """

    _descriptors: dict[str, int] = {}
    _held: set[tuple[str, int]] = set()

    def __init__(self, path: Path):
        self.path = path
        self.key = os.path.realpath(path)

    def _fd(self) -> int:
        fd = self._descriptors.get(self.key)
        if fd is None:
            try:
                fd = os.open(self.key, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
            except OSError as err:
                raise UndoError(
                    f"{self.path}: cannot open the undo lock file ({err.strerror}); nothing "
                    "was edited"
                ) from None
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                os.close(fd)
                raise UndoError(f"{self.path}: the undo lock file is not a regular file")
            self._descriptors[self.key] = fd
        return fd

    def try_acquire(self, run_id: int) -> bool:
        """Take byte ``run_id``; False when another live process holds it."""
        import fcntl

        if (self.key, run_id) in self._held:
            return False  # this very process owns the run: it is alive
        try:
            fcntl.lockf(self._fd(), fcntl.LOCK_EX | fcntl.LOCK_NB, 1, run_id)
        except OSError:
            return False
        self._held.add((self.key, run_id))
        return True

    def release(self, run_id: int) -> None:
        import fcntl

        if (self.key, run_id) in self._held:
            fcntl.lockf(self._fd(), fcntl.LOCK_UN, 1, run_id)
            self._held.discard((self.key, run_id))


class UndoLog:
    """The undo log, attached to the database connection as schema ``undo``."""

    def __init__(self, db: ColmapDatabase, path: Path, writable: bool):
        self.db, self.conn, self.path, self.writable = db, db.connection, path, writable
        self.locks = RunLocks(lock_path(db.path))

    @classmethod
    def attach(cls, db: ColmapDatabase, *, writable: bool = True) -> UndoLog:
        """Attach the log (created when writable and absent); refuse a log that is not a
        readable, writable, regular SQLite file."""
        path = undo_log_path(db.path)
        existed = os.path.lexists(path)
        if existed:
            mode = path.lstat().st_mode
            if stat.S_ISLNK(mode) or not stat.S_ISREG(mode):
                raise UndoError(
                    f"{path}: the undo log is not a regular file (a link, folder or pipe); "
                    "nothing was changed. Move it aside"
                )
            if writable and is_read_only(path):
                raise UndoError(
                    f"{path}: the undo log is read-only; nothing was edited (make it "
                    "writable: it is what lets --undo restore this database)"
                )
        log = cls(db, path, writable)
        target = str(path) if writable else path.resolve().as_uri() + "?mode=ro"
        try:
            db.connection.execute("ATTACH DATABASE ? AS undo", (target,))
            if writable:
                log.conn.execute("PRAGMA undo.synchronous=FULL")
                log.create_tables()
            log.conn.execute("SELECT count(*) FROM undo.sqlite_master").fetchone()
        except (sqlite3.DatabaseError, UnicodeDecodeError) as err:  # a name not UTF-8: damage
            log.detach()
            if "locked" in str(err) or "busy" in str(err):
                raise DatabaseLocked(
                    f"{path}: the undo log is locked by another process (an SQLite browser, a "
                    "script, another run?); nothing was changed. Wait for it, or close it, and "
                    "try again (keep the log: it holds the rows of earlier runs)"
                ) from err
            if "full" in str(err) or "disk I/O" in str(err):
                raise DiskFull(
                    f"{path}: cannot write the undo log ({err}): is the disk full? Nothing was "
                    "edited"
                ) from err
            raise UndoError(
                f"{path}: the undo log cannot be read ({err}); nothing was changed. Move it "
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

    def has_tables(self) -> bool:
        names = {r[0] for r in self.conn.execute("SELECT name FROM undo.sqlite_master")}
        return {"runs", "run_pairs"} <= names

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
            CREATE TABLE IF NOT EXISTS undo.run_kept (
                run_id INTEGER NOT NULL, pair_id INTEGER NOT NULL, p_match REAL NOT NULL,
                PRIMARY KEY (run_id, pair_id)) WITHOUT ROWID;
            CREATE TABLE IF NOT EXISTS undo.run_images (
                run_id INTEGER NOT NULL, image_id INTEGER NOT NULL, name TEXT,
                keypoints INTEGER, keypoints_hash TEXT, PRIMARY KEY (run_id, image_id));
            CREATE TABLE IF NOT EXISTS undo.meta (key TEXT PRIMARY KEY, value INTEGER);
            INSERT OR IGNORE INTO undo.meta
                SELECT 'next_run_id', coalesce(max(run_id), 0) + 1 FROM undo.runs;
            """
        )
        have_runs = {r[1] for r in self.conn.execute("PRAGMA undo.table_info(runs)")}
        if "owner" not in have_runs:
            self.conn.execute("ALTER TABLE undo.runs ADD COLUMN owner TEXT")
        for table in EDITED_TABLES:
            saved = f"saved_{table}"
            have = {r[1] for r in self.conn.execute(f"PRAGMA undo.table_info({saved})")}
            wanted = self.db.columns[table]
            if not have:
                # Untyped columns (no affinity) store each value exactly as it was read.
                self.conn.execute(
                    f"CREATE TABLE undo.{saved} (run_id INTEGER NOT NULL, {column_list(wanted)})"
                )
                self.conn.execute(f"CREATE INDEX undo.{saved}_run ON {saved} (run_id, pair_id)")
            for column in wanted:
                if column not in have and have:
                    self.conn.execute(f"ALTER TABLE undo.{saved} ADD COLUMN {quoted(column)}")

    # -- step 1 of an edit ---------------------------------------------------------------

    def record_run(self, removed, p_match, mode, tables: Sequence[str], info: dict) -> int:
        """Log the run as pending, with a copy of every row it will change and the p(match)
        of every scored pair it keeps (``p_match`` less ``removed``); returns its id.

        The run's lock is taken before the record becomes visible, so no other process can
        ever see this run pending without a live owner.
        """
        columns = {t: self.db.columns[t] for t in tables}
        removed_ids = {p.pair_id for p in removed}
        kept = [
            (int(pair_id), float(p))
            for pair_id, p in sorted(p_match.items())
            if pair_id not in removed_ids and p is not None
        ]
        # The count says the kept scores were recorded (a run logged before they were has none).
        info = {**info, "kept_scores": len(kept)}
        self.conn.execute("BEGIN")  # deferred: only the undo log is written, not the database
        run_id = None
        try:
            # The first statement writes, so two processes cannot read the same next id.
            self.conn.execute("UPDATE undo.meta SET value = value + 1 WHERE key = 'next_run_id'")
            (run_id,) = self.conn.execute(
                "SELECT value - 1 FROM undo.meta WHERE key = 'next_run_id'"
            ).fetchone()
            if not self.locks.try_acquire(run_id):
                raise UndoError(f"{self.path}: run id {run_id} is locked by another process")
            self.conn.execute(
                "INSERT INTO undo.runs (run_id, created, state, remove_mode, tables, columns, "
                "pairs, info, owner) VALUES (?, ?, 'pending', ?, ?, ?, ?, ?, ?)",
                (
                    run_id,
                    time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                    mode.value,
                    json.dumps(list(tables)),
                    json.dumps(columns),
                    len(removed),
                    json.dumps(info),
                    f"{os.getpid()}@{socket.gethostname()}",
                ),
            )
            self.conn.executemany(
                "INSERT INTO undo.run_pairs VALUES (?, ?, ?, ?, ?, ?)",
                (
                    (run_id, p.pair_id, p.name1, p.name2, p.num_inliers, p_match.get(p.pair_id))
                    for p in removed
                ),
            )
            self.conn.executemany(
                "INSERT INTO undo.run_kept VALUES (?, ?, ?)",
                ((run_id, pair_id, p) for pair_id, p in kept),
            )
            image_ids = {i for p in removed for i in (p.image_id1, p.image_id2)}
            self.conn.executemany(
                "INSERT INTO undo.run_images VALUES (?, ?, ?, ?, ?)",
                ((run_id, *row) for row in self.fingerprint(image_ids)),
            )
            for table, names in columns.items():
                self.conn.execute(
                    f"INSERT INTO undo.saved_{table} (run_id, {column_list(names)}) "
                    f"SELECT ?, {column_list(names)} FROM main.{table} "
                    "WHERE pair_id IN (SELECT pair_id FROM temp.edit_pairs)",
                    (run_id,),
                )
            self.conn.execute("COMMIT")
        except BaseException as err:
            if self.conn.in_transaction:
                self.conn.execute("ROLLBACK")
            if run_id is not None:
                self.locks.release(run_id)
            if isinstance(err, sqlite3.IntegrityError):
                raise UndoError(
                    f"{self.path}: the undo log is damaged ({err}: its run counter and its runs "
                    "disagree); nothing was edited. Inspect it, or move it aside to start a new "
                    "log (the runs it records can then no longer be undone)"
                ) from None
            raise
        return run_id

    def fingerprint(self, image_ids: Iterable[int]) -> list[tuple]:
        """(image_id, name, keypoint count, BLAKE2b of the keypoints blob) per image."""
        ids = sorted(set(image_ids))
        rows = []
        for k in range(0, len(ids), 500):
            chunk = ids[k : k + 500]
            marks = ",".join("?" * len(chunk))
            found = {
                image_id: (name, n, data)
                for image_id, name, n, data in self.conn.execute(
                    "SELECT i.image_id, i.name, k.rows, k.data FROM main.images AS i "
                    "LEFT JOIN main.keypoints AS k ON k.image_id = i.image_id "
                    f"WHERE i.image_id IN ({marks})",
                    chunk,
                )
            }
            for image_id in chunk:
                name, n, data = found.get(image_id, (None, None, None))
                digest = None
                if isinstance(data, bytes):
                    digest = hashlib.blake2b(data, digest_size=16).hexdigest()
                rows.append((image_id, name, n, digest))
        return rows

    # -- the state of a run ---------------------------------------------------------------

    def rows_changed_since_saved(self, run_id: int, table: str) -> int:
        """How many of the run's pairs differ (in any column) from their saved copy."""
        columns = self.db.columns[table]
        differs = " OR ".join(f"t.{quoted(c)} IS NOT s.{quoted(c)}" for c in columns)
        (count,) = self.conn.execute(
            f"SELECT count(*) FROM undo.saved_{table} AS s LEFT JOIN main.{table} AS t "
            f"ON t.pair_id = s.pair_id WHERE s.run_id = ? AND (t.pair_id IS NULL OR {differs})",
            (run_id,),
        ).fetchone()
        return count

    def is_restored(self, run_id: int, tables: Sequence[str]) -> bool:
        """Every row of the run is exactly as it was before the run (never edited, or undone)."""
        return all(self.rows_changed_since_saved(run_id, t) == 0 for t in tables)

    def pairs_not_in_edited_state(
        self, run_id: int, mode: RemoveMode, tables: Sequence[str]
    ) -> list[tuple[str, str]]:
        """The run's pairs whose rows are no longer what the run left behind."""
        if mode is RemoveMode.TOMBSTONE:
            # Every column the tombstone set: a geometry written back since (F, qvec, ...),
            # not only new inliers, is a change the undo would overwrite.
            cleared = [c for c in self.db.columns["two_view_geometries"] if c in GEOMETRY_COLUMNS]
            condition = (
                "t.pair_id IS NULL OR t.rows IS NOT 0 OR t.cols IS NOT 2 "
                f"OR t.config IS NOT {CONFIG_DEGENERATE}"
                + "".join(f" OR t.{quoted(c)} IS NOT NULL" for c in cleared)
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

    def check_same_database(self, run_id: int) -> None:
        """Refuse to restore into a database the run did not edit (``--force`` cannot help).

        The images must have the names of the run's pairs; where the run recorded a
        fingerprint, every image's keypoint count and keypoints hash must equal it; a run
        logged before fingerprints existed is checked by the saved inlier indices, which must
        point at keypoints that exist.
        """
        mismatched = self.conn.execute(
            "SELECT p.pair_id, p.image1, p.image2 FROM undo.run_pairs AS p "
            "LEFT JOIN main.images AS a ON a.image_id = p.pair_id / 2147483647 "
            "LEFT JOIN main.images AS b ON b.image_id = p.pair_id % 2147483647 "
            "WHERE p.run_id = ? AND (a.name IS NOT p.image1 OR b.name IS NOT p.image2) LIMIT 5",
            (run_id,),
        ).fetchall()
        if mismatched:
            shown = "; ".join(f"pair {pid} was {a} / {b}" for pid, a, b in mismatched)
            raise self.foreign(f"its images do not match the undo log ({shown})")
        recorded = self.conn.execute(
            "SELECT image_id, name, keypoints, keypoints_hash FROM undo.run_images "
            "WHERE run_id = ? ORDER BY image_id",
            (run_id,),
        ).fetchall()
        if recorded:
            now = {row[0]: tuple(row) for row in self.fingerprint(r[0] for r in recorded)}
            differ = [r for r in recorded if now.get(r[0]) != tuple(r)]
            if differ:
                image_id, name, count, _ = differ[0]
                current = now.get(image_id, (None, None, None, None))
                raise self.foreign(
                    f"{len(differ)} image(s) have other keypoints than when run {run_id} "
                    f"edited it (e.g. {name}: {count} keypoints then, {current[2]} now; "
                    "re-extracted features?)"
                )
            return
        self.check_inliers_fit_keypoints(run_id)

    def check_inliers_fit_keypoints(self, run_id: int) -> None:
        import numpy as np

        counts = dict(self.conn.execute("SELECT image_id, rows FROM main.keypoints"))
        for pair_id, n, cols, data in self.conn.execute(
            "SELECT pair_id, rows, cols, data FROM undo.saved_two_view_geometries "
            "WHERE run_id = ? AND rows > 0",
            (run_id,),
        ):
            image1, image2 = divmod(pair_id, MAX_IMAGE_ID)
            if not isinstance(data, bytes) or len(data) != n * cols * 4 or cols != 2:
                raise self.foreign(f"its saved row of pair {pair_id} is corrupt")
            inliers = np.frombuffer(data, np.uint32).reshape(n, 2)
            top = inliers.max(axis=0)
            if top[0] >= counts.get(image1, 0) or top[1] >= counts.get(image2, 0):
                raise self.foreign(
                    f"pair {pair_id}'s saved inliers index keypoint {int(top.max())}, beyond "
                    f"the {counts.get(image1, 0)} / {counts.get(image2, 0)} keypoints its "
                    "images have now"
                )

    def foreign(self, why: str) -> UndoError:
        return UndoError(
            f"{self.db.path}: the undo log {self.path} belongs to another database: {why}. "
            "Nothing was restored (--force does not override this check: restoring would "
            "corrupt the database)"
        )

    def _run(self, where: str, params: tuple = ()) -> sqlite3.Row | None:
        self.conn.row_factory = sqlite3.Row
        try:
            return self.conn.execute(f"SELECT * FROM undo.runs WHERE {where}", params).fetchone()
        finally:
            self.conn.row_factory = None

    def latest_applied(self) -> sqlite3.Row | None:
        return self._run("state = 'applied' ORDER BY run_id DESC LIMIT 1")

    def run_row(self, run_id: int) -> sqlite3.Row | None:
        return self._run("run_id = ?", (run_id,))

    def run_fields(self, run_id: int) -> tuple[RemoveMode, list[str], dict[str, list[str]]]:
        """(remove mode, tables, columns per table) of a run, checked: a log damaged or edited
        by hand is an :class:`UndoError` naming the run, never a traceback."""
        row = self.conn.execute(
            "SELECT remove_mode, tables, columns FROM undo.runs WHERE run_id = ?", (run_id,)
        ).fetchone()
        try:
            if row is None:
                raise ValueError("no such run")
            mode = RemoveMode(row[0])
            tables, columns = json.loads(row[1]), json.loads(row[2])
            if not (
                isinstance(tables, list)
                and tables
                and set(tables) <= set(EDITED_TABLES)
                and isinstance(columns, dict)
                and all(
                    isinstance(columns.get(t), list)
                    and columns[t]
                    and all(isinstance(c, str) for c in columns[t])
                    for t in tables
                )
            ):
                raise ValueError("its tables or columns are not what xdg-filter records")
        except (ValueError, TypeError) as err:  # json.JSONDecodeError is a ValueError
            raise UndoError(
                f"{self.path}: run {run_id} of the undo log is damaged ({err}); nothing was "
                "restored. Inspect it, or move it aside to start a new log (the runs it "
                "records can then no longer be undone)"
            ) from None
        return mode, tables, columns

    def check_complete(self, run_id: int) -> None:
        """The run records every pair it removed, and a saved row for each: a log truncated
        or edited by hand is refused before anything is restored."""
        (declared,) = self.conn.execute(
            "SELECT pairs FROM undo.runs WHERE run_id = ?", (run_id,)
        ).fetchone()
        (listed,) = self.conn.execute(
            "SELECT count(*) FROM undo.run_pairs WHERE run_id = ?", (run_id,)
        ).fetchone()
        (saved,) = self.conn.execute(
            "SELECT count(*) FROM undo.saved_two_view_geometries WHERE run_id = ?", (run_id,)
        ).fetchone()
        if not (declared == listed == saved):
            raise UndoError(
                f"{self.path}: run {run_id} of the undo log is incomplete (it removed "
                f"{declared} pair(s); {listed} are listed and {saved} saved); nothing was "
                "restored. Inspect the log: it may be damaged or edited by hand"
            )

    def count_runs(self) -> int:
        (count,) = self.conn.execute("SELECT count(*) FROM undo.runs").fetchone()
        return count

    def pending_that_committed(self) -> list[int]:
        """The pending runs whose owner is dead and whose edit the database shows committed:
        what :meth:`resolve_pending` would mark applied, found without writing anything
        (``--undo --dry-run``)."""
        found = []
        pending = [
            r[0] for r in self.conn.execute("SELECT run_id FROM undo.runs WHERE state = 'pending'")
        ]
        for run_id in pending:
            if not self.locks.try_acquire(run_id):
                continue  # its owner is alive: it settles the run itself
            try:
                if self.outcome(run_id) == "applied":
                    found.append(run_id)
            finally:
                self.locks.release(run_id)
        return found

    def count_applied(self) -> int:
        (count,) = self.conn.execute(
            "SELECT count(*) FROM undo.runs WHERE state = 'applied'"
        ).fetchone()
        return count

    def set_state(self, run_id: int, state: str) -> None:
        self.conn.execute("UPDATE undo.runs SET state = ? WHERE run_id = ?", (state, run_id))

    def state(self, run_id: int) -> str | None:
        row = self.conn.execute(
            "SELECT state FROM undo.runs WHERE run_id = ?", (run_id,)
        ).fetchone()
        return None if row is None else row[0]

    # -- settling runs a crash or an interrupt left pending ------------------------------

    def resolve_pending(self) -> list[int]:
        """Settle the pending runs whose owner is dead; returns the ids left pending (alive)."""
        alive = []
        pending = [
            r[0] for r in self.conn.execute("SELECT run_id FROM undo.runs WHERE state = 'pending'")
        ]
        for run_id in pending:
            if not self.locks.try_acquire(run_id):
                alive.append(run_id)
                continue
            try:
                self.settle(run_id)
            finally:
                self.locks.release(run_id)
        return alive

    def settle(self, run_id: int) -> str:
        """Look at the database to see whether the run's edit committed: mark it ``applied``,
        or drop it when the database is as before. The caller holds the run's lock."""
        state = self.state(run_id)
        if state != "pending":
            return "gone" if state is None else state
        outcome = self.outcome(run_id)
        if outcome == "dropped":
            self.drop_run(run_id)
            return "dropped"
        if outcome == "applied":
            self.set_state(run_id, "applied")
            return "applied"
        raise UndoError(
            f"{self.path}: run {run_id} was interrupted and the database matches neither "
            "its state before nor after that run; restore from a backup or inspect the "
            "undo log by hand"
        )

    def outcome(self, run_id: int) -> str | None:
        """What the database says of a pending run, writing nothing: "dropped" (it is as
        before the run), "applied" (the edit committed) or None (neither)."""
        mode, tables, _ = self.run_fields(run_id)
        if self.is_restored(run_id, tables):
            return "dropped"
        if not self.pairs_not_in_edited_state(run_id, mode, tables):
            return "applied"
        return None

    def drop_run(self, run_id: int) -> None:
        self.conn.execute("BEGIN")
        try:
            for table in (
                "runs",
                "run_pairs",
                "run_kept",
                "run_images",
                *(f"saved_{t}" for t in EDITED_TABLES),
            ):
                self.conn.execute(f"DELETE FROM undo.{table} WHERE run_id = ?", (run_id,))
            self.conn.execute("COMMIT")
        except BaseException:
            if self.conn.in_transaction:
                self.conn.execute("ROLLBACK")
            raise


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
