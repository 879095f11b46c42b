"""The tau sweep: removed pairs and component sizes per threshold, no mapping."""

import numpy as np
import pytest

from xdg_filter.evaluate import EvaluationError, format_sweep_table, sweep_thresholds
from xdg_filter.graph import connected_components

# A path 1-2-3-4 (scores .9, .2, .8) and an image 5 without pairs.
IMAGES = [1, 2, 3, 4, 5]
PAIRS = [(1, 2), (2, 3), (3, 4)]
P_MATCH = [0.9, 0.2, 0.8]


def test_each_tau_reports_removed_pairs_and_component_sizes_in_the_order_given():
    rows = sweep_thresholds(IMAGES, PAIRS, P_MATCH, taus=[0.5, 0.1, 0.95])
    assert [(r.tau, r.removed, r.kept) for r in rows] == [(0.5, 1, 2), (0.1, 0, 3), (0.95, 3, 0)]
    assert [r.component_sizes for r in rows] == [(2, 2, 1), (4, 1), (1, 1, 1, 1, 1)]
    assert rows[0].num_components == 3


def test_a_pair_scored_exactly_tau_is_kept():
    (row,) = sweep_thresholds(IMAGES, PAIRS, P_MATCH, taus=[0.8])
    assert (row.removed, row.component_sizes) == (1, (2, 2, 1))


def test_always_kept_pairs_survive_every_tau():
    rows = sweep_thresholds(IMAGES, PAIRS, P_MATCH, taus=[0.99], always_kept=[(4, 5)])
    assert rows[0].removed == 3
    assert rows[0].component_sizes == (2, 1, 1, 1)


def test_the_sweep_agrees_with_components_computed_afresh_at_each_tau():
    rng = np.random.default_rng(0)
    images = rng.permutation(np.arange(100, 160))
    pairs = rng.choice(images, size=(150, 2))
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    p_match = np.round(rng.uniform(size=len(pairs)), 2)
    taus = np.linspace(0.0, 1.0, 21)
    for row in sweep_thresholds(images, pairs, p_match, taus=taus):
        kept = pairs[p_match >= row.tau]
        expected = connected_components(images.tolist(), kept.tolist())
        assert row.kept == len(kept)
        assert list(row.component_sizes) == expected.sizes


def test_a_pair_naming_an_unknown_image_is_an_error():
    with pytest.raises(EvaluationError, match="image id 9, not in image_ids"):
        sweep_thresholds(IMAGES, [(1, 9)], [0.5])


def test_mismatched_pairs_and_scores_and_no_images_are_errors():
    with pytest.raises(EvaluationError, match="3 pairs but 2 scores"):
        sweep_thresholds(IMAGES, PAIRS, [0.1, 0.2])
    with pytest.raises(EvaluationError, match="no images"):
        sweep_thresholds([], [], [])


def test_the_table_has_one_line_per_tau():
    table = format_sweep_table(sweep_thresholds(IMAGES, PAIRS, P_MATCH, taus=[0.1, 0.5]))
    lines = table.splitlines()
    assert len(lines) == 3
    assert lines[2].split() == ["0.5", "1", "2", "3", "2,", "2,", "1"]


def test_json_rows_list_every_component_size():
    (row,) = sweep_thresholds(IMAGES, PAIRS, P_MATCH, taus=[0.5])
    assert row.to_json() == {
        "tau": 0.5,
        "removed": 1,
        "kept": 2,
        "components": 3,
        "component_sizes": [2, 2, 1],
    }
