"""Shared fixtures: real COLMAP databases built with pycolmap, real SQLite, no mocks."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers.synthetic import (  # noqa: E402
    SyntheticDoppelgangers,
    build_synthetic_doppelgangers,
    known_answer_scores,
)


@pytest.fixture
def synthetic(tmp_path) -> SyntheticDoppelgangers:
    """Two copies of one synthetic scene with 4 injected doppelganger pairs (one fold)."""
    return build_synthetic_doppelgangers(tmp_path / "scene")


@pytest.fixture
def scores_file(synthetic, tmp_path) -> Path:
    return known_answer_scores(synthetic, tmp_path / "scores.tsv")


@pytest.fixture(scope="session")
def demo_scene(tmp_path_factory):
    """The demo scene, rendered and matched once per test session (30-60 s on 2 cores).

    Shared read-only: a test that edits it works on a copy of ``database_path``.
    """
    from xdg_filter.demo.build import build_demo

    return build_demo(tmp_path_factory.mktemp("demo") / "scene")


@pytest.fixture(scope="session")
def small_weights(tmp_path_factory):
    """An XDG checkpoint of the DA3-Small config with random weights (seed 0)."""
    import torch
    from helpers.random_models import random_xdg

    path = tmp_path_factory.mktemp("weights") / "small.pth"
    torch.save(random_xdg(0).state_dict(), path)
    return path


@pytest.fixture
def scene_copy(demo_scene, tmp_path):
    """A private copy of the demo database (the session's scene stays untouched)."""
    from xdg_filter.colmap.mapping import copy_database

    database = tmp_path / "database.db"
    copy_database(demo_scene.database_path, database)
    return database


# Fixtures that cost tens of seconds on 2 cores: every test that needs one is slow, so the
# quick loop (`pytest -m "not slow"`) stays quick without marking each test by hand.
SLOW_FIXTURES = {"demo_scene", "demo_pairs"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if SLOW_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)
