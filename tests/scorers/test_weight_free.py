"""``--scorer auto`` without XDG weights: the conflict scorer, the geometric one past a size."""

from __future__ import annotations

import json

import pytest
from helpers.clirun import xdg

from xdg_filter.colmap.database import ColmapDatabase
from xdg_filter.scorers import ScorerOptions, make_scorer
from xdg_filter.scorers.base import ScoringInputs
from xdg_filter.scorers.weight_free import WeightFreeScorer
from xdg_filter.weights import WEIGHTS_ENV


@pytest.fixture
def no_weights(monkeypatch, tmp_path):
    monkeypatch.delenv(WEIGHTS_ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "empty-cache"))


def _inputs(database) -> ScoringInputs:
    with ColmapDatabase.open(database, writable=False) as db:
        return ScoringInputs(db.list_pairs(15).candidates, database, None, db.image_names())


def test_auto_without_weights_is_the_weight_free_default(no_weights):
    assert isinstance(make_scorer("auto", ScorerOptions()), WeightFreeScorer)
    assert make_scorer("geometric", ScorerOptions()).name == "geometric"


def test_it_runs_the_conflict_scorer_and_says_why(no_weights, synthetic):
    scorer = make_scorer("auto", ScorerOptions())
    scores = scorer.score(_inputs(synthetic.database))
    assert scorer.name == "conflict"
    assert "no XDG weights found" in scorer.note and "conflicting observations" in scorer.note
    assert scorer.details["rounds"]  # the conflict scorer's own account reaches the report
    assert set(scores.p_match) == {c.pair_id for c in _inputs(synthetic.database).candidates}


def test_past_its_image_limit_it_runs_the_geometric_scorer_and_says_so(synthetic):
    inputs = _inputs(synthetic.database)
    images = {i for c in inputs.candidates for i in (c.image_id1, c.image_id2)}
    scorer = WeightFreeScorer(max_images=len(images) - 1)
    scores = scorer.score(inputs)
    assert scorer.name == "geometric"
    assert f"span {len(images)} images (> {len(images) - 1})" in scorer.note
    assert "--scorer conflict" in scorer.note
    assert "--scorer-threads" not in scorer.note
    assert set(scores.p_match) == {c.pair_id for c in inputs.candidates}
    # Threads asked for its mappings did nothing here: the note says so.
    scorer = WeightFreeScorer(max_images=len(images) - 1, num_threads=2)
    scorer.score(inputs)
    assert "--scorer-threads 2 did not apply (nothing was mapped)" in scorer.note


def test_the_command_line_default_reports_the_scorer_that_ran(no_weights, synthetic):
    result = xdg(synthetic.database, "--dry-run", "--json")
    assert result.exit_code == 0, result.stderr
    assert json.loads(result.stdout)["scorer"] == "conflict"
    assert "no XDG weights found" in result.stderr
    # What it looked at, and what it kept without judging, on the summary's evidence line.
    assert "evidence    1 mapping(s) of a private copy" in result.stderr
    assert "kept 0 it could not judge" in result.stderr
