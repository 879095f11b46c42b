"""Click options that more than one command takes, each declared once.

An option's parameter name is the field name of the dataclass it fills (``FilterOptions``,
``ScorerOptions``), so :func:`fill` builds the dataclass from click's keyword arguments with no
hand copy. Each factory takes overrides (a command-specific help text, another default).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import click

from xdg_filter.colmap.sqlite_files import not_utf8_problem
from xdg_filter.defaults import (
    CONFLICT_MAX_IMAGES,
    DEFAULT_MIN_INLIERS,
    DEFAULT_RESOLUTION,
    DEFAULT_THRESHOLD,
)
from xdg_filter.scorers import SCORER_NAMES

PATH = click.Path(path_type=Path)
SQLITE_MAX_INTEGER = 2**63 - 1  # a larger --min-inliers cannot be an SQL parameter


class DatabasePath(click.Path):
    """A COLMAP database argument: a path SQLite and pycolmap can take.

    An empty argument (``""``, a shell variable left unset) named the current folder, and its
    side files had no name: a ValueError traceback. A name that is not valid UTF-8 opened, but
    SQLite's ATTACH of the undo log and pycolmap take UTF-8 text only: a UnicodeEncodeError
    traceback mid-run (the database untouched).
    """

    name = "database"

    def __init__(self):
        super().__init__(path_type=Path)

    def convert(self, value, param, ctx):
        if isinstance(value, str) and not value.strip():
            self.fail("an empty path: name the COLMAP database file", param, ctx)
        path = super().convert(value, param, ctx)
        if problem := not_utf8_problem(path):
            self.fail(problem, param, ctx)
        return path


class FiniteFloatRange(click.FloatRange):
    """A FloatRange that refuses NaN (every comparison with NaN is false, so a range lets it
    through: ``--threshold nan`` reached the run and ended in a traceback)."""

    def convert(self, value, param, ctx):
        number = super().convert(value, param, ctx)
        if not math.isfinite(number):
            self.fail(f"{value!r} is not a number in the range", param, ctx)
        return number


def shared(*declarations, **attributes):
    def option(**overrides):
        return click.option(*declarations, **{**attributes, **overrides})

    return option


images_option = shared(
    "--images",
    type=PATH,
    help="The image folder of the database (COLMAP's --image_path); the XDG scorer reads the images.",
)
scorer_option = shared(
    "--scorer",
    type=click.Choice(SCORER_NAMES),
    default="auto",
    show_default=True,
    help="auto: --scores files when given, else XDG when its weights are found, else the "
    "weight-free conflict scorer (maps a private copy of the database once a round, until a "
    "round removes nothing or after six, cuts groups of images that contradict each other, "
    "and maps again where its last model still puts apart two photos taken one after the "
    "other -- the order of the names, where the pairs show the photos were taken in it: "
    "IMG_0001, IMG_0002, ...), or past "
    f"{CONFLICT_MAX_IMAGES} images the geometric one. geometric: the match graph only, no "
    "mapping. conflict: always maps. file: reads --scores.",
)
threshold_option = shared(
    "--threshold",
    "-t",
    type=FiniteFloatRange(0, 1),
    default=DEFAULT_THRESHOLD,
    show_default=True,
    help="Remove a pair iff p(match) < THRESHOLD. Higher removes more.",
)
min_inliers_option = shared(
    "--min-inliers",
    type=click.IntRange(1, SQLITE_MAX_INTEGER),
    default=DEFAULT_MIN_INLIERS,
    show_default=True,
    help="Pairs with fewer verified inliers are counted, left untouched and never scored (the mapper's min_num_matches).",
)
weights_option = shared(
    "--weights",
    type=PATH,
    help="XDG checkpoint (xdg.pth). Default: $XDG_FILTER_WEIGHTS, then ~/.cache/xdg-filter/xdg.pth.",
)
device_option = shared(
    "--device", default="auto", show_default=True, help="Device: auto, cpu, cuda, cuda:N."
)
batch_size_option = shared(
    "--batch-size", type=click.IntRange(1), help="XDG pairs per forward pass (default: automatic)."
)
resolution_option = shared(
    "--resolution",
    type=click.IntRange(14),
    default=DEFAULT_RESOLUTION,
    show_default=True,
    help="XDG input size (square, a multiple of 14).",
)
dtype_option = shared(
    "--dtype",
    type=click.Choice(["auto", "fp32", "bf16", "fp16"]),
    default="auto",
    show_default=True,
    help="XDG compute precision (auto: bf16 on CUDA from Ampere, fp16 before; bf16 on a CPU with AMX or AVX512-BF16, else fp32).",
)
json_option = shared("--json", "as_json", is_flag=True, help="Print one JSON object on stdout.")


def xdg_model_options(function):
    """The options that choose and run the XDG model (filter and evaluate pairs)."""
    for option in reversed(
        [
            weights_option(),
            device_option(),
            batch_size_option(),
            resolution_option(),
            dtype_option(),
        ]
    ):
        function = option(function)
    return function


def fill(cls, kw: dict, **extra):
    """``cls(**...)`` from the click keyword arguments whose names are ``cls``'s fields."""
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: v for k, v in kw.items() if k in names}, **extra)


def not_zero_threads(ctx, param, value: int) -> int:
    """A click callback for pycolmap thread counts: -1 (all cores) or at least 1; 0 is refused
    (exit 2)."""
    if value == 0:
        raise click.BadParameter("0 threads: use 1, more, or -1 for all cores", param=param)
    return value
