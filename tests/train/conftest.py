"""Fixtures for the training tests: the demo-scene pairs, one torch thread."""

from __future__ import annotations

import pytest
import torch
from helpers.demo_pairs import DemoPairs, render_demo_pairs  # noqa: E402

from xdg_filter.train import PairSource, read_sources  # noqa: E402


@pytest.fixture(autouse=True, scope="package")
def one_torch_thread():
    """Tiny models on shared cores: one thread is ~6x faster than OpenMP threads contending."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def demo_pairs(tmp_path_factory) -> DemoPairs:
    return render_demo_pairs(tmp_path_factory.mktemp("demo_pairs"))


@pytest.fixture(scope="session")
def labelled(demo_pairs):
    """(train pairs, validation pairs): 4 train pairs (2 true, 2 doppelganger), 2 validation."""
    pairs = read_sources([PairSource(demo_pairs.root, demo_pairs.pairs_txt)])
    true = [p for p in pairs if p.label == 1]
    false = [p for p in pairs if p.label == 0]
    train = [true[0], false[0], true[1], false[1]]
    val = [true[2], false[2]]
    return train, val
