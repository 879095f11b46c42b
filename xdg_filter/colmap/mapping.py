"""Mapping the (filtered) database with pycolmap, and what the models look like.

The caller must have closed every ``sqlite3`` connection to the database first: pycolmap opens
the file with its own SQLite (notes §1.6).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import sqlite3
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from xdg_filter.colmap.sqlite_files import folder_target_problem, open_read_only
from xdg_filter.errors import MappingError, UsageError

MAPPERS = ("incremental", "global")

# What this tool wrote into a model folder, so that a later run replaces only its own models.
MANIFEST = ".xdg-filter-models.json"


@dataclass(frozen=True)
class ModelSummary:
    """One reconstructed model (a connected component that COLMAP could register)."""

    registered: int
    points: int
    mean_reprojection_error: float
    image_names: tuple[str, ...]
    path: Path

    @classmethod
    def of(cls, reconstruction, path: Path) -> ModelSummary:
        """The summary of a ``pycolmap.Reconstruction`` stored at ``path``."""
        rec = reconstruction
        return cls(
            registered=rec.num_reg_images(),
            points=rec.num_points3D(),
            mean_reprojection_error=float(rec.compute_mean_reprojection_error()),
            image_names=tuple(sorted(rec.image(i).name for i in rec.reg_image_ids())),
            path=Path(path),
        )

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
        """Images registered in any model, each counted once: pycolmap's mapper can register
        an image in two models (a later model may start from images an earlier one holds)."""
        return len(set().union(*(m.image_names for m in self.models)))

    @property
    def in_several_models(self) -> int:
        """Images registered in more than one model."""
        return sum(m.registered for m in self.models) - self.registered_total

    @property
    def registered_text(self) -> str:
        """Registered images per model as the paper writes them, e.g. ``571 + 83``."""
        return " + ".join(str(m.registered) for m in self.models) or "0"

    def to_json(self) -> dict:
        return {
            "mapper": self.mapper,
            "models": [m.to_json() for m in self.models],
            "registered_total": self.registered_total,
            "in_several_models": self.in_several_models,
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
    """A WAL-safe copy (SQLite's backup API; ``shutil.copy`` can miss the -wal file), read
    without leaving anything beside ``source``."""
    reader = open_read_only(source, lock_timeout=5.0)
    try:
        dst = sqlite3.connect(target)
        try:
            reader.connection.backup(dst)
        finally:
            dst.close()
        reader.check_unchanged(source)
    finally:
        reader.close()


def prepare_output(output: Path) -> None:
    """Create the model folder (checked before the edit, so a bad --output edits nothing)."""
    if output.exists() and not output.is_dir():
        raise UsageError(f"{output}: --output must be a folder, and this is a file")
    try:
        output.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise MappingError(f"{output}: cannot create the model folder ({err.strerror})") from err
    if not os.access(output, os.W_OK | os.X_OK):
        raise MappingError(f"{output}: the model folder is not writable")


def model_files(folder: Path) -> dict[str, list[int]]:
    """name -> [size, mtime_ns] of each file in a model folder (what the manifest records)."""
    files = {}
    for child in sorted(folder.iterdir()):
        st = child.lstat()
        files[child.name] = [st.st_size, st.st_mtime_ns]
    return files


def read_manifest(output: Path) -> dict[str, dict]:
    try:
        data = json.loads((output / MANIFEST).read_text(encoding="utf-8"))
        return {str(k): v for k, v in data["models"].items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return {}


def foreign_models(output: Path) -> list[str]:
    """Numbered entries of ``output`` that are not models this tool wrote there, unchanged.

    A folder is ours when the manifest lists it and its files have exactly the sizes and
    modification times recorded when it was written.
    """
    if not output.is_dir():
        return []
    ours = read_manifest(output)
    foreign = []
    for child in sorted(output.iterdir()):
        if not child.name.isdigit():
            continue
        own = (
            child.name in ours
            and child.is_dir()
            and not child.is_symlink()
            and model_files(child) == ours[child.name].get("files")
        )
        if not own:
            foreign.append(child.name)
    return foreign


def check_model_output(output: Path, overwrite: bool) -> None:
    """Before a library caller's mapping: ``output`` is a folder we may create or write
    (:func:`~xdg_filter.colmap.sqlite_files.folder_target_problem`, the check every folder
    output of a filter run gets) that holds no foreign model folder
    (:func:`refuse_foreign_models`)."""
    problem = folder_target_problem(os.path.realpath(output))
    if problem:
        raise UsageError(f"--output {output}: {problem}")
    refuse_foreign_models(output, overwrite)


def refuse_foreign_models(output: Path, overwrite: bool) -> None:
    """``output`` holds no numbered model folder that this tool did not write (unless
    ``overwrite``)."""
    foreign = foreign_models(output)
    if foreign and not overwrite:
        raise UsageError(
            f"{output}: holds numbered model folder(s) {', '.join(foreign)} that an earlier "
            "run of xdg-filter did not write (or that changed since); nothing was scored. "
            "Choose another --output, or pass --overwrite to replace them"
        )


def install_models(staging: Path, output: Path, overwrite: bool) -> None:
    """Move the freshly mapped ``staging/<k>`` folders into ``output``.

    Replaced: our own earlier models (also those beyond the new count, so no stale model is
    left behind) and, with ``overwrite``, foreign numbered entries in the way. Nothing else
    in ``output`` is touched.
    """
    new = sorted((c.name for c in staging.iterdir() if c.name.isdigit()), key=int)
    ours = set(read_manifest(output))
    foreign = set(foreign_models(output))
    if foreign & set(new) and not overwrite:
        raise UsageError(f"{output}: model folder(s) {sorted(foreign & set(new))} appeared")
    for name in sorted((ours - foreign) | (foreign & set(new))):
        target = output / name
        if target.is_symlink() or not target.is_dir():
            target.unlink(missing_ok=True)
        else:
            shutil.rmtree(target)
    manifest = {}
    for name in new:
        os.replace(staging / name, output / name)
        manifest[name] = {"files": model_files(output / name)}
    text = json.dumps({"tool": "xdg-filter", "models": manifest}, indent=1)
    partial = output / (MANIFEST + ".partial")
    partial.write_text(text, encoding="utf-8")
    os.replace(partial, output / MANIFEST)


def database_tables(database: Path) -> set[str]:
    reader = open_read_only(database, lock_timeout=5.0)
    try:
        rows = reader.connection.execute("SELECT name FROM sqlite_master WHERE type = 'table'")
        return {r[0] for r in rows}
    finally:
        reader.close()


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
    min_model_size: int = 10,  # pycolmap's default; the demo keeps smaller models
    verbose: bool = False,
    progress: bool = True,
    overwrite: bool = False,
) -> MappingResult:
    """Map ``database`` into ``output/<k>/`` and summarise every model.

    pycolmap maps into a private folder inside ``output``; only when it has finished are the
    new models moved into place (see :func:`install_models`), so a failed or interrupted
    mapping leaves ``output`` as it was.
    """
    if mapper not in MAPPERS:
        raise ValueError(f"mapper must be one of {MAPPERS}")
    prepare_output(output)
    check_model_output(output, overwrite)
    with tempfile.TemporaryDirectory(prefix=".xdg-filter-mapping-", dir=output) as staging:
        result = map_into(
            database,
            images,
            Path(staging),
            mapper=mapper,
            num_threads=num_threads,
            seed=seed,
            min_num_matches=min_num_matches,
            min_model_size=min_model_size,
            verbose=verbose,
            progress=progress,
            images_total=images_total,
        )
        install_models(Path(staging), output, overwrite)
    models = tuple(dataclasses.replace(m, path=output / m.path.name) for m in result.models)
    return MappingResult(mapper, models, images_total, output, result.seconds)


def map_into(
    database: Path,
    images: Path | None,
    output: Path,
    *,
    images_total: int,
    mapper: str,
    num_threads: int,
    seed: int,
    min_num_matches: int,
    min_model_size: int,
    verbose: bool,
    progress: bool,
) -> MappingResult:
    import pycolmap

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
                    min_model_size=min_model_size,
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
        except MemoryError as err:  # std::bad_alloc under a memory limit
            raise MappingError(
                f"the {mapper} mapper ran out of memory on {database} ({err})"
            ) from err
    seconds = time.perf_counter() - start
    summaries = [ModelSummary.of(rec, output / str(k)) for k, rec in sorted(models.items())]
    summaries.sort(key=lambda m: -m.registered)
    return MappingResult(mapper, tuple(summaries), images_total, output, seconds)
