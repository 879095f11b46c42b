"""Fixtures for the model tests."""

from __future__ import annotations

import pytest
from helpers.random_models import random_xdg

from xdg_filter.model.xdg import XDGClassifier


@pytest.fixture(scope="module")
def small_xdg() -> XDGClassifier:
    """A Small-backbone XDG model with random weights; do not modify it in a test."""
    return random_xdg(0)
