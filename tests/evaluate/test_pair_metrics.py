"""Pairwise metrics against hand-computed values, ties included, and their error paths."""

import itertools

import numpy as np
import pytest

from xdg_filter.errors import XdgFilterError
from xdg_filter.evaluate import (
    EvaluationError,
    average_precision,
    confusion_at,
    evaluate_pairs,
    precision_at_recall,
    precision_recall_curve,
    recall_at_precision,
    roc_auc,
)

# Ties at 0.7 across both labels. Thresholds (p >= t kept), hand-computed:
#   t=0.9: TP 1 FP 0 -> P 1,   R 1/4      t=0.3: TP 3 FP 3 -> P 1/2, R 3/4
#   t=0.8: TP 1 FP 1 -> P 1/2, R 1/4      t=0.2: TP 4 FP 3 -> P 4/7, R 1
#   t=0.7: TP 3 FP 2 -> P 3/5, R 3/4      t=0.1: TP 4 FP 4 -> P 1/2, R 1
TIED_LABELS = np.array([1, 0, 1, 1, 0, 0, 1, 0])
TIED_SCORES = np.array([0.9, 0.8, 0.7, 0.7, 0.7, 0.3, 0.2, 0.1])


def test_precision_recall_curve_has_one_point_per_distinct_score():
    precision, recall, thresholds = precision_recall_curve(TIED_LABELS, TIED_SCORES)
    np.testing.assert_allclose(thresholds, [0.9, 0.8, 0.7, 0.3, 0.2, 0.1])
    np.testing.assert_allclose(precision, [1, 1 / 2, 3 / 5, 1 / 2, 4 / 7, 1 / 2])
    np.testing.assert_allclose(recall, [1 / 4, 1 / 4, 3 / 4, 3 / 4, 1, 1])


def test_average_precision_sums_precision_over_recall_steps_with_ties_as_one_step():
    # 1/4 * 1 + 1/2 * 3/5 + 1/4 * 4/7 = 97/140
    assert average_precision(TIED_LABELS, TIED_SCORES) == pytest.approx(97 / 140)


def test_average_precision_without_ties():
    # R steps 1/2 at P 1, then 1/2 at P 2/3.
    assert average_precision([1, 0, 1, 0], [0.9, 0.8, 0.7, 0.1]) == pytest.approx(5 / 6)


def test_average_precision_of_a_perfect_ranking_is_one():
    assert average_precision([0, 1, 0, 1], [0.1, 0.9, 0.2, 0.8]) == 1.0


def test_roc_auc_counts_a_tied_positive_negative_pair_as_half():
    # Positives .9 .7 .7 .2 against negatives .8 .7 .3 .1: 4 + 2 * 2.5 + 1 = 10 of 16 pairs.
    assert roc_auc(TIED_LABELS, TIED_SCORES) == pytest.approx(10 / 16)
    assert roc_auc([1, 0], [0.5, 0.5]) == 0.5


def test_roc_auc_of_a_reversed_ranking_is_zero():
    assert roc_auc([1, 1, 0], [0.1, 0.2, 0.9]) == 0.0


def test_precision_at_recall_is_the_best_precision_reaching_that_recall():
    # Recall >= 0.85 only at t=0.2 (P 4/7) and t=0.1 (P 1/2).
    assert precision_at_recall(TIED_LABELS, TIED_SCORES, 0.85) == pytest.approx(4 / 7)
    # Recall >= 0.75 also at t=0.7 (P 3/5) and t=0.3 (P 1/2).
    assert precision_at_recall(TIED_LABELS, TIED_SCORES, 0.75) == pytest.approx(3 / 5)


def test_recall_at_precision_is_the_best_recall_reaching_that_precision():
    assert recall_at_precision([1, 0, 1, 0], [0.9, 0.8, 0.7, 0.1], 0.99) == 0.5
    assert recall_at_precision(TIED_LABELS, TIED_SCORES, 0.6) == pytest.approx(3 / 4)


def test_recall_at_precision_is_zero_when_no_threshold_reaches_the_precision():
    assert recall_at_precision([0, 1], [0.9, 0.1], 0.99) == 0.0


def test_tied_scores_give_the_same_metrics_in_any_row_order():
    expected = evaluate_pairs(TIED_LABELS, TIED_SCORES, tau=0.5)
    for permutation in itertools.islice(itertools.permutations(range(8)), 0, 40320, 997):
        order = list(permutation)
        got = evaluate_pairs(TIED_LABELS[order], TIED_SCORES[order], tau=0.5)
        assert got == expected


def test_confusion_removes_a_pair_iff_its_score_is_below_tau():
    confusion = confusion_at([1, 0, 1, 0, 1], [0.9, 0.8, 0.5, 0.1, 0.49], tau=0.5)
    assert (confusion.true_positive, confusion.false_positive) == (2, 1)  # kept: .9 .8 .5
    assert (confusion.true_negative, confusion.false_negative) == (1, 1)  # removed: .1 .49


def _brute_force(labels, scores):
    """The definitions written out pair by pair and threshold by threshold."""
    pos, neg = scores[labels == 1], scores[labels == 0]
    auc = np.mean([(p > n) + 0.5 * (p == n) for p in pos for n in neg])
    ap, last_recall, best_p, best_r = 0.0, 0.0, 0.0, 0.0
    for t in sorted(set(scores.tolist()), reverse=True):
        kept = scores >= t
        tp = np.sum(kept & (labels == 1))
        precision, recall = tp / kept.sum(), tp / len(pos)
        ap += (recall - last_recall) * precision
        last_recall = recall
        best_p = max(best_p, precision) if recall >= 0.85 else best_p
        best_r = max(best_r, recall) if precision >= 0.99 else best_r
    return ap, auc, best_p, best_r


def test_metrics_agree_with_a_brute_force_computation_on_heavily_tied_scores():
    rng = np.random.default_rng(0)
    for _ in range(20):
        labels = rng.integers(0, 2, size=60)
        labels[:2] = [0, 1]
        scores = np.round(rng.uniform(size=60) * 0.6 + 0.4 * labels, 1)  # ~10 distinct values
        result = evaluate_pairs(labels, scores, tau=0.5)
        ap, auc, p85, r99 = _brute_force(labels, scores)
        assert result.ap == pytest.approx(ap)
        assert result.roc_auc == pytest.approx(auc)
        assert result.precision_at_recall_085 == pytest.approx(p85)
        assert result.recall_at_precision_099 == pytest.approx(r99)


@pytest.mark.parametrize("label", [0, 1])
def test_one_class_input_is_a_clear_error_not_a_nan(label):
    with pytest.raises(EvaluationError, match=f"all 3 labelled pairs are labelled {label}"):
        evaluate_pairs([label] * 3, [0.2, 0.5, 0.9], tau=0.5)
    with pytest.raises(EvaluationError, match="both labels"):
        roc_auc([label] * 3, [0.2, 0.5, 0.9])


def test_empty_input_is_a_clear_error():
    with pytest.raises(EvaluationError, match="no labelled pairs"):
        average_precision([], [])


def test_evaluation_errors_are_value_errors_and_project_errors():
    with pytest.raises(ValueError):
        evaluate_pairs([1], [0.5], tau=0.5)
    with pytest.raises(XdgFilterError):
        evaluate_pairs([1], [0.5], tau=0.5)


def test_labels_other_than_zero_and_one_and_non_finite_scores_are_refused():
    with pytest.raises(EvaluationError, match="labels must be 0"):
        roc_auc([0, 2], [0.1, 0.2])
    with pytest.raises(EvaluationError, match="finite"):
        roc_auc([0, 1], [0.1, np.nan])
    with pytest.raises(EvaluationError, match="one length"):
        roc_auc([0, 1], [0.1])


def test_json_has_the_issue_keys_and_ms_per_pair_from_the_timing():
    result = evaluate_pairs([1, 0, 1, 0], [0.9, 0.8, 0.7, 0.1], tau=0.5, scoring_seconds=0.2)
    payload = result.to_json()
    for key in ("ap", "roc_auc", "precision_at_recall_0.85", "recall_at_precision_0.99"):
        assert isinstance(payload[key], float)
    assert payload["ms_per_pair"] == pytest.approx(50.0)
    assert payload["confusion"] == {"tau": 0.5, "tp": 2, "fp": 1, "tn": 1, "fn": 0}
    timed = evaluate_pairs([1, 0], [0.9, 0.1], tau=0.5, scoring_seconds=1.0, num_timed_pairs=10)
    assert timed.ms_per_pair == pytest.approx(100.0)


def test_ms_per_pair_is_none_without_a_timing():
    assert evaluate_pairs([1, 0], [0.9, 0.1], tau=0.5).to_json()["ms_per_pair"] is None
