"""Resumable scoring: scores persist as produced and are reused only for the same inputs."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch
from conftest import R
from helpers.random_models import random_xdg
from PIL import Image

from xdg_filter.colmap.database import CandidatePair, image_pair_to_pair_id
from xdg_filter.engine.score_store import ScoreStore, store_path_for
from xdg_filter.scorers import ScorerOptions
from xdg_filter.scorers.base import ScoringInputs
from xdg_filter.scorers.xdg import XDGScorer

NAMES = {i + 1: f"{i:02d}.png" for i in range(6)}
EDGES = [(1, 2), (1, 3), (2, 3), (3, 4), (4, 5), (5, 6), (2, 6), (1, 6)]
CANDIDATES = [
    CandidatePair(image_pair_to_pair_id(a, b), a, b, NAMES[a], NAMES[b], 100, 50, 2)
    for a, b in EDGES
]


@pytest.fixture
def weights(tmp_path, sharp_xdg):
    path = tmp_path / "xdg.pth"
    torch.save({"dec": sharp_xdg.state_dict()}, path)
    return path


def inputs(folder) -> ScoringInputs:
    return ScoringInputs(CANDIDATES, folder.parent / "database.db", folder, dict(NAMES))


def spy_on_engine(scorer: XDGScorer) -> list:
    """Record which pairs the engine is asked to compute (a spy, not a stand-in)."""
    computed = []
    engine_score = scorer.engine.score

    def recording(pairs, *args, **kwargs):
        computed.extend(key for key, _, _ in pairs)
        return engine_score(pairs, *args, **kwargs)

    scorer.engine.score = recording
    return computed


def scorer_for(model, **kwargs) -> XDGScorer:
    return XDGScorer(model=model, resolution=R, batch_size=2, **kwargs)


def test_a_second_run_reuses_every_stored_score(sharp_xdg, image_folder):
    first = scorer_for(sharp_xdg).score(inputs(image_folder))
    again = scorer_for(sharp_xdg)
    computed = spy_on_engine(again)
    assert again.score(inputs(image_folder)).p_match == first.p_match
    assert computed == []
    assert store_path_for(image_folder.parent / "database.db").is_file()


def test_a_run_killed_mid_scoring_resumes_without_rescoring(weights, image_folder):
    child = textwrap.dedent(f"""
        import os, signal
        from pathlib import Path
        import xdg_filter.engine.score_store as store
        from xdg_filter.colmap.database import CandidatePair
        from xdg_filter.scorers.base import ScoringInputs
        from xdg_filter.scorers.xdg import XDGScorer
        add, commits = store.ScoreStore.add, []
        def add_then_die(self, *args):
            add(self, *args)
            commits.append(1)
            if len(commits) == 2:  # kill -9 ourselves with pairs still to score
                os.kill(os.getpid(), signal.SIGKILL)
        store.ScoreStore.add = add_then_die
        candidates = [CandidatePair(*c) for c in {[tuple(c) for c in CANDIDATES]!r}]
        folder = Path({str(image_folder)!r})
        inputs = ScoringInputs(candidates, folder.parent / "database.db", folder)
        XDGScorer(
            weights={str(weights)!r}, device="cpu", resolution={R}, batch_size=2, dtype="fp32"
        ).score(inputs)
    """)
    killed = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True)
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    with ScoreStore(store_path_for(image_folder.parent / "database.db"), "?", R) as store:
        assert len(store) == 4  # two batches of two pairs survived the kill
    # fp32: the resumed and the fresh run batch the pairs differently, bf16 would round apart
    resumed = XDGScorer(weights=weights, device="cpu", resolution=R, batch_size=2, dtype="fp32")
    computed = spy_on_engine(resumed)
    scores = resumed.score(inputs(image_folder))
    assert len(computed) == len(CANDIDATES) - 4
    fresh = XDGScorer(weights=weights, device="cpu", resolution=R, score_cache=False, dtype="fp32")
    assert scores.p_match == pytest.approx(fresh.score(inputs(image_folder)).p_match, abs=1e-6)


def test_a_changed_image_rescores_exactly_its_pairs(sharp_xdg, image_folder):
    scorer_for(sharp_xdg).score(inputs(image_folder))
    pixels = np.random.default_rng(7).integers(0, 256, (R, R, 3), dtype=np.uint8)
    Image.fromarray(pixels).save(image_folder / NAMES[3])
    again = scorer_for(sharp_xdg)
    computed = spy_on_engine(again)
    again.score(inputs(image_folder))
    assert sorted(computed) == sorted(c.pair_id for c in CANDIDATES if 3 in c[1:3])
    with ScoreStore(store_path_for(image_folder.parent / "database.db"), "?", R) as store:
        assert len(store) == len(CANDIDATES)  # the stale rows were replaced, not kept


def test_a_changed_model_rescores_every_pair(sharp_xdg, image_folder):
    scorer_for(sharp_xdg).score(inputs(image_folder))
    other = scorer_for(random_xdg(1))
    computed = spy_on_engine(other)
    other.score(inputs(image_folder))
    assert sorted(computed) == sorted(c.pair_id for c in CANDIDATES)


def test_no_score_cache_keeps_no_store_and_always_computes(sharp_xdg, image_folder):
    for _ in range(2):
        scorer = scorer_for(sharp_xdg, score_cache=False)
        computed = spy_on_engine(scorer)
        scorer.score(inputs(image_folder))
        assert len(computed) == len(CANDIDATES)
    assert not store_path_for(image_folder.parent / "database.db").exists()


def test_a_score_cache_path_puts_the_store_there(sharp_xdg, image_folder, tmp_path):
    scorer_for(sharp_xdg, score_cache=tmp_path / "scores.sqlite").score(inputs(image_folder))
    assert (tmp_path / "scores.sqlite").is_file()
    assert not store_path_for(image_folder.parent / "database.db").exists()


def test_engine_options_are_read_from_scorer_options(weights):
    options = ScorerOptions(
        weights=weights,
        device="cpu",
        resolution=R,
        batch_size=3,
        cache_mem=12345,
        no_score_cache=True,
        compile=False,
        decode_workers=2,
    )
    scorer = XDGScorer.from_options(options)
    assert (scorer.cache_mem, scorer.score_cache, scorer.batch_size) == (12345, False, 3)
    assert scorer.workers == 2 and scorer.compile is False
    assert XDGScorer.from_options(ScorerOptions(weights=weights, device="cpu")).score_cache is True
