"""Fixtures for the engine tests: a small random XDG model and images on disk."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from helpers.random_models import random_xdg  # noqa: E402
from PIL import Image

from xdg_filter.model.xdg import XDGClassifier  # noqa: E402

R = 56  # 4 x 4 patches: fast, and still a real pos-embed interpolation
PAIRS = [(0, 1), (0, 2), (1, 2), (3, 4), (2, 5), (0, 5), (4, 5), (1, 3)]


@pytest.fixture(scope="session")
def sharp_xdg() -> XDGClassifier:
    """Small XDG, every weight random, head sharpened so p(match) differs clearly per pair.
    Do not modify it in a test."""
    model = random_xdg(0)
    with torch.no_grad():
        model.classifier.proj[4].weight.mul_(50)
    return model


def keyed_pairs(edges=PAIRS) -> list[tuple[int, str, str]]:
    """(key, image_a, image_b) over the images of ``random_pixels``."""
    return [(100 + k, f"{a:02d}.png", f"{b:02d}.png") for k, (a, b) in enumerate(edges)]


def run(engine, pairs, images) -> dict:
    """{key: p_match} of the engine's outcomes."""
    return {o.key: o.p_match for batch in engine.score(pairs, images) for o in batch}


def random_pixels(count: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {f"{i:02d}.png": rng.integers(0, 256, (R, R, 3), dtype=np.uint8) for i in range(count)}


@pytest.fixture
def image_folder(tmp_path) -> Path:
    folder = tmp_path / "images"
    folder.mkdir()
    for name, pixels in random_pixels(6).items():
        Image.fromarray(pixels).save(folder / name)
    return folder
