"""Shared fixtures: real COLMAP databases built with pycolmap, real SQLite, no mocks."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from xdg_filter.colmap.database import connect

sys.path.insert(0, str(Path(__file__).parent))

from synthetic import SyntheticDoppelgangers, build_synthetic_doppelgangers  # noqa: E402


@pytest.fixture
def synthetic(tmp_path) -> SyntheticDoppelgangers:
    """Two copies of one synthetic scene with 4 injected doppelganger pairs (one fold)."""
    return build_synthetic_doppelgangers(tmp_path / "scene")


def known_answer_scores(scene: SyntheticDoppelgangers, path: Path, dop: float = 0.1) -> Path:
    """A score file: p=dop for the injected pairs, 0.95 for every other verified pair."""
    conn = connect(scene.database, writable=False, lock_timeout=1.0)
    names = dict(conn.execute("SELECT image_id, name FROM images"))
    lines = ["image1\timage2\tp_match"]
    for (pair_id,) in conn.execute("SELECT pair_id FROM two_view_geometries WHERE rows > 0"):
        a, b = names[pair_id // 2147483647], names[pair_id % 2147483647]
        p = dop if frozenset((a, b)) in scene.injected_set else 0.95
        lines.append(f"{a}\t{b}\t{p}")
    conn.close()
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


@pytest.fixture
def scores_file(synthetic, tmp_path) -> Path:
    return known_answer_scores(synthetic, tmp_path / "scores.tsv")
