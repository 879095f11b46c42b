"""Scale benchmark of the geometric scorer: time and peak memory against the number of matches.

    python benchmarks/bench_geometric.py                        # 1,000 images, 100,000 pairs, 50 M
    python benchmarks/bench_geometric.py --images 200 --pairs 10000 --inliers 500   # quick

A synthetic COLMAP database (schema created by pycolmap, rows bulk-inserted with sqlite3) is
built once: images along a walk, each pair with ``--inliers`` verified inliers drawn from the
keypoints of a shared set of 3D points, so that tracks form as in a real capture. Each step runs
in a fresh process, so that its peak memory (ru_maxrss) is its own. Target (issue 4): scoring
<= 120 s and <= 8 GiB peak on a 2-core machine. The baseline in the same run is reading the
inliers alone (``iter_two_view_geometries``), the floor any scorer of the verified inliers pays;
a tenth-size run shows the growth is linear.
"""

from __future__ import annotations

import argparse
import json
import resource
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

MAX_IMAGE_ID = 2147483647
TARGET_SECONDS, TARGET_GIB = 120.0, 8.0
KEYPOINTS = 8000  # per image


def build(path: Path, num_images: int, num_pairs: int, inliers: int, seed: int = 0) -> int:
    """The database; returns the number of inlier matches written."""
    import pycolmap

    with pycolmap.Database.open(str(path)):
        pass  # the real COLMAP schema
    rng = np.random.default_rng(seed)
    conn = sqlite3.connect(path)
    conn.execute("PRAGMA synchronous=OFF")
    conn.execute("PRAGMA journal_mode=OFF")
    conn.execute("INSERT INTO cameras VALUES (1, 2, 1024, 768, ?, 0)", (np.zeros(4).tobytes(),))
    conn.executemany(
        "INSERT INTO images (image_id, name, camera_id) VALUES (?, ?, 1)",
        ((i, f"seq/{i:06d}.jpg") for i in range(1, num_images + 1)),
    )
    # Pairs along a walk: every image with its next ``window`` images.
    window = int(np.ceil(num_pairs / num_images))
    while np.minimum(window, num_images - np.arange(1, num_images + 1)).sum() < num_pairs:
        window += 1  # the last images have fewer successors than ``window``
    a = np.repeat(np.arange(1, num_images + 1), window)
    b = a + np.tile(np.arange(1, window + 1), num_images)
    keep = b <= num_images
    pairs = np.stack([a[keep], b[keep]], axis=1)[:num_pairs]
    # Keypoint k of image i and keypoint k - shift of image j see one point (the shift grows
    # with j - i, as features slide across a walking camera's view): tracks span images.
    f_blob = rng.standard_normal(9).tobytes()
    written = 0
    batch = 2000
    for start in range(0, len(pairs), batch):
        rows = []
        for i, j in pairs[start : start + batch].tolist():
            shift = (j - i) * (KEYPOINTS // (2 * window + 2))
            first = shift + int(rng.integers(0, KEYPOINTS - shift - inliers + 1))
            kp1 = np.arange(first, first + inliers, dtype=np.uint32)
            data = np.stack([kp1, kp1 - shift], axis=1).astype(np.uint32).tobytes()
            rows.append((MAX_IMAGE_ID * i + j, inliers, 2, data, 3, f_blob, f_blob, None))
            written += inliers
        conn.executemany(
            "INSERT INTO two_view_geometries (pair_id, rows, cols, data, config, F, E, H) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
            rows,
        )
        conn.executemany(
            "INSERT INTO matches VALUES (?, ?, ?, ?)", ((r[0], r[1], r[2], r[3]) for r in rows)
        )
    conn.commit()
    conn.close()
    return written


def step(name: str, database: Path) -> dict:
    """One measured step, in this (child) process."""
    from xdg_filter.colmap.database import ColmapDatabase
    from xdg_filter.scorers.base import ScoringInputs
    from xdg_filter.scorers.geometric import GeometricScorer

    with ColmapDatabase.open(database, writable=False) as db:
        candidates = db.list_pairs(15).candidates
        names = db.image_names()
    clock = time.perf_counter()
    result: dict = {"pairs": len(candidates)}
    if name == "read inliers (floor)":
        with ColmapDatabase.open(database, writable=False) as db:
            result["matches"] = sum(
                len(row.inlier_matches) for row in db.iter_two_view_geometries()
            )
    else:
        scorer = GeometricScorer(use_unique_tracks=name.endswith("+ unique tracks"))
        scores = scorer.score(ScoringInputs(candidates, database, None, names)).p_match
        result["removed"] = sum(p < 0.8 for p in scores.values())
    result["seconds"] = time.perf_counter() - clock
    result["peak_gib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    return result


STEPS = ("read inliers (floor)", "geometric (default)", "geometric + unique tracks")


def run_steps(database: Path) -> list[tuple[str, dict]]:
    results = []
    for name in STEPS:
        output = subprocess.run(
            [sys.executable, __file__, "--step", name, "--database", str(database)],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        results.append((name, json.loads(output.strip().splitlines()[-1])))
    return results


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--images", type=int, default=1000)
    parser.add_argument("--pairs", type=int, default=100_000)
    parser.add_argument("--inliers", type=int, default=500, help="per pair")
    parser.add_argument("--no-small", action="store_true", help="skip the tenth-size run")
    parser.add_argument("--step")
    parser.add_argument("--database", type=Path)
    args = parser.parse_args()
    if args.step:
        print(json.dumps(step(args.step, args.database)))
        return 0

    sizes = [(args.images, args.pairs)]
    if not args.no_small:
        sizes.insert(0, (args.images, args.pairs // 10))
    print(f"{'step':28s} {'images':>6s} {'pairs':>8s} {'matches':>11s} {'s':>7s} {'GiB':>6s}")
    ok = True
    with tempfile.TemporaryDirectory(prefix="bench-geometric-") as tmp:
        for num_images, num_pairs in sizes:
            database = Path(tmp) / f"db_{num_pairs}.db"
            clock = time.perf_counter()
            matches = build(database, num_images, num_pairs, args.inliers)
            print(f"(built {matches:,} inlier matches in {time.perf_counter() - clock:.0f} s)")
            for name, r in run_steps(database):
                print(
                    f"{name:28s} {num_images:6d} {r['pairs']:8d} {matches:11,d} "
                    f"{r['seconds']:7.1f} {r['peak_gib']:6.2f}"
                )
                if name == "geometric (default)" and num_pairs == args.pairs:
                    ok = r["seconds"] <= TARGET_SECONDS and r["peak_gib"] <= TARGET_GIB
            database.unlink()
    print(
        f"target: default scorer <= {TARGET_SECONDS:.0f} s and <= {TARGET_GIB:.0f} GiB: "
        f"{'met' if ok else 'MISSED'}"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
