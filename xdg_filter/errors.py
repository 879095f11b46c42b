"""Errors a user can act on: one class per exit code, so a shell pipeline can rely on the code.

``ExitCode`` is the single list of codes; ``--help`` and the README table are generated from
its ``meaning`` texts (``exit_code_table``).
"""

from __future__ import annotations

import re
from enum import IntEnum


class ExitCode(IntEnum):
    """Process exit codes, each with the one-line meaning shown in ``--help`` and the README."""

    meaning: str

    def __new__(cls, value: int, meaning: str):
        member = int.__new__(cls, value)
        member._value_ = value
        member.meaning = meaning
        return member

    OK = 0, "done (also when nothing needed removing)"
    INTERNAL = 1, "internal error: a bug, please report it with the traceback"
    USAGE = 2, "bad usage, or an unsafe or unwritable output path (checked before scoring)"
    DATABASE_MISSING = 3, "database missing"
    NOT_SQLITE = 4, "not an SQLite file (a folder, an empty or special file), or a corrupt one"
    NOT_COLMAP = 5, "not a COLMAP database, or content it will not edit (see the message)"
    DATABASE_LOCKED = (
        6,
        "database, or its undo log, locked by another process (waited --lock-timeout)",
    )
    DATABASE_READ_ONLY = 7, "database or its folder read-only; use --dry-run"
    IMAGES = 8, "image folder missing, an image missing, unreadable or outside --images"
    SCORES = 9, "a score file that cannot be read or does not match the database"
    UNDO = 10, "undo refused: nothing to undo, pairs changed since, another database's log"
    WEIGHTS = 11, "model weights missing or not loadable"
    MAPPING = 12, "the mapper failed (after the edit: the message says how to undo it)"
    EVALUATION = 13, "evaluation input that cannot be used (evaluate commands)"
    DATABASE_CHANGED = 14, "another process changed the database meanwhile; nothing edited"
    OUTPUT = 15, "an output could not be written (disk full?); the database was not edited"
    INTERRUPTED = 130, "interrupted (Ctrl-C, SIGTERM); the message says whether the edit committed"


def exit_code_table(markdown: bool = False) -> str:
    """The exit codes and their meanings, for ``--help`` (plain) or the README (markdown)."""
    if markdown:
        rows = ["| code | meaning |", "|---|---|"]
        rows += [f"| {code.value} | {code.meaning} |" for code in ExitCode]
        return "\n".join(rows)
    return "\n".join(f"{code.value:>5}  {code.meaning}" for code in ExitCode)


def clip(text: str, width: int = 80) -> str:
    """``text`` cut to about ``width`` characters, its start and its end (where names differ:
    ``..._frame000001.png``), its length said: a damaged file's 5 MB "name" was echoed whole
    into an error message, image names of 5,000 characters filled the summary."""
    if len(text) <= width:
        return text
    tail = width // 3
    return f"{text[: width - tail]}...{text[-tail:]} ({len(text):,} characters)"


LONGEST_WORD = 1000  # no path a person types is longer; a name this long is unreadable anyway


def clip_words(text: str, longest: int = LONGEST_WORD) -> str:
    """``text`` with every run of more than ``longest`` non-space characters clipped, the rest
    (paths, numbers, the lines) as it is: for messages that quote a name or pycolmap's words."""
    return re.sub(rf"\S{{{longest + 1},}}", lambda m: clip(m.group(), longest), text)


class XdgFilterError(Exception):
    """Base class: ``str(err)`` is the message shown to the user, ``code`` the exit code."""

    code: ExitCode = ExitCode.INTERNAL


class UsageError(XdgFilterError):
    """Options that cannot work together, or an output path that must not be written."""

    code = ExitCode.USAGE


class DatabaseError(XdgFilterError):
    """Any refusal of the database file itself (the subclasses carry the exit code)."""

    code = ExitCode.NOT_COLMAP


class DatabaseMissing(DatabaseError):
    code = ExitCode.DATABASE_MISSING


class NotSqlite(DatabaseError):
    code = ExitCode.NOT_SQLITE


class NotColmap(DatabaseError):
    code = ExitCode.NOT_COLMAP


class DatabaseLocked(DatabaseError):
    code = ExitCode.DATABASE_LOCKED


class DatabaseReadOnly(DatabaseError):
    code = ExitCode.DATABASE_READ_ONLY


class DatabaseChanged(DatabaseError):
    """Another process wrote to the database while this run read or edited it."""

    code = ExitCode.DATABASE_CHANGED


class ImageError(XdgFilterError):
    code = ExitCode.IMAGES


class ScoresError(XdgFilterError):
    code = ExitCode.SCORES


class UndoError(XdgFilterError):
    code = ExitCode.UNDO


class WeightsError(XdgFilterError):
    code = ExitCode.WEIGHTS


class MappingError(XdgFilterError):
    code = ExitCode.MAPPING


class OutputError(XdgFilterError):
    """Writing an output failed after the checks passed (disk full, I/O error)."""

    code = ExitCode.OUTPUT


class DiskFull(OutputError, DatabaseError):
    """SQLite could not grow the database or the undo log; the transaction rolled back."""

    code = ExitCode.OUTPUT


class Interrupted(XdgFilterError):
    """Ctrl-C; the message says exactly what had been committed."""

    code = ExitCode.INTERRUPTED
