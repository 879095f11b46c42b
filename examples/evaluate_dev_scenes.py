"""The weight-free scorers on the rendered development scenes: is the fold repaired?

    python examples/evaluate_dev_scenes.py                        # every kind, seeds 0-2
    python examples/evaluate_dev_scenes.py --scene turntable --seed 0 --seed 1
    python examples/evaluate_dev_scenes.py --sensitivity          # the conflict scorer's table
    python examples/evaluate_dev_scenes.py --scene duplicates --leave-out duplicates_18.png ...
    python examples/evaluate_dev_scenes.py --scene duplicates --conflict-setting break_inliers=None
    python examples/evaluate_dev_scenes.py --scene duplicates --seed 12 --sensitivity --vary cell

Each scene (``xdg_filter.demo``: the street and the tabletop kinds) is rendered, matched and
labelled once and cached under ``--cache`` (default ``~/.cache/xdg-filter/dev-scenes``). Then
per scene: the unfiltered mapping, and per scorer the mapping after removing the pairs it
scores below tau = 0.8, each judged against the renderer's truth (``xdg_filter.demo.fold``:
*correct*: one model, every camera where it was rendered; *split*: every camera right, but
in several models, which is not a repair). Printed: pairs
removed, doppelganger pairs kept, true pairs removed (half their inliers true or more) and,
of those, the ones with four fifths or more true (not mixed), the verdict and the model sizes,
and for the conflict scorer the breaks its last model leaves (step 9: the pairs its warning
names, where the model may still be folded).

``--views N``, ``--image-scale F``, ``--context-contrast C`` and ``--patches P`` render a
variant of each kind (N views instead of its default; the image size and focal length times F;
the table's or the street ground's texture contrast C, 1 by default, 0 for the symmetric kind;
P unique patches on the near-symmetric box instead of 1; ``--conflict-only`` leaves the geometric
scorer out): scenes the settings were never chosen on,
e.g. a 64-view turntable like a real all-round capture. ``--fine-detail K`` (the tabletop kinds)
adds K finer octaves to every texture and lets SIFT keep 8192 features (COLMAP's default): with
``--image-scale 3`` its pairs have as many inliers as photos at 1600 px give (measured: the
strongest tenth 3,500 or more, against 270-420 in the default scenes; the real fountain's
5,600), the cameras and the coarser texture as at the seed without it. Each is cached under
its own name.

``--leave-out NAME`` (repeatable) drops those images from a copy of each scene's database (as
if never photographed; the cache is untouched): what a scene is without its hardest views.

``--shuffle-names SEED`` gives each image another image's name (a random permutation drawn
from SEED) in a copy of each scene's database, with its truth and a folder of links named so
(ids, pairs and the cache untouched): photos named in no order of capture, as a collection
named by hashes or download ids is.

``--sensitivity`` maps the conflict scorer's first reconstruction once per scene and then
scores it with every setting at its default and at -50 % / +50 % (one setting changed at a
time; ``keep_across``, a rule, off; ``max_view_angle``, a rule off by default, on at 40
degrees; ``break_inliers`` 50 / 150 and off), printing the verdict of each cell;
``--conflict-setting NAME=VALUE`` changes the base of every cell, ``--vary NAME`` measures only
that setting's cells besides the default.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import fcntl
import inspect
import os
import pickle
import random
import shutil
import sqlite3
import sys
import tempfile
from pathlib import Path

import pycolmap

from xdg_filter.colmap.database import MAX_IMAGE_ID, ColmapDatabase
from xdg_filter.demo.build import DemoScene, build_demo, neutralise_pairs, run_mapping
from xdg_filter.demo.fold import fold_report
from xdg_filter.demo.objects import OBJECT_KINDS, ObjectSceneOptions
from xdg_filter.demo.scene import SceneOptions
from xdg_filter.scorers.base import ScoringInputs
from xdg_filter.scorers.conflict import ConflictScorer, first_reconstruction
from xdg_filter.scorers.geometric import GeometricScorer

DEFAULT_CACHE = Path.home() / ".cache" / "xdg-filter" / "dev-scenes"
KINDS = ("street", *OBJECT_KINDS)
THRESHOLD = 0.8

# Each setting of the conflict scorer at its default, -50 % and +50 % (occlusion_margin is a
# factor: its excess over 1 is what is varied). max_splits (64) is left out: it caps the search
# on large models and tries every cut of these 32-40 image scenes at 32 or 96 alike.
SENSITIVITY = {
    # min_conflict is a share (at most 1): -/+50 % of it; and 0.7, +50 % of its margin below 1.
    "min_conflict": (0.4, 0.2, 0.6, 0.7),
    "level_z": (12.0, 6.0, 18.0),
    "bound_z": (2.0, 1.0, 3.0),
    "cell": (0.05, 0.025, 0.075),
    "min_projected": (20, 10, 30),
    "occlusion_margin": (1.1, 1.05, 1.15),
    "pair_cuts": (8, 4, 12),
    "sequence_breaks": (8, 4, 12),
    "max_depth": (4, 2, 6),
    "conflict_window": (0.06, 0.03, 0.09),
    "max_rounds": (6, 3, 9),
    "max_retries": (8, 4, 12),
    # A ratio above 1: -/+50 % of its margin above 1.
    "relocalise_ratio": (1.5, 1.25, 1.75),
    "transfer_error": (4.0, 2.0, 6.0),
    "contradicted_share": (0.5, 0.25, 0.75),
    # Rules, not numbers: on and off (rejoin: steps 5 and 8 cut no group of images off;
    # max_view_angle: off by default, on at 40 degrees; verify_splits: the whole models'
    # splits by default, every split, or none).
    "keep_across": (True, False),
    "rejoin": (True, False),
    "max_view_angle": (None, 40.0),
    "verify_splits": ("top", "all", None),
    # Step 4's stretch between two capture breaks (session 23, on since session 24): its two
    # settings at -/+50 %, and the rule off.
    "break_inliers": (100, 50, 150, None),
    "break_share": (0.3, 0.15, 0.45),
    # Step 10 (session 25, on since session 26): the rule off, and its seam's share at -50 %
    # and at +50 % of its margin below 1.
    "repair_breaks": (True, False),
    "seam_share": (0.7, 0.35, 0.85),
}


@dataclasses.dataclass(frozen=True)
class Variant:
    """How a rendered scene departs from its kind's defaults (None / 1.0: the default)."""

    views: int | None = None  # num_images
    image_scale: float = 1.0  # width, height and focal length times this
    context_contrast: float | None = None  # the table's (objects) or ground's (street)
    unique_patches: int = 1  # the symmetric kind's
    fine_detail: int = 0  # the tabletop kinds': finer texture octaves, SIFT's 8192 features

    def name(self, kind: str, seed: int) -> str:
        """The cache folder: ``kind_seed`` for the defaults, with the variant after."""
        name = f"{kind}_{seed}"
        if self.views is not None:
            name += f"_views{self.views}"
        if self.image_scale != 1.0:
            name += f"_scale{self.image_scale:g}"
        if self.context_contrast is not None:
            name += f"_contrast{self.context_contrast:g}"
        if self.unique_patches != 1 and kind == "symmetric":
            name += f"_patches{self.unique_patches}"
        if self.fine_detail and kind != "street":
            name += f"_fine{self.fine_detail}"
        return name

    def options(self, kind: str, seed: int):
        base = SceneOptions(seed=seed) if kind == "street" else ObjectSceneOptions(kind, seed)
        changes: dict = {}
        if self.views is not None:
            changes["num_images"] = self.views
        if self.image_scale != 1.0:
            changes["width"] = round(base.width * self.image_scale)
            changes["height"] = round(base.height * self.image_scale)
            changes["focal_length"] = base.focal_length * self.image_scale
        if self.context_contrast is not None:
            field = "context_contrast" if kind == "street" else "table_contrast"
            changes[field] = self.context_contrast
        if self.unique_patches != 1 and kind == "symmetric":
            changes["unique_patches"] = self.unique_patches
        if self.fine_detail and kind != "street":
            changes["fine_detail"] = self.fine_detail
            changes["max_features"] = 8192  # COLMAP's own default
        return dataclasses.replace(base, **changes)


def add_conflict_setting(parser: argparse.ArgumentParser, more: str = "") -> None:
    """The ``--conflict-setting NAME=VALUE`` option (read with :func:`conflict_settings`)."""
    parser.add_argument(
        "--conflict-setting",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="a conflict scorer setting other than its default, e.g. break_inliers=None "
        f"(repeatable{more})",
    )


def conflict_settings(parser: argparse.ArgumentParser, texts: list[str]) -> dict:
    """``--conflict-setting NAME=VALUE`` texts as ConflictScorer keywords, checked by building
    one (a parser error, exit 2, names what is wrong)."""
    settings = {}
    for text in texts:
        name, _, value = text.partition("=")
        if name not in inspect.signature(ConflictScorer).parameters or not value:
            parser.error(f"--conflict-setting {text!r}: NAME=VALUE of a ConflictScorer setting")
        try:
            settings[name] = ast.literal_eval(value)  # 100, 0.3, None, True, "all"
        except (ValueError, SyntaxError):
            settings[name] = value
    try:
        ConflictScorer(**settings)
    except (TypeError, ValueError) as err:
        parser.error(f"--conflict-setting: {err}")
    return settings


def cached_scene(cache: Path, kind: str, seed: int, variant: Variant = Variant()) -> DemoScene:
    """The scene from the cache, rendered and matched there first if it is not yet.

    Two evaluations may share the cache (the comparison of cues beside a sensitivity run):
    the build holds a lock on the scene, so the second waits and reads what the first built
    (without it, each removed the other's half-built database and pycolmap aborted).
    """
    name = variant.name(kind, seed)
    folder = cache / name
    record = folder / "demo.pkl"
    cache.mkdir(parents=True, exist_ok=True)
    with open(cache / f"{name}.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        options = variant.options(kind, seed)
        if record.exists():
            demo = pickle.loads(record.read_bytes())
            if demo.options == options:
                # The record holds absolute paths: a cache that was moved or renamed must read
                # its own database, not the one now at the old path.
                scene = folder / "scene"
                return dataclasses.replace(
                    demo, database_path=scene / "database.db", image_path=scene / "images"
                )
            # Rendered by an older renderer (its options differ, e.g. the symmetric kind's
            # table before session 14): rendered again, never judged as what it is not.
            print(f"{name}: the cached scene is out of date; rendering it again", file=sys.stderr)
        if folder.exists():
            shutil.rmtree(folder)
        demo = build_demo(folder / "scene", options)
        partial = folder / "demo.pkl.partial"
        partial.write_bytes(pickle.dumps(demo))
        os.replace(partial, record)
        return demo


def database_copy(demo: DemoScene, workdir: Path) -> tuple[Path, sqlite3.Connection]:
    """A copy of the scene's database (SQLite's backup; the cache is only read) in a new
    folder under ``workdir``, and a connection to the copy."""
    database = Path(tempfile.mkdtemp(dir=workdir)) / "database.db"
    source = sqlite3.connect(f"{demo.database_path.resolve().as_uri()}?mode=ro", uri=True)
    target = sqlite3.connect(database)
    source.backup(target)
    source.close()
    return database, target


def leave_out(demo: DemoScene, names: list[str], workdir: Path) -> DemoScene:
    """The scene without the images ``names``: a copy of its database with their rows (image,
    frame, keypoints, descriptors, matches, two-view geometries) deleted, and its truth without
    them."""
    unknown = sorted(set(names) - set(demo.images))
    if unknown:
        raise SystemExit(f"--leave-out: no image {unknown[0]} in {demo.database_path}")
    database, target = database_copy(demo, workdir)
    marks = ",".join("?" * len(names))
    ids = [
        r[0] for r in target.execute(f"SELECT image_id FROM images WHERE name IN ({marks})", names)
    ]
    with target:
        for image_id in ids:
            frames = [
                r[0]
                for r in target.execute(
                    "SELECT frame_id FROM frame_data WHERE data_id = ? AND sensor_type = 0",
                    (image_id,),
                )
            ]
            for frame_id in frames:
                target.execute("DELETE FROM frame_data WHERE frame_id = ?", (frame_id,))
                target.execute("DELETE FROM frames WHERE frame_id = ?", (frame_id,))
            for table in ("keypoints", "descriptors", "images"):
                target.execute(f"DELETE FROM {table} WHERE image_id = ?", (image_id,))
            for table in ("matches", "two_view_geometries"):
                target.execute(
                    f"DELETE FROM {table} WHERE pair_id / {MAX_IMAGE_ID} = ? "
                    f"OR pair_id % {MAX_IMAGE_ID} = ?",
                    (image_id, image_id),
                )
    target.close()
    return dataclasses.replace(
        demo,
        database_path=database,
        images={n: truth for n, truth in demo.images.items() if n not in names},
        pairs=[p for p in demo.pairs if p.name1 not in names and p.name2 not in names],
    )


def shuffle_names(demo: DemoScene, seed: int, workdir: Path) -> DemoScene:
    """The scene with its image names permuted (drawn from ``seed``): a copy of its database
    whose images are renamed, a folder of links under the new names to the rendered images,
    and its truth under them."""
    names = sorted(demo.images)
    drawn = names[:]
    random.Random(seed).shuffle(drawn)
    new = dict(zip(names, drawn, strict=True))
    database, target = database_copy(demo, workdir)
    rows = target.execute("SELECT image_id, name FROM images").fetchall()
    if unknown := sorted({name for _, name in rows} - set(new)):
        raise SystemExit(f"--shuffle-names: {demo.database_path}: no truth for {unknown[0]}")
    with target:
        # Through names no image holds (the column is UNIQUE), then to the new ones.
        for image_id, name in rows:
            target.execute("UPDATE images SET name = ? WHERE image_id = ?", (f"~{name}", image_id))
        for image_id, name in rows:
            target.execute("UPDATE images SET name = ? WHERE image_id = ?", (new[name], image_id))
    target.close()
    images = database.parent / "images"
    images.mkdir()
    for name, renamed in new.items():
        (images / renamed).symlink_to((demo.image_path / name).resolve())
    return dataclasses.replace(
        demo,
        database_path=database,
        image_path=images,
        images={new[n]: truth for n, truth in demo.images.items()},
        pairs=[dataclasses.replace(p, name1=new[p.name1], name2=new[p.name2]) for p in demo.pairs],
    )


def candidates_of(demo: DemoScene):
    with ColmapDatabase.open(demo.database_path, writable=False) as db:
        candidates = db.list_pairs(15).candidates
        inliers = {
            row.pair_id: row.inlier_matches
            for row in db.iter_two_view_geometries([c.pair_id for c in candidates])
        }
    return candidates, inliers


def judge(demo: DemoScene, removed: list[int], workdir: Path) -> dict:
    """Map a copy of the scene without ``removed`` and compare it with the truth."""
    folder = Path(tempfile.mkdtemp(dir=workdir))
    database = folder / "database.db"
    shutil.copy(demo.database_path, database)
    neutralise_pairs(database, removed)
    report = fold_report(run_mapping(database, demo.image_path, folder / "sparse"), demo)
    doppelgangers = set(demo.doppelganger_pair_ids)
    true_share = {pair.pair_id: pair.true_inlier_ratio for pair in demo.pairs}
    return {
        "removed": len(removed),
        "dg kept": f"{len(doppelgangers - set(removed))}/{len(doppelgangers)}",
        "true removed": len(set(removed) - doppelgangers),
        # of those, the pairs with four fifths of their inliers true or more (not mixed)
        ">= 80 % true removed": sum(true_share.get(pid, 0.0) >= 0.8 for pid in removed),
        "verdict": report.verdict,  # FOLDED / misplaced / split / correct
        "models": " + ".join(str(m.num_reg_images) for m in report.models) or "0",
    }


def repair_round(done: dict) -> str:
    """One round of step 10 in the table: attempts mapped, the pairs cut by the one taken and
    what it carries more than the models before (none taken: the most any attempt does)."""
    taken, attempts = done["taken"], done["attempts"]
    text = f"{len(attempts)} tried, " + (
        "none taken" if taken is None else f"{attempts[taken]['pairs_cut']} cut"
    )
    if attempts:
        shown = attempts[taken] if taken is not None else max(attempts, key=carried)
        gain = shown["carried"] - done["carried_before"]
        text += f", {'' if taken is not None else 'the most '}{gain:+.0f} carried"
    return text


def carried(attempt: dict) -> float:
    """What a step-10 attempt's models carry of the consecutive photos' inliers."""
    return attempt["carried"]


def removed_by(p_match: dict[int, float]) -> list[int]:
    return sorted(pid for pid, p in p_match.items() if p < THRESHOLD)


def scene_rows(demo: DemoScene, workdir: Path, scorers) -> list[dict]:
    candidates, _ = candidates_of(demo)
    rows = [{"run": "unfiltered", **judge(demo, [], workdir)}]
    for scorer in scorers:
        scores = scorer.score(ScoringInputs(candidates, demo.database_path, demo.image_path))
        row = {"run": scorer.name, **judge(demo, removed_by(scores.p_match), workdir)}
        if (order := getattr(scorer, "details", {}).get("capture_order")) is not None:
            # whether the names read as an order of capture (else steps 2, 4, 9, 10 skipped)
            row["order"] = f"{order['held']}/{order['pairs']}" + ("" if order["trusted"] else " no")
        if (left := getattr(scorer, "details", {}).get("breaks_left")) is not None:
            row["breaks left"] = len(left)  # step 9: where its last model may still be folded
        if (repair := getattr(scorer, "details", {}).get("break_repair")) is not None:
            # step 10 (only where step 9 found breaks): each round's attempts and the one taken
            row["step 10"] = " | ".join(repair_round(r) for r in repair["rounds"]) or "0 tried"
            row["step 10"] += f" (margin {repair['margin']:.0f})"
        rows.append(row)
    return rows


def sensitivity_row(demo: DemoScene, workdir: Path, base: dict, vary=None) -> dict:
    """The verdict at ``base`` and with each setting of SENSITIVITY changed (only those named in
    ``vary`` when it is given), one at a time."""
    candidates, inliers = candidates_of(demo)
    pairs = [(c.pair_id, c.image_id1, c.image_id2) for c in candidates]
    first = first_reconstruction(demo.database_path, demo.image_path)  # the same in every cell

    def verdict(settings: dict) -> str:
        scorer = ConflictScorer(**settings)
        p, details = scorer.score_rounds(demo.database_path, demo.image_path, pairs, inliers, first)
        shown = judge(demo, removed_by(p), workdir)["verdict"]
        if any(r["taken"] is not None for r in details.get("break_repair", {}).get("rounds", [])):
            shown += " (step 10)"  # where step 10's mapping decided the cell
        return shown

    row = {"default": verdict(base)}
    for label, settings in sensitivity_cells(base, vary):
        row[label] = verdict(settings)
    return row


def sensitivity_cells(base: dict, vary=None) -> list[tuple[str, dict]]:
    """The grid's cells around ``base``: each setting of SENSITIVITY (only those named in
    ``vary`` when given) at each of its values but the one ``base`` holds, one at a time --
    so a rule switched on in ``base`` (``repair_breaks=True``) gets its "off" cell."""
    cells = []
    for name, values in SENSITIVITY.items():
        if vary and name not in vary:
            continue
        at = base.get(name, values[0])
        for value in (v for v in values if v != at):
            number = isinstance(value, int | float) and not isinstance(value, bool)
            shown = f"{value:g}" if number else str(value)  # True, "all", None as they are
            cells.append((f"{name}={shown}", base | {name: value}))
    return cells


def print_table(rows: list[dict]) -> None:
    keys = list(dict.fromkeys(k for row in rows for k in row))
    widths = {k: max(len(k), *(len(str(row.get(k, ""))) for row in rows)) for k in keys}
    print("| " + " | ".join(k.ljust(widths[k]) for k in keys) + " |")
    print("|" + "|".join("-" * (widths[k] + 2) for k in keys) + "|")
    for row in rows:
        print("| " + " | ".join(str(row.get(k, "")).ljust(widths[k]) for k in keys) + " |")
    sys.stdout.flush()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scene", action="append", choices=KINDS, help="default: all kinds")
    parser.add_argument("--seed", action="append", type=int, help="default: 0, 1, 2")
    parser.add_argument("--cache", type=Path, default=DEFAULT_CACHE)
    parser.add_argument("--sensitivity", action="store_true")
    parser.add_argument(
        "--leave-out", action="append", default=[], metavar="NAME", help="an image to drop"
    )
    parser.add_argument(
        "--shuffle-names",
        type=int,
        metavar="SEED",
        help="give each image another's name (a permutation drawn from SEED), in a copy",
    )
    parser.add_argument("--views", type=int, help="render each kind with this many views")
    parser.add_argument(
        "--image-scale", type=float, default=1.0, help="image size and focal length times this"
    )
    parser.add_argument(
        "--context-contrast", type=float, help="the table's (or street's ground) texture contrast"
    )
    parser.add_argument(
        "--conflict-only", action="store_true", help="leave the geometric scorer out"
    )
    parser.add_argument(
        "--patches", type=int, default=1, help="the symmetric kind's unique patches (1 to 40)"
    )
    parser.add_argument(
        "--fine-detail",
        type=int,
        default=0,
        metavar="K",
        help="the tabletop kinds: K octaves of finer texture (0 to 3) and SIFT's 8192 features, "
        "with --image-scale: as many inliers as photos at 1600 px give",
    )
    add_conflict_setting(parser, "; with --sensitivity, the base of every cell")
    parser.add_argument(
        "--vary",
        action="append",
        choices=list(SENSITIVITY),
        metavar="NAME",
        help="with --sensitivity: only this setting's cells besides the default (repeatable; "
        "default: every setting)",
    )
    args = parser.parse_args(argv)
    if args.vary and not args.sensitivity:
        parser.error("--vary: only with --sensitivity")
    if args.views is not None and not 4 <= args.views <= 400:
        parser.error("--views: from 4 to 400")
    if not 0.25 <= args.image_scale <= 4:
        parser.error("--image-scale: from 0.25 to 4")
    if args.context_contrast is not None and not 0 <= args.context_contrast <= 2:
        parser.error("--context-contrast: from 0 to 2")
    if not 1 <= args.patches <= 40:
        parser.error("--patches: from 1 to 40")
    if args.patches != 1 and "symmetric" not in (args.scene or KINDS):
        parser.error("--patches: only the symmetric kind carries patches (add --scene symmetric)")
    if not 0 <= args.fine_detail <= 3:
        parser.error("--fine-detail: from 0 to 3")
    if args.fine_detail and args.scene and set(args.scene) == {"street"}:
        parser.error("--fine-detail: only the tabletop kinds (turntable, duplicates, symmetric)")
    settings = conflict_settings(parser, args.conflict_setting)
    variant = Variant(
        args.views, args.image_scale, args.context_contrast, args.patches, args.fine_detail
    )
    pycolmap.logging.minloglevel = 2
    rows = []
    with tempfile.TemporaryDirectory(prefix="xdg-dev-scenes-") as scratch:
        for kind in args.scene or KINDS:
            for seed in args.seed or (0, 1, 2):
                demo = cached_scene(args.cache, kind, seed, variant)
                label = {"scene": variant.name(kind, seed)}
                if args.leave_out:
                    demo = leave_out(demo, args.leave_out, Path(scratch))
                    label["scene"] += f" without {len(args.leave_out)} image(s)"
                if args.shuffle_names is not None:
                    demo = shuffle_names(demo, args.shuffle_names, Path(scratch))
                    label["scene"] += f" names shuffled ({args.shuffle_names})"
                if args.sensitivity:
                    rows.append(
                        {**label, **sensitivity_row(demo, Path(scratch), settings, args.vary)}
                    )
                else:
                    conflict = ConflictScorer(**settings)
                    scorers = (conflict,) if args.conflict_only else (GeometricScorer(), conflict)
                    rows += [{**label, **row} for row in scene_rows(demo, Path(scratch), scorers)]
                print(f"{kind} {seed}: {rows[-1]}", file=sys.stderr, flush=True)
    print_table(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
