"""A database written by COLMAP 3.x: pycolmap adds its 4.x tables when it maps it, the report
says so, and Debian's COLMAP 3.8 mapper still reads the result.

Real photos (8 views of the fountain in ../shared/data, at 640 px), COLMAP 3.8's own feature
extraction and matching; skips without the `colmap` binary or the photos.
"""

from __future__ import annotations

import shutil
import sqlite3
import subprocess
from pathlib import Path

import cv2
import pytest
from helpers.clirun import xdg_json

FOUNTAIN = Path(__file__).resolve().parents[2] / "shared" / "data" / "fountain_p11" / "images"

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(shutil.which("colmap") is None, reason="needs the colmap binary"),
    pytest.mark.skipif(not FOUNTAIN.is_dir(), reason="needs ../shared/data/fountain_p11"),
]


def colmap(*args, cwd):
    return subprocess.run(
        ["colmap", *map(str, args)],
        cwd=cwd,
        capture_output=True,
        text=True,
        env={"QT_QPA_PLATFORM": "offscreen", "PATH": "/usr/bin:/bin"},
        timeout=600,
    )


def tables(database):
    conn = sqlite3.connect(database)
    try:
        return {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    finally:
        conn.close()


def test_a_colmap3_database_gains_the_4x_tables_and_colmap3_still_maps_it(tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    for path in sorted(FOUNTAIN.glob("*.jpg"))[:8]:
        picture = cv2.imread(str(path))
        scale = 640 / max(picture.shape[:2])
        cv2.imwrite(str(images / path.name), cv2.resize(picture, None, fx=scale, fy=scale))
    database = tmp_path / "database.db"
    for step in (
        ["feature_extractor", "--SiftExtraction.use_gpu", "0", "--ImageReader.single_camera", "1",
         "--image_path", images],
        ["exhaustive_matcher", "--SiftMatching.use_gpu", "0"],
    ):  # fmt: skip
        done = colmap(*step, "--database_path", database, cwd=tmp_path)
        assert done.returncode == 0, done.stderr[-2000:]
    assert "frames" not in tables(database)

    code, report = xdg_json(
        database, "--images", images, "--scorer", "geometric", "--then-map",
        "--output", tmp_path / "models",
    )  # fmt: skip
    assert code == 0 and report["mapping"]["registered_total"] == 8
    added = [w for w in report["warnings"] if "COLMAP 4 table" in w]
    assert len(added) == 1 and "frames" in added[0] and "--undo does not remove" in added[0]
    assert {"frames", "rigs"} <= tables(database)

    (tmp_path / "sparse38").mkdir()
    mapped = colmap(
        "mapper", "--database_path", database, "--image_path", images,
        "--output_path", tmp_path / "sparse38", cwd=tmp_path,
    )  # fmt: skip
    assert mapped.returncode == 0, mapped.stderr[-2000:]
    assert (tmp_path / "sparse38" / "0" / "images.bin").exists()
