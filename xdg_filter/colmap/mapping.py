"""Mapping the (filtered) database with pycolmap, and what the models look like.

The caller must have closed every ``sqlite3`` connection to the database first: pycolmap opens
the file with its own SQLite (notes §1.6).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from xdg_filter.colmap.database import connect
from xdg_filter.errors import MappingError

MAPPERS = ("incremental", "global")


@dataclass(frozen=True)
class ModelSummary:
    """One reconstructed model (a connected component that COLMAP could register)."""

    registered: int
    points: int
    mean_reprojection_error: float
    image_names: tuple[str, ...]
    path: Path

    def to_json(self) -> dict:
        return {
            "registered": self.registered,
            "points": self.points,
            "mean_reprojection_error": round(self.mean_reprojection_error, 4),
            "path": str(self.path),
        }


@dataclass(frozen=True)
class MappingResult:
    mapper: str
    models: tuple[ModelSummary, ...]  # most registered images first
    images_total: int
    output: Path
    seconds: float

    @property
    def registered_total(self) -> int:
        return sum(m.registered for m in self.models)

    @property
    def registered_text(self) -> str:
        """Registered images per model as the paper writes them, e.g. ``571 + 83``."""
        return " + ".join(str(m.registered) for m in self.models) or "0"

    def to_json(self) -> dict:
        return {
            "mapper": self.mapper,
            "models": [m.to_json() for m in self.models],
            "registered_total": self.registered_total,
            "images_total": self.images_total,
            "output": str(self.output),
            "seconds": round(self.seconds, 3),
        }


@contextlib.contextmanager
def colmap_log_level(verbose: bool):
    """COLMAP's glog writes dozens of lines per mapping to fd 2; keep errors only by default."""
    import pycolmap

    previous = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 0 if verbose else 2
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = previous


def copy_database(source: Path, target: Path) -> None:
    """A WAL-safe copy (SQLite's backup API; ``shutil.copy`` can miss the -wal file)."""
    src = connect(source, writable=False, lock_timeout=5.0)
    try:
        dst = sqlite3.connect(target)
        try:
            src.backup(dst)
        finally:
            dst.close()
    finally:
        src.close()


def prepare_output(output: Path) -> None:
    """Create the model folder (checked before the edit, so a bad --output edits nothing)."""
    try:
        output.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise MappingError(f"{output}: cannot create the model folder ({err.strerror})") from err
    if not os.access(output, os.W_OK | os.X_OK):
        raise MappingError(f"{output}: the model folder is not writable")


def clear_previous_models(output: Path) -> None:
    """Remove numbered model folders of an earlier run, so no stale model is left behind."""
    if not output.is_dir():
        return
    for child in output.iterdir():
        if child.is_dir() and child.name.isdigit() and (child / "images.bin").exists():
            shutil.rmtree(child)


def run_mapping(
    database: Path,
    images: Path | None,
    output: Path,
    *,
    images_total: int,
    mapper: str = "incremental",
    num_threads: int = -1,
    seed: int = 0,
    min_num_matches: int = 15,
    verbose: bool = False,
    progress: bool = True,
) -> MappingResult:
    """Map ``database`` into ``output/<k>/`` and summarise every model."""
    import pycolmap

    if mapper not in MAPPERS:
        raise ValueError(f"mapper must be one of {MAPPERS}")
    prepare_output(output)
    clear_previous_models(output)
    # pycolmap checks that image_path exists even when it reads no image (extract_colors off).
    image_path = str(images) if images is not None else str(database.parent)
    start = time.perf_counter()
    with colmap_log_level(verbose):
        try:
            if mapper == "incremental":
                options = pycolmap.IncrementalPipelineOptions(
                    num_threads=num_threads,
                    random_seed=seed,
                    min_num_matches=min_num_matches,
                    extract_colors=images is not None,
                )
                with tqdm(
                    total=images_total,
                    desc="mapping",
                    unit="image",
                    disable=None if progress else True,
                    leave=False,
                ) as bar:
                    # Called once per registered image (in every model); raising here, as
                    # Ctrl-C does, stops the mapper cleanly.
                    models = pycolmap.incremental_mapping(
                        str(database),
                        image_path,
                        str(output),
                        options=options,
                        next_image_callback=lambda: bar.update(1),
                    )
            else:
                options = pycolmap.GlobalPipelineOptions(
                    num_threads=num_threads, random_seed=seed, min_num_matches=min_num_matches
                )
                models = pycolmap.global_mapping(
                    str(database), image_path, str(output), options=options
                )
        except (RuntimeError, ValueError) as err:
            raise MappingError(f"the {mapper} mapper failed on {database}: {err}") from err
    seconds = time.perf_counter() - start
    summaries = []
    for index, rec in sorted(models.items()):
        names = tuple(sorted(rec.image(i).name for i in rec.reg_image_ids()))
        summaries.append(
            ModelSummary(
                registered=rec.num_reg_images(),
                points=rec.num_points3D(),
                mean_reprojection_error=float(rec.compute_mean_reprojection_error()),
                image_names=names,
                path=output / str(index),
            )
        )
    summaries.sort(key=lambda m: -m.registered)
    return MappingResult(mapper, tuple(summaries), images_total, output, seconds)
