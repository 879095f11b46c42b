"""Evaluate the weight-free scorers on folders of real photos: unfiltered vs. filtered mapping.

    python examples/evaluate_real_scenes.py ../shared/data/street ../shared/data/fountain_p11
    python examples/evaluate_real_scenes.py SCENE --extract-only     # only fill the cache

For each scene folder (``SCENE/images/`` holds the photos; ``SCENE/gt_colmap_text/``, if any, a
ground-truth COLMAP model): SIFT extraction and exhaustive matching with pycolmap on the CPU,
cached under ``--cache`` (default ``~/.cache/xdg-filter/eval/<scene>/database.db``; the key is
the scene name and the extraction settings). Then, on copies of the cached database, the
incremental mapper runs without filtering and after ``xdg_filter.pipeline.run`` with each
weight-free scorer (``--scorer``, default geometric and conflict). Printed per scene and run:
registered images, models, removed pairs and — with ground truth — pose AUC at 3/5/10/30
degrees (``xdg_filter.evaluate.poses``). Without ground truth it prints the "misplaced" check
for photos taken in sequence (file name order): photos whose nearest camera centre is more than
two places away in that order, which is what a folded street looks like (its far half lies on
top of its near half).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pycolmap
from evaluate_dev_scenes import add_conflict_setting, conflict_settings  # this folder's

from xdg_filter.colmap.mapping import copy_database, run_mapping
from xdg_filter.evaluate.poses import evaluate_reconstructions, read_models
from xdg_filter.pipeline import FilterOptions, run

DEFAULT_CACHE = Path.home() / ".cache" / "xdg-filter" / "eval"


def cached_database(scene: Path, cache: Path, max_image_size: int, max_features: int) -> Path:
    """SIFT + exhaustive matching of ``scene/images`` once; later calls reuse the file."""
    folder = cache / f"{scene.name}-s{max_image_size}-f{max_features}"
    database = folder / "database.db"
    if database.exists():
        return database
    folder.mkdir(parents=True, exist_ok=True)
    partial = folder / "partial.db"
    partial.unlink(missing_ok=True)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = 2
    extraction.max_image_size = max_image_size
    extraction.sift.max_num_features = max_features
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = 0  # -1 (the default) seeds from the clock
    pycolmap.set_random_seed(0)
    start = time.perf_counter()
    pycolmap.extract_features(
        partial,
        scene / "images",
        camera_mode=pycolmap.CameraMode.AUTO,
        reader_options=pycolmap.ImageReaderOptions(camera_model="SIMPLE_RADIAL"),
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )
    extracted = time.perf_counter()
    pycolmap.match_exhaustive(
        partial,
        matching_options=pycolmap.FeatureMatchingOptions(num_threads=2),
        pairing_options=pycolmap.ExhaustivePairingOptions(),
        verification_options=verification,
        device=pycolmap.Device.cpu,
    )
    print(
        f"  [{scene.name}] extracted in {extracted - start:.0f} s, matched in "
        f"{time.perf_counter() - extracted:.0f} s",
        flush=True,
    )
    partial.rename(database)  # only a finished database enters the cache
    return database


def misplaced_photos(models: list[pycolmap.Reconstruction]) -> tuple[int, int]:
    """(photos whose nearest camera is more than 2 places away in file order, photos).

    For photos taken walking along (file name order), a fold lays a far photo on top of a
    near one: its nearest camera centre is then a photo from the other half of the walk.
    Photos in other models than the largest are counted as misplaced.
    """
    if not models:
        return 0, 0
    largest = max(models, key=lambda rec: rec.num_reg_images())
    centres = {
        image.name: np.asarray(image.projection_center())
        for image in largest.images.values()
        if image.has_pose
    }
    registered = {image.name for rec in models for image in rec.images.values() if image.has_pose}
    order = {name: k for k, name in enumerate(sorted(registered))}
    names = sorted(centres)
    misplaced = len(registered) - len(names)
    if len(names) > 1:
        xyz = np.stack([centres[name] for name in names])
        distance = np.linalg.norm(xyz[:, None] - xyz[None], axis=2)
        np.fill_diagonal(distance, np.inf)
        nearest = distance.argmin(axis=1)
        misplaced += sum(
            abs(order[names[k]] - order[names[nearest[k]]]) > 2 for k in range(len(names))
        )
    return misplaced, len(registered)


def summarise(label: str, output: Path, scene: Path, removed: int | None) -> dict:
    models = [rec for _, rec in read_models(output)] if any(output.iterdir()) else []
    models.sort(key=lambda rec: -rec.num_reg_images())
    row = {
        "run": label,
        "registered": " + ".join(str(rec.num_reg_images()) for rec in models) or "0",
        "removed": "-" if removed is None else str(removed),
    }
    gt = scene / "gt_colmap_text"
    if gt.is_dir():
        evaluation = evaluate_reconstructions(
            read_models(gt)[0][1], [(str(i), rec) for i, rec in enumerate(models)]
        )
        row.update({f"AUC@{t:g}": f"{v:.1f}" for t, v in evaluation.auc.items()})
    else:
        misplaced, photos = misplaced_photos(models)
        row["misplaced"] = f"{misplaced}/{photos}"
    return row


def evaluate_scene(
    scene: Path,
    database: Path,
    workdir: Path,
    threshold: float | None,
    scorers: tuple[str, ...] = ("geometric",),
    conflict: dict | None = None,
) -> list:
    """``conflict``: the conflict scorer's settings other than its defaults."""
    from xdg_filter.scorers import ScorerOptions, make_scorer

    rows = []
    unfiltered_db = workdir / "unfiltered.db"
    copy_database(database, unfiltered_db)
    total = len(list((scene / "images").iterdir()))
    out = workdir / "sparse-unfiltered"
    # One mapping thread, as for the scorers: the same models, so the same table, on every run.
    run_mapping(unfiltered_db, None, out, images_total=total, num_threads=1, seed=0)
    rows.append(summarise("unfiltered", out, scene, None))

    for name in scorers:
        filtered_db = workdir / f"filtered-{name}.db"
        copy_database(database, filtered_db)
        options = FilterOptions(
            database=filtered_db,
            dry_run=False,
            then_map=True,
            output=workdir / f"sparse-{name}",
            num_threads=1,
            seed=0,
            **({} if threshold is None else {"threshold": threshold}),
        )
        if name == "conflict" and conflict:
            from xdg_filter.scorers.conflict import ConflictScorer

            scorer = ConflictScorer(num_threads=1, **conflict)
        else:
            scorer = make_scorer(name, ScorerOptions())
        report = run(options, scorer)
        rows.append(summarise(name, options.map_output, scene, len(report.removed)))
    return rows


def print_table(scene: str, rows: list[dict]) -> None:
    keys = list(dict.fromkeys(k for row in rows for k in row))
    widths = {k: max(len(k), *(len(str(row.get(k, ""))) for row in rows)) for k in keys}
    print(f"\n{scene}")
    print("  " + "  ".join(k.ljust(widths[k]) for k in keys))
    for row in rows:
        print("  " + "  ".join(str(row.get(k, "")).ljust(widths[k]) for k in keys))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("scenes", nargs="+", type=Path, help="scene folders holding images/")
    parser.add_argument("--cache", type=Path, default=DEFAULT_CACHE)
    parser.add_argument("--max-image-size", type=int, default=1600)
    parser.add_argument("--max-features", type=int, default=8192)
    parser.add_argument("--threshold", type=float, default=None, help="default: the pipeline's")
    parser.add_argument("--extract-only", action="store_true")
    parser.add_argument(
        "--scorer",
        action="append",
        dest="scorers",
        help="scorer to compare (repeatable; default: geometric and conflict)",
    )
    add_conflict_setting(parser)
    args = parser.parse_args(argv)
    conflict = conflict_settings(parser, args.conflict_setting)
    pycolmap.logging.minloglevel = 2
    for scene in args.scenes:
        if not (scene / "images").is_dir():
            print(f"{scene}: no images/ folder", file=sys.stderr)
            return 2
        database = cached_database(scene, args.cache, args.max_image_size, args.max_features)
        if args.extract_only:
            print(f"{scene.name}: {database}")
            continue
        workdir = Path(tempfile.mkdtemp(prefix=f"xdg-eval-{scene.name}-"))
        try:
            rows = evaluate_scene(
                scene,
                database,
                workdir,
                args.threshold,
                tuple(args.scorers or ("geometric", "conflict")),
                conflict,
            )
            print_table(scene.name, rows)
        finally:
            shutil.rmtree(workdir, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
