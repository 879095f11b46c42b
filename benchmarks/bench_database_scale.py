"""Scale benchmark of the database layer: list candidates, undo log, edit, undo.

    python benchmarks/bench_database_scale.py                  # 10,000 images, 1,000,000 pairs
    python benchmarks/bench_database_scale.py --images 1000 --pairs 100000   # a quick run

A synthetic COLMAP database (schema created by pycolmap, rows bulk-inserted: 40-80 inliers a
pair, F and E blobs) is built once in a temporary folder. Each step then runs in a fresh
process, so that its peak memory (ru_maxrss) is its own. Targets: each step <= 60 s and
<= 4 GiB peak on a 2-core machine. The baseline in the same run is the Doppelgangers tools'
way of editing (copy the file, then one DELETE per pair per table; no undo log) and pycolmap's
own listing calls.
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
TARGET_SECONDS, TARGET_GIB = 60.0, 4.0


def build(path: Path, num_images: int, num_pairs: int, seed: int = 0) -> None:
    import pycolmap

    with pycolmap.Database.open(str(path)):
        pass  # the real COLMAP schema
    rng = np.random.default_rng(seed)
    conn = sqlite3.connect(path)
    conn.execute("PRAGMA synchronous=OFF")
    conn.execute("INSERT INTO cameras VALUES (1, 2, 1024, 768, ?, 0)", (np.zeros(4).tobytes(),))
    conn.executemany(
        "INSERT INTO images (image_id, name, camera_id) VALUES (?, ?, 1)",
        ((i, f"seq/{i:06d}.jpg") for i in range(1, num_images + 1)),
    )
    # Pairs along a walk (each image with its next neighbours), as a city-block capture gives.
    per_image = max(1, num_pairs // num_images)
    pair_ids = set()
    for offset in range(1, per_image + 2):
        a = np.arange(1, num_images + 1 - offset, dtype=np.int64)
        pair_ids.update((MAX_IMAGE_ID * a + a + offset).tolist())
        if len(pair_ids) >= num_pairs:
            break
    pair_ids = sorted(pair_ids)[:num_pairs]
    f_blob = rng.standard_normal(9).tobytes()
    batch = 20000
    for start in range(0, len(pair_ids), batch):
        chunk = pair_ids[start : start + batch]
        counts = rng.integers(10, 80, len(chunk))
        match_rows, tvg_rows = [], []
        for pair_id, n in zip(chunk, counts.tolist(), strict=True):
            data = rng.integers(0, 8000, (n, 2), dtype=np.uint32).tobytes()
            match_rows.append((pair_id, n, 2, data))
            tvg_rows.append((pair_id, n, 2, data, 3, f_blob, f_blob, None))
        conn.executemany("INSERT INTO matches VALUES (?, ?, ?, ?)", match_rows)
        conn.executemany(
            "INSERT INTO two_view_geometries (pair_id, rows, cols, data, config, F, E, H) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
            tvg_rows,
        )
    conn.commit()
    conn.close()


def step(name: str, database: Path, fraction: float) -> dict:
    """One measured step, in this (child) process."""
    from xdg_filter.colmap.database import ColmapDatabase
    from xdg_filter.colmap.edit import apply_edit, undo_latest

    clock = time.perf_counter()
    result: dict = {}
    if name == "list":
        with ColmapDatabase.open(database, writable=False) as db:
            listing = db.list_pairs(15)
        result["pairs"] = len(listing.candidates)
    elif name == "list (pycolmap calls)":
        import pycolmap

        with pycolmap.Database.open(str(database)) as db:
            pairs, inliers = db.read_two_view_geometry_num_inliers()
            db.read_num_matches()
            names = {im.image_id: im.name for im in db.read_all_images()}
        result["pairs"] = sum(1 for n in inliers if n >= 15)
        del names
    elif name == "undo log + edit":
        with ColmapDatabase.open(database, writable=True) as db:
            candidates = db.list_pairs(15).candidates
            removed = candidates[: int(len(candidates) * fraction)]
            clock = time.perf_counter()
            # Every candidate scored, as in a filter run: the kept pairs' p is logged too.
            scores = {p.pair_id: 0.9 for p in candidates} | {p.pair_id: 0.1 for p in removed}
            edit = apply_edit(db, removed, scores)
        result.update(
            pairs=edit.pairs,
            kept=len(candidates) - len(removed),
            undo_log_s=edit.seconds_undo_log,
            edit_s=edit.seconds_edit,
        )
    elif name == "undo":
        with ColmapDatabase.open(database, writable=True) as db:
            result["pairs"] = undo_latest(db).pairs
    elif name == "edit (Doppelgangers style)":
        import shutil

        conn = sqlite3.connect(database)
        pair_ids = [
            r[0] for r in conn.execute("SELECT pair_id FROM two_view_geometries WHERE rows >= 15")
        ]
        conn.close()
        pair_ids = pair_ids[: int(len(pair_ids) * fraction)]
        copy = database.with_name("copy.db")
        clock = time.perf_counter()
        shutil.copyfile(database, copy)
        conn = sqlite3.connect(copy)
        for table in ("matches", "two_view_geometries"):
            conn.executemany(f"DELETE FROM {table} WHERE pair_id=?", ((p,) for p in pair_ids))
        conn.commit()
        conn.close()
        copy.unlink()
        result["pairs"] = len(pair_ids)
    result["seconds"] = time.perf_counter() - clock
    result["peak_gib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    return result


def run_step(name: str, database: Path, fraction: float) -> dict:
    out = subprocess.run(
        [
            sys.executable,
            __file__,
            "--step",
            name,
            "--database",
            str(database),
            "--fraction",
            str(fraction),
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--images", type=int, default=10_000)
    parser.add_argument("--pairs", type=int, default=1_000_000)
    parser.add_argument("--fraction", type=float, default=1.0, help="share of candidates removed")
    parser.add_argument("--step", help=argparse.SUPPRESS)
    parser.add_argument("--database", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.step:
        print(json.dumps(step(args.step, args.database, args.fraction)))
        return

    with tempfile.TemporaryDirectory(prefix="xdg-bench-") as folder:
        database = Path(folder) / "database.db"
        clock = time.perf_counter()
        build(database, args.images, args.pairs)
        size = database.stat().st_size / 2**20
        print(
            f"built {args.images} images, {args.pairs} pairs ({size:.0f} MiB) in "
            f"{time.perf_counter() - clock:.1f} s; removing {args.fraction:.0%} of the candidates"
        )
        steps = [
            "list",
            "list (pycolmap calls)",
            "undo log + edit",
            "undo",
            "edit (Doppelgangers style)",
        ]
        rows = [(name, run_step(name, database, args.fraction)) for name in steps]
    print()
    print(f"{'step':<28} {'pairs':>9} {'seconds':>8} {'peak GiB':>9}  within target")
    for name, r in rows:
        ok = r["seconds"] <= TARGET_SECONDS and r["peak_gib"] <= TARGET_GIB
        baseline = (
            "(baseline)" if "pycolmap" in name or "Doppel" in name else ("yes" if ok else "NO")
        )
        print(f"{name:<28} {r['pairs']:>9} {r['seconds']:>8.2f} {r['peak_gib']:>9.2f}  {baseline}")
        if "undo_log_s" in r:
            kept = f"(+{r['kept']} kept p)"
            print(f"{'  of which undo log':<28} {kept:>9} {r['undo_log_s']:>8.2f}")
            print(f"{'  of which edit':<28} {'':>9} {r['edit_s']:>8.2f}")
    ours = dict(rows)
    print(
        f"\nedit with undo log vs Doppelgangers-style copy+DELETE (no undo): "
        f"{ours['edit (Doppelgangers style)']['seconds'] / ours['undo log + edit']['seconds']:.2f}x"
    )


if __name__ == "__main__":
    main()
