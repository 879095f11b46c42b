"""Build the demo doppelganger scene into a folder and show that plain COLMAP mapping folds it.

    python examples/make_demo_scene.py /tmp/demo            # build, list what was made
    python examples/make_demo_scene.py /tmp/demo --map      # ... and map it with and without
                                                            #     the doppelganger pairs

The folder gets ``images/`` (24 rendered PNGs), ``database.db`` (SIFT features, exhaustive
matches and two-view geometries, as ``colmap exhaustive_matcher`` leaves them) and
``known_scores.tsv`` (the ground-truth answer a doppelganger filter should give).
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

from xdg_filter.demo.build import (
    build_demo,
    folder_problem,
    neutralise_pairs,
    run_mapping,
    write_known_scores,
)
from xdg_filter.demo.fold import fold_report
from xdg_filter.demo.scene import SceneOptions


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "folder", type=Path, help="where to build the scene (a new or empty folder)"
    )
    parser.add_argument("--seed", type=int, default=0, help="texture and camera-jitter seed")
    parser.add_argument("--map", action="store_true", help="also run incremental mapping twice")
    args = parser.parse_args()

    problem = folder_problem(args.folder)
    if problem:
        parser.error(problem)
    demo = build_demo(args.folder, SceneOptions(seed=args.seed))
    write_known_scores(demo, args.folder / "known_scores.tsv")
    copies = [image.copy or "-" for image in demo.images.values()]
    print(
        f"images:    {demo.image_path} ({len(demo.images)} images: {copies.count('A')} of copy A,"
    )
    print(f"           {copies.count('B')} of copy B, {copies.count('-')} of neither)")
    print(f"database:  {demo.database_path}")
    print(
        f"verified pairs: {len(demo.pairs)}, of which doppelganger pairs: "
        f"{len(demo.doppelganger_pairs)} (p_match 0.0 in known_scores.tsv)"
    )
    for pair in demo.doppelganger_pairs[:5]:
        print(
            f"  {pair.name1} <-> {pair.name2}: {pair.num_inliers} inliers, "
            f"{pair.true_inlier_ratio:.0%} of them true"
        )
    print("timings:   " + ", ".join(f"{k} {v:.1f} s" for k, v in demo.timings.items()))
    if not args.map:
        return

    for label, neutralised in (
        ("plain", []),
        ("doppelgangers neutralised", demo.doppelganger_pair_ids),
    ):
        folder = args.folder / label.split()[0]
        folder.mkdir(exist_ok=True)
        database_path = folder / "database.db"
        shutil.copy(demo.database_path, database_path)
        neutralise_pairs(database_path, neutralised)
        start = time.perf_counter()
        reconstructions = run_mapping(database_path, demo.image_path, folder / "sparse")
        print(f"\nmapping, {label} ({time.perf_counter() - start:.1f} s):")
        print(fold_report(reconstructions, demo).summary())


if __name__ == "__main__":
    main()
