"""Every path a run will write, checked before anything is scored, and written atomically.

A run writes its outputs (``--scores-out``, ``--pairs-out``, ``--graph-png``, ``--output``,
the score store) next to files that must never be overwritten: the database, SQLite's side
files beside it, the undo log and its lock, the score store and the score files it reads.
:func:`check_outputs` resolves each output the way the kernel will (symlinks, ``..``, hard
links by inode) and refuses, with :class:`~xdg_filter.errors.UsageError` (exit 2), any that
lands on one of those, a folder where a file is expected, a special file, a missing or
read-only folder, or an unsupported picture type. :func:`write_atomic` then writes through a
temporary file and a rename, so a failed write (disk full) leaves the old file whole.
"""

from __future__ import annotations

import contextlib
import os
import sqlite3
import stat
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from xdg_filter.colmap.sqlite_files import folder_target_problem, name_over_limit, side_files
from xdg_filter.colmap.undo_log import lock_path, undo_log_path
from xdg_filter.defaults import score_store_path
from xdg_filter.errors import OutputError, UsageError

PICTURE_SUFFIXES = (".png", ".jpg", ".jpeg")


@dataclass(frozen=True)
class Output:
    """One path a run will write: ``option`` names it in messages."""

    option: str
    path: Path
    folder: bool = False  # a folder of models (--output), else one file
    sqlite: bool = False  # an SQLite file we own (the score store): it may exist as one
    suffixes: tuple[str, ...] = ()  # allowed name endings, when the format depends on it


def protected_files(
    database: Path, score_store: Path | None = None, inputs: Iterable[Path] = ()
) -> dict[str, str]:
    """real path -> what it is, for every file no output may ever land on."""
    protected: dict[str, str] = {}

    def add(path: Path, what: str) -> None:
        for side, name in zip(side_files(path), ("", "-wal", "-shm", "-journal"), strict=True):
            protected.setdefault(os.path.realpath(side), f"{what}{name and ' ' + name}")

    add(database, "the database")
    # SQLite keeps -wal/-shm/-journal beside the file a symlinked database points at.
    add(Path(os.path.realpath(database)), "the database")
    add(undo_log_path(database), "the undo log")
    protected.setdefault(os.path.realpath(lock_path(database)), "the undo lock file")
    add(score_store_path(database), "the score store")
    if score_store is not None:
        add(score_store, "the score store")
    for path in inputs:
        protected.setdefault(os.path.realpath(path), f"the input {path}")
    return protected


def inode(path: str) -> tuple[int, int] | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino


def check_outputs(outputs: Sequence[Output], protected: dict[str, str]) -> None:
    """Refuse (exit 2) any output that is unsafe or cannot be written; touches nothing."""
    by_inode = {inode(p): what for p, what in protected.items() if inode(p) is not None}
    seen: dict[str, str] = {}
    for out in outputs:
        real = os.path.realpath(out.path)
        where = f"{out.option} {out.path}"
        what = protected.get(real) or by_inode.get(inode(real))
        if what is not None:
            raise UsageError(
                f"{where}: that is {what}; writing there would destroy it. Choose another path"
            )
        if real in seen:
            raise UsageError(f"{where}: the same file as {seen[real]}")
        seen[real] = where
        if out.folder:
            check_folder_target(real, where)
        else:
            check_file_target(out, real, where)


def check_models_hold_nothing(output: Path, option: str, guarded: dict[str, str]) -> None:
    """Refuse (exit 2) an ``output`` whose numbered folders, the ones a mapping replaces,
    hold one of the ``guarded`` paths (real path -> what it is): ``--overwrite`` consents to
    replacing models, never to deleting the database, its undo log or the images with them."""
    real = Path(os.path.realpath(output))
    if not real.is_dir():
        return
    for entry in sorted(real.iterdir()):
        if not entry.name.isdigit() or entry.is_symlink() or not entry.is_dir():
            continue  # a link is replaced, not followed
        for path, what in guarded.items():
            target = Path(path)
            if target == entry or entry in target.parents:
                raise UsageError(
                    f"{option} {output}: its model folder {entry.name}/ holds {what} "
                    f"({path}); replacing the models would delete it. Choose another {option}"
                )


def check_file_target(out: Output, real: str, where: str) -> None:
    if out.suffixes and not real.lower().endswith(out.suffixes):
        raise UsageError(f"{where}: unsupported file type; use one of {', '.join(out.suffixes)}")
    try:
        st = os.stat(real)
    except FileNotFoundError:
        st = None
    except OSError as err:
        raise UsageError(f"{where}: cannot be written ({err.strerror})") from None
    if st is not None:
        if stat.S_ISDIR(st.st_mode):
            raise UsageError(f"{where}: is a folder; give a file name")
        if not stat.S_ISREG(st.st_mode):
            raise UsageError(f"{where}: is not a regular file (a pipe, device or socket)")
        if not os.access(real, os.W_OK) or not st.st_mode & 0o222:
            raise UsageError(f"{where}: the file is read-only")
        if out.sqlite:
            check_own_sqlite(real, where)
        elif is_sqlite_file(real):
            # Some database or undo log under another name (a hard link, say): never a
            # text file or a picture to replace.
            raise UsageError(
                f"{where}: exists and is an SQLite database (a COLMAP database or an undo "
                "log?), not a file this option writes; choose another path"
            )
    parent = os.path.dirname(real)
    if not os.path.isdir(parent):
        raise UsageError(f"{where}: the folder {parent} does not exist")
    if (over := name_over_limit(real)) is not None:
        raise UsageError(
            f"{where}: the file name is too long ({over[0]} bytes; the limit is {over[1]})"
        )
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UsageError(f"{where}: the folder {parent} is read-only")


def is_sqlite_file(real: str) -> bool:
    try:
        with open(real, "rb") as handle:
            return handle.read(16) == b"SQLite format 3\x00"
    except OSError:
        return False


def check_own_sqlite(real: str, where: str) -> None:
    """An existing score store must be one: never turn someone's database into one."""
    with open(real, "rb") as handle:
        header = handle.read(16)
    if not header:
        return
    if header != b"SQLite format 3\x00":
        raise UsageError(f"{where}: exists and is not a score store (not an SQLite file)")
    uri = Path(real).as_uri() + "?mode=ro&immutable=1"
    try:
        connection = sqlite3.connect(uri, uri=True)
        try:
            tables = {
                r[0]
                for r in connection.execute("SELECT name FROM sqlite_master WHERE type='table'")
            }
        finally:
            connection.close()
    except sqlite3.DatabaseError as err:
        raise UsageError(f"{where}: exists and cannot be read as a score store ({err})") from None
    if not tables <= {"scores"}:
        raise UsageError(
            f"{where}: exists and is not a score store (it has the tables "
            f"{', '.join(sorted(tables))}); choose another path"
        )


def check_folder_target(real: str, where: str) -> None:
    problem = folder_target_problem(real)
    if problem:
        raise UsageError(f"{where}: {problem}")


def write_atomic(path: Path, data: bytes | str, *, option: str) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename, following a symlink
    to its target; an I/O error (disk full) is an :class:`OutputError` and leaves any old
    file as it was."""
    real = Path(os.path.realpath(path))
    payload = data.encode("utf-8") if isinstance(data, str) else data
    fd, temporary = None, None
    try:
        # The name's first characters only: a target name near the file system's limit
        # (255 bytes) must not make its temporary name too long.
        fd, temporary = tempfile.mkstemp(
            prefix=f".{real.name[:64]}.", suffix=".partial", dir=real.parent
        )
        with os.fdopen(fd, "wb") as handle:
            fd = None
            handle.write(payload)
            handle.flush()
            os.fsync(handle.fileno())
        with contextlib.suppress(OSError):
            os.chmod(temporary, 0o666 & ~current_umask())
        os.replace(temporary, real)
        temporary = None
    except OSError as err:
        raise OutputError(
            f"{option} {path}: cannot write the file ({err.strerror or err})"
        ) from None
    finally:
        if fd is not None:
            os.close(fd)
        if temporary is not None:
            with contextlib.suppress(OSError):
                os.unlink(temporary)


def current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
