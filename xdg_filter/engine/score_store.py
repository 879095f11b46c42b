"""Resumable scores: every p(match) persisted as it is produced, in an SQLite file.

A score is keyed by (image names, each image's content fingerprint, the model fingerprint, the
resolution), so it is reused only for exactly the computation that produced it: a changed
image misses (and its stale rows are deleted), a changed model or resolution misses everything.
Writes are committed once per forward pass in WAL mode: a killed process (Ctrl-C, kill -9)
loses at most the batch in flight, and readers never see a torn write. ``synchronous=NORMAL``
can lose the last commits on a power cut, never corrupt the file -- good enough for a cache.
"""

from __future__ import annotations

import hashlib
import sqlite3
from collections.abc import Iterable, Mapping
from pathlib import Path

import torch
from torch import nn

from xdg_filter.defaults import score_store_path
from xdg_filter.errors import ImageError
from xdg_filter.faults import fault_point
from xdg_filter.image_files import not_a_file

SCHEMA = """
CREATE TABLE IF NOT EXISTS scores (
    image1 TEXT NOT NULL,
    image2 TEXT NOT NULL,
    fingerprint1 TEXT NOT NULL,
    fingerprint2 TEXT NOT NULL,
    model TEXT NOT NULL,
    resolution INTEGER NOT NULL,
    p_match REAL NOT NULL,
    PRIMARY KEY (model, resolution, image1, image2, fingerprint1, fingerprint2)
) WITHOUT ROWID;
CREATE INDEX IF NOT EXISTS scores_by_image1 ON scores (image1);
CREATE INDEX IF NOT EXISTS scores_by_image2 ON scores (image2);
"""


# The default store file, beside the database: ``database.db.xdg-scores.sqlite``.
store_path_for = score_store_path


def file_fingerprint(path: str | Path) -> str:
    """BLAKE2b-128 of the file's bytes (hashing reads at ~1 GB/s, far faster than decoding)."""
    path = Path(path)
    if (why := not_a_file(path)) is not None:
        raise ImageError(f"image {why}: {path}")
    digest = hashlib.blake2b(digest_size=16)
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def model_fingerprint(model: nn.Module, precision: str = "") -> str:
    """BLAKE2b-128 of every state-dict entry (name, dtype, shape, bytes), plus ``precision``
    (the autocast dtype changes the scores too)."""
    digest = hashlib.blake2b(digest_size=16)
    for name, tensor in sorted(model.state_dict().items()):
        tensor = tensor.detach().cpu().contiguous()
        digest.update(f"{name}:{tensor.dtype}:{tuple(tensor.shape)};".encode())
        digest.update(tensor.view(-1).view(dtype=torch.uint8).numpy().tobytes())
    digest.update(precision.encode())
    return digest.hexdigest()


class ScoreStore:
    def __init__(self, path: str | Path, model: str, resolution: int):
        """The store at ``path`` (created if absent), for one model fingerprint and resolution."""
        self.path = Path(path)
        self.model = model
        self.resolution = resolution
        self._db = sqlite3.connect(self.path, timeout=30)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._db.executescript(SCHEMA)

    def forget_changed_images(self, fingerprints: Mapping[str, str]) -> int:
        """Delete every row (any model) of an image in ``fingerprints`` whose stored content
        fingerprint differs from the current one; returns the number of rows deleted."""
        rows = list(fingerprints.items())
        with self._db:
            before = self._db.total_changes
            self._db.executemany("DELETE FROM scores WHERE image1 = ? AND fingerprint1 != ?", rows)
            self._db.executemany("DELETE FROM scores WHERE image2 = ? AND fingerprint2 != ?", rows)
            return self._db.total_changes - before

    def lookup(
        self, pairs: Iterable[tuple[str, str]], fingerprints: Mapping[str, str]
    ) -> dict[tuple[str, str], float]:
        """The stored p(match) of each (image1, image2) with the current fingerprints."""
        stored = {
            (a, b, fa, fb): p
            for a, b, fa, fb, p in self._db.execute(
                "SELECT image1, image2, fingerprint1, fingerprint2, p_match FROM scores "
                "WHERE model = ? AND resolution = ?",
                (self.model, self.resolution),
            )
        }
        found = {}
        for a, b in pairs:
            p = stored.get((a, b, fingerprints.get(a), fingerprints.get(b)))
            if p is not None:
                found[(a, b)] = p
        return found

    def add(self, scores: Iterable[tuple[str, str, float]], fingerprints: Mapping[str, str]):
        """Persist (image1, image2, p_match) rows in one transaction."""
        rows = [
            (a, b, fingerprints[a], fingerprints[b], self.model, self.resolution, float(p))
            for a, b, p in scores
        ]
        with self._db:
            self._db.executemany(
                "INSERT OR REPLACE INTO scores (image1, image2, fingerprint1, fingerprint2, "
                "model, resolution, p_match) VALUES (?, ?, ?, ?, ?, ?, ?)",
                rows,
            )
        fault_point("after-score-commit")

    def __len__(self) -> int:
        return self._db.execute("SELECT COUNT(*) FROM scores").fetchone()[0]

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> ScoreStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
