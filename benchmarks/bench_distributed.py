"""Scaling of torchrun scoring: pairs/s with 1, 2, ... workers on one pair graph.

    python benchmarks/bench_distributed.py                       # CPU: 1 and 2 workers
    python benchmarks/bench_distributed.py --workers 1 2 4 8     # a multi-GPU node

Builds a COLMAP database whose candidates form a walk (each image paired with its next
``--degree`` images) over rendered demo-scene images, saves a random-weights XDG checkpoint,
then runs ``torchrun --standalone --nproc-per-node N -m xdg_filter DB --dry-run
--no-score-cache --json`` for each N and reads the scoring time from the report. Efficiency =
(pairs/s with N) / (N x pairs/s with 1). On CPU each worker gets one thread (so N workers use N
cores); the table also prints the share of images each split encodes more than once, for the
locality split used and for a round-robin split (the baseline it must beat).
"""

from __future__ import annotations

import argparse
import json
import os
import sqlite3
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

MAX_IMAGE_ID = 2147483647


def build(folder: Path, num_images: int, degree: int) -> tuple[Path, Path, list]:
    """A database of ``num_images`` rendered images with walk pairs as verified candidates."""
    import cv2
    import pycolmap

    from xdg_filter.demo.scene import SceneOptions, make_scene

    images = folder / "images"
    images.mkdir(parents=True)
    scene = make_scene(SceneOptions(seed=0))
    cameras = [scene.cameras[k % len(scene.cameras)] for k in range(num_images)]
    names = [f"img_{k:04d}.png" for k in range(num_images)]
    for name, camera in zip(names, cameras, strict=True):
        cv2.imwrite(str(images / name), scene.render(camera))
    database = folder / "database.db"
    with pycolmap.Database.open(str(database)):
        pass
    conn = sqlite3.connect(database)
    conn.execute("INSERT INTO cameras VALUES (1, 0, 480, 360, ?, 0)", (np.zeros(3).tobytes(),))
    conn.executemany(
        "INSERT INTO images (image_id, name, camera_id) VALUES (?, ?, 1)",
        ((k + 1, name) for k, name in enumerate(names)),
    )
    pairs, inliers = [], np.zeros((50, 2), np.uint32).tobytes()
    for a in range(1, num_images + 1):
        for b in range(a + 1, min(num_images, a + degree) + 1):
            pairs.append((a, b))
            pair_id = MAX_IMAGE_ID * a + b
            conn.execute("INSERT INTO matches VALUES (?, 50, 2, ?)", (pair_id, inliers))
            conn.execute(
                "INSERT INTO two_view_geometries (pair_id, rows, cols, data, config) "
                "VALUES (?, 50, 2, ?, 3)",
                (pair_id, inliers),
            )
    conn.commit()
    conn.close()
    return database, images, pairs


def save_weights(path: Path, backbone: str) -> None:
    import torch

    from xdg_filter.model.xdg import XDGClassifier, XDGConfig

    torch.manual_seed(0)
    torch.save(XDGClassifier(XDGConfig(backbone=backbone)).state_dict(), path)


def score_with(workers: int, database: Path, images: Path, weights: Path, resolution: int):
    command = [
        *(
            [sys.executable, "-m", "torch.distributed.run", "--standalone"]
            + ["--nproc-per-node", str(workers), "-m", "xdg_filter"]
        ),
        str(database),
        "--images",
        str(images),
        "--scorer",
        "xdg",
        "--weights",
        str(weights),
        "--resolution",
        str(resolution),
        "--dry-run",
        "--no-score-cache",
        "--json",
        "-q",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    if workers == 1:  # the plain process: what torchrun must beat
        command = [sys.executable, "-m", "xdg_filter", *command[command.index("xdg_filter") + 1 :]]
    out = subprocess.run(command, capture_output=True, text=True, env=env, check=True)
    report = json.loads(out.stdout)
    return report["timings"]["score"], report["pairs"]["scored"], report["scorer_details"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--images", type=int, default=24)
    parser.add_argument("--degree", type=int, default=10)
    parser.add_argument("--backbone", default="small", choices=["small", "base", "large"])
    parser.add_argument("--resolution", type=int, default=112)
    args = parser.parse_args()

    from xdg_filter.graph import images_on_several_parts, partition_pairs

    with tempfile.TemporaryDirectory(prefix="xdg-bench-dist-") as tmp:
        folder = Path(tmp)
        database, images, pairs = build(folder, args.images, args.degree)
        weights = folder / "xdg.pth"
        save_weights(weights, args.backbone)
        print(
            f"{args.images} images, {len(pairs)} pairs (degree {args.degree}), DA3-{args.backbone}"
            f" @ {args.resolution}, random weights, OMP_NUM_THREADS=1 per worker"
        )
        rows = []
        for n in args.workers:
            seconds, scored, details = score_with(n, database, images, weights, args.resolution)
            ids = list(range(1, args.images + 1))
            round_robin = np.arange(len(pairs)) % n
            rows.append(
                (
                    n,
                    scored / seconds,
                    images_on_several_parts(pairs, partition_pairs(ids, pairs, n)),
                    images_on_several_parts(pairs, round_robin),
                )
            )
    base = rows[0][1] if rows[0][0] == 1 else None
    header = ("workers", "pairs/s", "efficiency", "shared (ours)", "shared (rr)")
    print("\n{:>7} {:>9} {:>10} {:>14} {:>12}".format(*header))
    for n, rate, ours, rr in rows:
        efficiency = f"{rate / (n * base):.2f}" if base else "-"
        print(f"{n:>7} {rate:>9.2f} {efficiency:>10} {ours:>14.0%} {rr:>12.0%}")


if __name__ == "__main__":
    main()
