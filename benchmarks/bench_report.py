"""Benchmark of the HTML report: writing the report of a 10,000-pair run.

    python benchmarks/bench_report.py                          # 1,000 images, 10,000 pairs
    python benchmarks/bench_report.py --images 200 --pairs 2000   # quick

A synthetic database (the walk of ``bench_geometric.build``, plus 8,000 keypoints per image)
and one synthetic 1024 x 768 JPEG per image; a file of scores removes about a tenth of the
pairs, past the report's cap of 500 drawn pairs. The filter run (file scorer: list, score,
edit with its undo log) is the baseline in the same run; then ``write_report`` runs twice into
one folder: cold (every thumbnail made) and warm (thumbnails reused from their content hash).
Target (issue 15): the report of a 10,000-pair run in under a minute on a 2-core machine.
"""

from __future__ import annotations

import argparse
import sqlite3
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from bench_geometric import KEYPOINTS, build  # noqa: E402

TARGET_SECONDS = 60.0


def add_keypoints_and_images(database: Path, images: Path, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    conn = sqlite3.connect(database)
    names = dict(conn.execute("SELECT image_id, name FROM images"))
    rows = []
    for image_id, name in names.items():
        xy = rng.uniform([0, 0], [1024, 768], (KEYPOINTS, 2)).astype(np.float32)
        rows.append((image_id, KEYPOINTS, 2, xy.tobytes()))
        noise = rng.integers(0, 255, (48, 64, 3), np.uint8)
        path = images / name
        path.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(path), cv2.resize(noise, (1024, 768), interpolation=cv2.INTER_CUBIC))
    conn.executemany("INSERT INTO keypoints VALUES (?, ?, ?, ?)", rows)
    conn.commit()
    conn.close()


def write_scores(database: Path, path: Path, removed_share: float, seed: int = 0) -> int:
    rng = np.random.default_rng(seed)
    conn = sqlite3.connect(database)
    names = dict(conn.execute("SELECT image_id, name FROM images"))
    lines, removed = ["image1\timage2\tp_match"], 0
    for (pair_id,) in conn.execute("SELECT pair_id FROM two_view_geometries"):
        a, b = divmod(pair_id, 2147483647)
        low = rng.random() < removed_share
        p = rng.uniform(0.0, 0.8) if low else rng.uniform(0.8, 1.0)
        removed += low
        lines.append(f"{names[a]}\t{names[b]}\t{p:.6f}")
    conn.close()
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return removed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=1000)
    parser.add_argument("--pairs", type=int, default=10000)
    parser.add_argument("--inliers", type=int, default=200)
    parser.add_argument("--removed-share", type=float, default=0.1)
    args = parser.parse_args()

    from xdg_filter.html_report import write_report
    from xdg_filter.pipeline import FilterOptions, run
    from xdg_filter.scorers import ScorerOptions, make_scorer

    with tempfile.TemporaryDirectory(prefix="bench-report-") as scratch:
        folder = Path(scratch)
        database, images = folder / "database.db", folder / "images"
        clock = time.perf_counter()
        build(database, args.images, args.pairs, args.inliers)
        add_keypoints_and_images(database, images)
        expected = write_scores(database, folder / "scores.tsv", args.removed_share)
        setup = time.perf_counter() - clock
        print(
            f"setup: {args.images} images (1024 x 768 JPEG), {args.pairs} pairs x "
            f"{args.inliers} inliers, ~{expected} to remove; built in {setup:.1f} s"
        )

        clock = time.perf_counter()
        scorer = make_scorer("file", ScorerOptions(scores=(folder / "scores.tsv",)))
        report = run(FilterOptions(database=database, images=images, progress=False), scorer)
        baseline = time.perf_counter() - clock

        rows = [("filter run (file scorer, edit + undo log)", baseline, None)]
        for label in ("report, cold (thumbnails made)", "report, warm (thumbnails reused)"):
            clock = time.perf_counter()
            written = write_report(report, images, folder / "report")
            rows.append((label, time.perf_counter() - clock, written))

    print(f"\n{'step':<44} {'seconds':>8} {'x run':>6} {'drawn':>6} {'thumbs':>7}  phases (s)")
    for label, seconds, written in rows:
        if written is None:
            print(f"{label:<44} {seconds:>8.2f} {1:>6.2f} {'-':>6} {'-':>7}")
            continue
        phases = ", ".join(f"{k} {v:.1f}" for k, v in written.seconds.items())
        print(
            f"{label:<44} {seconds:>8.2f} {seconds / baseline:>6.2f} {written.pictured:>6} "
            f"{written.thumbnails_made:>7}  {phases}"
        )
    worst = max(seconds for _, seconds, w in rows if w is not None)
    print(
        f"\n{len(report.removed)} removed of {len(report.listing.candidates)} pairs; slowest "
        f"report {worst:.1f} s, target < {TARGET_SECONDS:.0f} s: "
        + ("met" if worst < TARGET_SECONDS else "MISSED")
    )


if __name__ == "__main__":
    main()
