"""Image-free COLMAP databases with a known doppelganger structure (notes §2.2).

Scene B is a geometric copy of scene A (same seed), merged into one database under other image
names. "Doppelganger" pairs (A_i, B_j) are injected by copying the matches and two-view geometry
of the true pair (A_i, A_j): COLMAP cannot tell them from true pairs, and the mapper folds the
two scenes into one model. Neutralising the injected pairs gives two models again.
"""

from __future__ import annotations

import hashlib
import sqlite3
from dataclasses import dataclass
from pathlib import Path

import pycolmap

from xdg_filter.colmap.sqlite_files import open_read_only


@dataclass(frozen=True)
class SyntheticDoppelgangers:
    database: Path
    scene_a: tuple[str, ...]  # image names
    scene_b: tuple[str, ...]
    injected: tuple[tuple[str, str], ...]  # (A name, B name) doppelganger pairs

    @property
    def injected_set(self) -> set[frozenset[str]]:
        return {frozenset(p) for p in self.injected}


def synthesize(path: Path, frames: int, points: int, seed: int) -> None:
    pycolmap.set_random_seed(seed)
    options = pycolmap.SyntheticDatasetOptions(
        num_rigs=1, num_cameras_per_rig=1, num_frames_per_rig=frames, num_points3D=points
    )
    with pycolmap.Database.open(str(path)) as db:
        pycolmap.synthesize_dataset(options, db)


def build_synthetic_doppelgangers(
    folder: Path, frames: int = 8, points: int = 200, seed: int = 0, name: str = "database.db"
) -> SyntheticDoppelgangers:
    folder.mkdir(parents=True, exist_ok=True)
    a_path, b_path, merged = folder / "_a.db", folder / "_b.db", folder / name
    previous = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 2
    try:
        synthesize(a_path, frames, points, seed)
        synthesize(b_path, frames, points, seed)
        with pycolmap.Database.open(str(b_path)) as db:
            for image in db.read_all_images():
                image.name = "B_" + image.name
                db.update_image(image)
        with pycolmap.Database.open(str(a_path)) as db:
            for image in db.read_all_images():
                image.name = "A_" + image.name
                db.update_image(image)
        with (
            pycolmap.Database.open(str(a_path)) as db_a,
            pycolmap.Database.open(str(b_path)) as db_b,
            pycolmap.Database.open(str(merged)) as out,
        ):
            pycolmap.Database.merge(db_a, db_b, out)
        with pycolmap.Database.open(str(merged)) as db:
            images = sorted(db.read_all_images(), key=lambda im: im.image_id)
            a = [im for im in images if im.name.startswith("A_")]
            b = [im for im in images if im.name.startswith("B_")]
            injected = []
            for i in range(0, frames - 1, 2):
                j = i + 1
                db.write_matches(
                    a[i].image_id, b[j].image_id, db.read_matches(a[i].image_id, a[j].image_id)
                )
                db.write_two_view_geometry(
                    a[i].image_id,
                    b[j].image_id,
                    db.read_two_view_geometry(a[i].image_id, a[j].image_id),
                )
                injected.append((a[i].name, b[j].name))
    finally:
        pycolmap.logging.minloglevel = previous
    a_path.unlink()
    b_path.unlink()
    return SyntheticDoppelgangers(
        merged, tuple(im.name for im in a), tuple(im.name for im in b), tuple(injected)
    )


def row_hashes(database: Path) -> dict[str, dict[int, str]]:
    """sha256 of every row of matches and two_view_geometries, by pair_id (all columns)."""
    reader = open_read_only(database, lock_timeout=1.0)
    conn = reader.connection
    try:
        hashes = {}
        for table in ("matches", "two_view_geometries"):
            hashes[table] = {
                row[0]: hashlib.sha256(repr(row).encode()).hexdigest()
                for row in conn.execute(f"SELECT * FROM {table} ORDER BY pair_id")
            }
        return hashes
    finally:
        reader.close()


def file_hash(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def known_answer_scores(scene: SyntheticDoppelgangers, path: Path, dop: float = 0.1) -> Path:
    """A score file: p=dop for the injected pairs, 0.95 for every other verified pair."""
    reader = open_read_only(scene.database, lock_timeout=1.0)
    conn = reader.connection
    names = dict(conn.execute("SELECT image_id, name FROM images"))
    lines = ["image1\timage2\tp_match"]
    for (pair_id,) in conn.execute("SELECT pair_id FROM two_view_geometries WHERE rows > 0"):
        a, b = names[pair_id // 2147483647], names[pair_id % 2147483647]
        p = dop if frozenset((a, b)) in scene.injected_set else 0.95
        lines.append(f"{a}\t{b}\t{p}")
    reader.close()
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def lengthen_names(database: Path, length: int = 5_000, mark: str = "") -> None:
    """Every image's name made longer by ``mark`` and ``length`` digits after its image id
    (kept unique, its end kept)."""
    with sqlite3.connect(database) as db:
        for image_id, name in db.execute("SELECT image_id, name FROM images").fetchall():
            new = f"{image_id}{mark}{'7' * length}_{name}"
            db.execute("UPDATE images SET name = ? WHERE image_id = ?", (new, image_id))
    db.close()
