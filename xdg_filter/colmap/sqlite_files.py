"""Opening an SQLite file safely: what it is, whether we may write it, and reading it
without leaving a trace or reading a torn state.

No COLMAP here: :mod:`xdg_filter.colmap.database` validates the schema and reads the content.
"""

from __future__ import annotations

import os
import shutil
import sqlite3
import stat
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

from xdg_filter.errors import (
    DatabaseChanged,
    DatabaseError,
    DatabaseLocked,
    DatabaseMissing,
    DatabaseReadOnly,
    DiskFull,
    NotColmap,
    NotSqlite,
)

SQLITE_MAGIC = b"SQLite format 3\x00"

# SQLite's side files: while a connection is open in WAL mode, and a rollback journal.
SQLITE_SIDE_SUFFIXES = ("-wal", "-shm", "-journal")


def not_utf8_problem(path: Path) -> str | None:
    """Why SQLite cannot take ``path`` (resolved: the folders above it count too), or None.

    Python holds a name that is not valid UTF-8 with surrogate escapes; it opens, but SQLite's
    ATTACH (the undo log) and pycolmap take UTF-8 text only.
    """
    real = os.path.realpath(path)
    try:
        real.encode("utf-8")
    except UnicodeEncodeError:
        shown = real.encode("utf-8", "surrogateescape")
        return (
            f"{shown!r} is not valid UTF-8: SQLite and pycolmap take UTF-8 file names only; "
            "rename the file or the folder above it"
        )
    return None


def side_files(path: Path) -> list[Path]:
    """``path`` and the files SQLite keeps beside it (present or not)."""
    return [path, *(path.with_name(path.name + suffix) for suffix in SQLITE_SIDE_SUFFIXES)]


def check_is_sqlite_file(path: Path) -> None:
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        raise DatabaseMissing(f"{path}: no such file") from None
    except OSError as err:
        raise NotSqlite(f"{path}: cannot read the file ({err.strerror})") from None
    if stat.S_ISDIR(mode):
        raise NotSqlite(
            f"{path}: is a folder, not a COLMAP database file (pass the database.db inside it)"
        )
    if not stat.S_ISREG(mode):
        # A FIFO would block the open, a device would be read forever.
        raise NotSqlite(f"{path}: not a regular file (a pipe, device or socket)")
    try:
        with open(path, "rb") as handle:
            header = handle.read(len(SQLITE_MAGIC))
    except OSError as err:
        raise NotSqlite(f"{path}: cannot read the file ({err.strerror})") from None
    if header != SQLITE_MAGIC:
        what = "an empty file" if not header else "not an SQLite file"
        raise NotSqlite(
            f"{path}: {what}, so not a COLMAP database (expected a database.db written by "
            "colmap feature_extractor / pycolmap)"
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
    longest = ".xdg-undo.sqlite-journal"  # the longest name written beside the database
    if (over := name_over_limit(os.path.realpath(path), longest)) is not None:
        raise DatabaseReadOnly(
            f"{path}: the file name is too long for the undo log beside it ({over[0]} "
            f"bytes with '{longest}'; the limit is {over[1]}); rename the database, or use "
            "--dry-run"
        )
    if is_read_only(path):
        raise DatabaseReadOnly(
            f"{path}: the file is read-only; make it writable or use --dry-run to score and "
            "report without editing"
        )
    if not os.access(path.parent if str(path.parent) else Path("."), os.W_OK | os.X_OK):
        raise DatabaseReadOnly(
            f"{path.parent}: the folder is read-only, so neither SQLite's journal nor the undo "
            "log can be written beside the database; use --dry-run, or copy the database to a "
            "writable place"
        )


def name_over_limit(path: str, extra: str = "") -> tuple[int, int] | None:
    """(bytes, the file system's limit) when the name of ``path`` plus ``extra`` (a suffix
    that will be added to it) is too long for its folder, else None."""
    name = os.fsencode(os.path.basename(path) + extra)
    try:
        limit = os.pathconf(os.path.dirname(path) or ".", "PC_NAME_MAX")
    except (OSError, ValueError):
        limit = 255
    return (len(name), limit) if len(name) > limit else None


def folder_target_problem(path: str) -> str | None:
    """Why no output folder (models, a report) can be created or written at ``path`` (an
    absolute, resolved path), or None: it is a file, or the nearest existing folder above it is
    a file or read-only."""
    if os.path.exists(path) and not os.path.isdir(path):
        return "is a file; give a folder"
    existing = path
    while not os.path.exists(existing) and os.path.dirname(existing) != existing:
        existing = os.path.dirname(existing)
    if not os.path.isdir(existing):
        return f"cannot create the folder ({existing} is a file)"
    if not os.access(existing, os.W_OK | os.X_OK):
        return f"cannot create the folder (the folder {existing} is read-only)"
    return None


def connect(
    path: Path, *, writable: bool, lock_timeout: float, immutable: bool = False
) -> sqlite3.Connection:
    uri = path.resolve().as_uri()
    if not writable:
        uri += "?mode=ro&immutable=1" if immutable else "?mode=ro"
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


class FileStamp(NamedTuple):
    """What changes when anything writes the main database file."""

    device: int
    inode: int
    size: int
    mtime_ns: int

    @classmethod
    def of(cls, path: Path) -> FileStamp:
        st = path.stat()
        return cls(st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)


def database_stamp(path: Path) -> tuple[FileStamp, FileStamp | None]:
    """What changes when another process writes the database at ``path``: the main file's
    stamp and its write-ahead log's (a WAL database's writes reach the main file only at a
    checkpoint)."""
    wal = path.with_name(path.name + "-wal")
    return FileStamp.of(path), FileStamp.of(wal) if wal.exists() else None


def check_database_unchanged(path: Path, stamp: tuple, doing: str) -> None:
    """Raise :class:`DatabaseChanged` when the database at ``path`` is no longer ``stamp``
    (:func:`database_stamp`); ``doing`` says what this run was doing meanwhile."""
    if database_stamp(path) != stamp:
        raise DatabaseChanged(
            f"{path}: another process wrote to the database while {doing}; nothing was "
            "edited. Run again when it is done"
        )


@dataclass
class Reader:
    """An open connection and how it reads: directly, as a checked snapshot, or from a copy."""

    connection: sqlite3.Connection
    stamp: FileStamp | None = None  # immutable reads: the file must still be this at the end
    copy: tempfile.TemporaryDirectory | None = None  # a rolled-back copy (hot journal)
    note: str = ""

    def check_unchanged(self, path: Path) -> None:
        if self.stamp is not None and FileStamp.of(path) != self.stamp:
            raise DatabaseChanged(
                f"{path}: another process wrote to the database while this run read it; the "
                "results would not be trustworthy, so nothing is reported. Run again when it "
                "is done"
            )

    def close(self) -> None:
        self.connection.close()
        if self.copy is not None:
            self.copy.cleanup()


def journal_mode_is_wal(path: Path) -> bool:
    """The file format bytes of the header (offset 18-19) are 2 for WAL, 1 for rollback."""
    with open(path, "rb") as handle:
        header = handle.read(20)
    return len(header) == 20 and header[18] == 2


def open_read_only(path: Path, lock_timeout: float) -> Reader:
    """Open for reading without writing anything beside the file, and without reading a
    torn or half-rolled-back state.

    - Rollback-journal files (``journal_mode=DELETE``): ``mode=ro``, with SQLite's own shared
      locks; it creates no side file. A hot journal (a writer killed mid-transaction) needs a
      rollback that a read-only connection cannot do, so the file and its journal are copied
      to a temporary folder and the copy is rolled back and read.
    - WAL files (COLMAP's mode) with a ``-wal`` beside them: another process has it open;
      ``mode=ro`` reads through its WAL (the side files exist already).
    - WAL files without ``-wal``: even a read-only connection would create ``-wal``/``-shm``,
      so the file is read as ``immutable`` (no locks, no side files) and its stamp (inode,
      size, mtime) is checked when the read ends: a writer that appears meanwhile writes to a
      new ``-wal`` and can only change the main file by a checkpoint, which the stamp sees.
    """
    wal = path.with_name(path.name + "-wal")
    journal = path.with_name(path.name + "-journal")
    if journal_mode_is_wal(path) and not wal.exists() and not journal.exists():
        stamp = FileStamp.of(path)
        return Reader(
            connect(path, writable=False, lock_timeout=lock_timeout, immutable=True), stamp
        )
    try:
        return Reader(connect(path, writable=False, lock_timeout=lock_timeout))
    except DatabaseReadOnly:
        if not journal.exists():
            raise
    # A hot journal: roll back a private copy, exactly as the next writer would.
    folder = tempfile.TemporaryDirectory(prefix="xdg-filter-rollback-")
    copy = Path(folder.name) / path.name
    try:
        shutil.copyfile(path, copy)
        shutil.copyfile(journal, copy.with_name(copy.name + "-journal"))
        connection = connect(copy, writable=True, lock_timeout=lock_timeout)
        connection.execute("SELECT count(*) FROM sqlite_master").fetchone()
    except BaseException:
        folder.cleanup()
        raise
    note = (
        f"{journal.name} is a hot journal (a writer was interrupted mid-transaction): this "
        "read-only run read a rolled-back copy, which is what the next writer will see"
    )
    return Reader(connection, copy=folder, note=note)


def classify_sqlite_error(err: sqlite3.Error, path: Path) -> DatabaseError:
    text = str(err)
    if "locked" in text or "busy" in text:
        return DatabaseLocked(
            f"{path}: the database is locked by another process (a running COLMAP matcher or "
            "mapper?); wait for it to finish and try again"
        )
    if "readonly" in text or "read-only" in text:
        return DatabaseReadOnly(
            f"{path}: cannot write to the database ({text}); use --dry-run to only score"
        )
    if "not a database" in text or "malformed" in text or "corrupt" in text:
        return NotSqlite(
            f"{path}: not a valid SQLite database ({text}); restore it from a backup, or "
            "try `sqlite3 DATABASE .recover`"
        )
    if "full" in text or "disk I/O" in text:
        return DiskFull(
            f"{path}: SQLite could not write ({text}): is the disk full? The transaction was "
            "rolled back, so the database is as it was. Free some space and run again"
        )
    if "unable to open" in text:
        return NotSqlite(f"{path}: cannot read the database ({text})")
    return NotColmap(f"{path}: SQLite error: {text}")
