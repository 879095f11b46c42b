"""Errors a user can act on, each with the exit code a shell pipeline can rely on."""

from __future__ import annotations

from enum import IntEnum


class ExitCode(IntEnum):
    """Process exit codes (documented in the README)."""

    OK = 0
    INTERNAL = 1  # a bug: please report it
    USAGE = 2  # bad command-line usage (click's own code)
    DATABASE_MISSING = 3
    NOT_SQLITE = 4
    NOT_COLMAP = 5  # an SQLite file without the COLMAP schema, or a schema we cannot edit
    DATABASE_LOCKED = 6
    DATABASE_READ_ONLY = 7
    IMAGES = 8  # image folder missing, an image missing or unreadable
    SCORES = 9  # a score file that does not match the database
    UNDO = 10  # nothing to undo, or the database changed since the run being undone
    WEIGHTS = 11  # model weights missing or not loadable
    MAPPING = 12  # the mapper failed
    EVALUATION = 13  # evaluation input that cannot be used (labels, models)
    INTERRUPTED = 130


class XdgFilterError(Exception):
    """Base class: ``str(err)`` is the message shown to the user, ``code`` the exit code."""

    code: ExitCode = ExitCode.INTERNAL

    def __init__(self, message: str, code: ExitCode | None = None):
        super().__init__(message)
        if code is not None:
            self.code = code


class DatabaseError(XdgFilterError):
    code = ExitCode.NOT_COLMAP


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
